"""The grid records the seconds of each stage of its build (issue 10: time the paper grid)."""

from __future__ import annotations

import numpy as np

from telemetry_tools.search.grid import run_grid
from telemetry_tools.search.scorers import EOFScorer
from telemetry_tools.search.space import SearchSpace


def test_grid_params_hold_the_seconds_of_every_stage():
    X = np.cumsum(np.random.default_rng(3).standard_normal((1400, 12)), axis=0)
    space = SearchSpace((300, 600, 900), (1, 2, 3), (1.0,))
    res = run_grid(EOFScorer(X, space, lag=2, eval_frames=200))
    t = res.params["timings_s"]
    stages = ("assemble", "factor", "project", "evaluate")
    assert set(stages) | {"accumulate", "score"} <= set(t)
    assert all(t[k] >= 0 for k in t)
    # the build stages are parts of the scoring time, and scoring plus the pass part of the run
    assert sum(t[k] for k in stages) <= t["score"] + 1e-3
    assert t["accumulate"] + t["score"] <= res.params["grid_seconds"] + 1e-3
    assert t["factor"] > 0 and t["evaluate"] > 0  # one factor and one scoring per l ran
