"""Hyper-parameter search over the replay scorer: full grids and simulated annealing."""
