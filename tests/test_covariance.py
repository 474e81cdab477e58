"""Streamed lag covariances against the dense formula (forming D frame by frame)."""

from __future__ import annotations

import numpy as np
import pytest

from telemetry_tools.control.covariance import (
    GridCovariance,
    LagCovariances,
    normal_equations,
)
from telemetry_tools.errors import TTError


def dense(X: np.ndarray, n: int, lag: int, start: int, l: int,  # noqa: E741
          target: str = "state") -> tuple[np.ndarray, np.ndarray]:
    """D Dᵀ and P Dᵀ by building every history h_t explicitly (independent of the package)."""
    x = np.asarray(X, dtype=np.float64)
    cols, tgts = [], []
    for t in range(start, start + l):
        cols.append(np.concatenate([x[t - b] for b in range(n)]))
        y = x[t + lag] - (x[t] if target == "increment" else 0.0)
        tgts.append(y)
    D, P = np.array(cols).T, np.array(tgts).T
    return D @ D.T, P @ D.T


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.mark.parametrize("n,lag,start,l,target,chunk", [
    (1, 1, 0, 97, "state", 2048),
    (2, 2, 1, 113, "state", 7),      # chunk does not divide l
    (3, 2, 5, 88, "increment", 13),
    (5, 3, 4, 61, "state", 1),       # frame-by-frame blocks
    (4, 1, 10, 150, "increment", 64),
])
def test_normal_equations_equal_dense(n, lag, start, l, target, chunk):  # noqa: E741
    rng = np.random.default_rng(n * 100 + lag)
    X = rng.standard_normal((start + l + lag + 3, 7)) + 0.3
    G0, C0 = dense(X, n, lag, start, l, target)
    eq = normal_equations(X, n, lag, start, l, target, chunk=chunk)
    assert eq.gram.shape == (7 * n, 7 * n) and eq.cross.shape == (7, 7 * n)
    assert rel(eq.gram, G0) < 1e-12
    assert rel(eq.cross, C0) < 1e-12
    assert np.array_equal(eq.gram, eq.gram.T)
    assert eq.gram.flags.f_contiguous
    # the unit of a relative alpha: mean eigenvalue of the first diagonal block
    assert eq.alpha_unit == pytest.approx(np.trace(G0[:7, :7]) / 7, rel=1e-12)


def test_checkpoints_equal_dense_for_every_l_and_every_n():
    rng = np.random.default_rng(1)
    m, n_max, lag, start = 5, 4, 2, 3
    X = rng.standard_normal((400, m))
    cps = [9, 57, 200, 391]
    acc = LagCovariances(m, n_max, lag, checkpoints=cps, chunk=16)
    sums = []
    sizes = [13, 1, 40, 7, 100, 3]  # irregular blocks that straddle checkpoints
    s, i = start - n_max + 1, 0
    while s < 400:
        k = sizes[i % len(sizes)]
        sums += acc.update(X[s:s + k])
        s, i = s + k, i + 1
    assert [sm.l for sm in sums] == cps
    for sm in sums:
        for n in (1, 2, 4):
            G0, C0 = dense(X, n, lag, start, sm.l)
            eq = sm.equations(n)
            assert rel(eq.gram, G0) < 1e-12, (sm.l, n)
            assert rel(eq.cross, C0) < 1e-12, (sm.l, n)
            lead = sm.equations(n_max).leading(n)
            assert rel(lead.gram, G0) < 1e-12 and rel(lead.cross, C0) < 1e-12
    assert np.allclose(sums[1].lag0(), dense(X, 1, lag, start, 57)[0], rtol=1e-12, atol=0)


def test_float32_input_is_accumulated_in_float64():
    # A large common offset: float32 sums of products would lose ~5 digits here.
    rng = np.random.default_rng(2)
    X = (1000.0 + rng.standard_normal((3000, 4))).astype(np.float32)
    G0, C0 = dense(X.astype(np.float64), 2, 2, 1, 2990)
    eq = normal_equations(X, 2, 2, 1, 2990, chunk=500)
    assert rel(eq.gram, G0) < 1e-12 and rel(eq.cross, C0) < 1e-12
    # what matters is the fluctuating part (gram minus the offset's share): still right to 1e-7
    mu = X.astype(np.float64).mean(axis=0)
    offset = 2990 * np.outer(np.tile(mu, 2), np.tile(mu, 2))
    assert rel(eq.gram - offset, G0 - offset) < 1e-7


def test_grid_covariance_serves_every_cell():
    rng = np.random.default_rng(3)
    X = rng.standard_normal((600, 6))
    n_max, lag, start = 3, 2, 4
    grid = GridCovariance(n_max, lag, start, [50, 300, 500], chunk=64).fit(X)
    for l in (50, 300, 500):  # noqa: E741
        for n in (1, 3):
            G0, C0 = dense(X, n, lag, start, l, "increment")
            eq = grid.equations(l, n, target="increment")
            assert rel(eq.gram, G0) < 1e-12 and rel(eq.cross, C0) < 1e-12
    with pytest.raises(TTError, match="not a checkpoint"):
        grid.equations(51)
    with pytest.raises(TTError, match="largest l that fits"):
        GridCovariance(n_max, lag, start, [600]).fit(X)
    with pytest.raises(TTError, match="too early"):
        GridCovariance(n_max, lag, 1, [10])


def test_bad_input_is_one_clear_error():
    acc = LagCovariances(3, 2, 1)
    with pytest.raises(TTError, match=r"shape \(frames, 3\)"):
        acc.update(np.zeros((4, 2)))
    bad = np.ones((5, 3))
    bad[2, 1] = np.nan
    with pytest.raises(TTError, match="NaN"):
        acc.update(bad)
    acc.update(np.ones((2, 3)))
    with pytest.raises(TTError, match="not enough frames"):
        acc.sums()
    with pytest.raises(TTError, match="lag"):
        LagCovariances(3, 2, 0)
    with pytest.raises(TTError, match="n must be"):
        LagCovariances(3, 0, 1)
    with pytest.raises(TTError, match="largest l that fits is 7"):
        normal_equations(np.ones((10, 3)), 2, 2, l=8)


def test_shared_snapshots_equal_copies_and_refuse_a_block_past_the_checkpoint():
    # copy_snapshots=False (the grid's stream) hands out the accumulator's own sums: the same
    # numbers as copies when every block ends at its checkpoint, and an error otherwise
    # (a later frame would be added to the snapshot before the caller used it).
    rng = np.random.default_rng(4)
    m, n, lag = 6, 3, 2
    X = rng.standard_normal((700, m))
    cps = [40, 41, 300]
    cuts = [0, 17, 44, 45, 46, 200, 304, 700]  # 44, 45, 304 = K + l: the checkpoints
    shared = LagCovariances(m, n, lag, cps, chunk=32, copy_snapshots=False)
    copied = LagCovariances(m, n, lag, cps, chunk=32)
    got = 0
    for s, e in zip(cuts[:-1], cuts[1:], strict=True):
        a, b = shared.update(X[s:e]), copied.update(X[s:e])
        assert len(a) == len(b) <= 1
        for sa, sb in zip(a, b, strict=True):
            assert sa.S is shared.S and sb.S is not copied.S
            assert sa.l == sb.l and np.array_equal(sa.S, sb.S)
            eq = sa.equations()
            G0, C0 = dense(X, n, lag, n - 1, sa.l)
            assert rel(eq.gram, G0) < 1e-12 and rel(eq.cross, C0) < 1e-12
            got += 1
    assert got == 3
    acc = LagCovariances(m, n, lag, [40], copy_snapshots=False)
    with pytest.raises(ValueError, match="must end at the checkpoint"):
        acc.update(X[:50])
