"""Predictive controllers and baselines (pure numpy/scipy: no files, no rerun)."""
