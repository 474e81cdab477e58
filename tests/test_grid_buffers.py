"""The grid reuses its large arrays across l (issue 10: the paper grid in ≤ 10 min) without
changing a number."""

from __future__ import annotations

import numpy as np

from telemetry_tools.control.covariance import normal_equations
from telemetry_tools.control.filters import FactoredFilters
from telemetry_tools.search.grid import run_grid
from telemetry_tools.search.scorers import EOFScorer
from telemetry_tools.search.space import SearchSpace


def _frames(T: int, m: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((m, m)) / np.sqrt(m)
    v, x = np.zeros(m), np.empty((T, m), np.float32)
    for t in range(T):
        v = 0.95 * v + 0.3 * rng.standard_normal(m)
        x[t] = A @ v
    return x


def test_stream_grid_equals_cells_built_on_demand_with_checkpoints_inside_blocks():
    # The stream pass shares its sums with each l's scoring (no copy) and cuts its 4096-frame
    # blocks at the checkpoints: 1000 and 1500 fall in one block, 5000 inside another. Each
    # cell must equal the one built from stored (copied) sums.
    x = _frames(6500, 20, 5)
    space = SearchSpace((1000, 1500, 5000), (1, 2, 4), (1.0, 30.0))
    streamed = run_grid(EOFScorer(x, space, lag=2, eval_frames=600))
    alone = EOFScorer(x, space, lag=2, eval_frames=600)
    for s in streamed.scores:
        r = alone.evaluate([s.cell])[0].rms
        assert np.max(np.abs(s.rms - r)) <= 1e-12 * np.max(np.abs(r)), s.cell
    # the last l still beats holding the frame: the sums were not corrupted by later frames
    best = min(streamed.scores, key=lambda c: c.median)
    assert best.median < np.median(alone.hold_rms(best.cell.l))


def test_scoring_reuses_one_workspace_and_gives_the_same_numbers():
    x = _frames(1500, 16, 6)
    ws: dict[str, np.ndarray] = {}
    arrays = None
    for l_, E in ((500, 333), (800, 250)):  # two filters, E not a multiple of the chunk
        eq = normal_equations(x, 3, 2, 2, l_)
        kept = FactoredFilters(eq, 2.0, workspace=ws)
        fresh = FactoredFilters(eq, 2.0)
        for scheme in ("running", "filters"):
            a = kept.residual_rms(x, 2 + l_, E, chunk=64, scheme=scheme)
            b = fresh.residual_rms(x, 2 + l_, E, chunk=64, scheme=scheme)
            assert sorted(a) == [1, 2, 3]
            for n in a:
                assert np.array_equal(a[n], b[n]), (l_, scheme, n)
        if arrays is None:
            arrays = {k: v for k, v in ws.items()}
            assert set(arrays) == {"histories", "projection", "residual"}
        else:  # the second filter worked in the first one's arrays
            assert all(ws[k] is v for k, v in arrays.items())
