"""Blocked Cholesky and triangular solves (control/linalg.py) against LAPACK, and at N = 16 000."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sl
from threadpoolctl import threadpool_limits

from telemetry_tools.control import linalg as la


def _spd(N: int, seed: int, rank: int | None = None) -> np.ndarray:
    """A Fortran-ordered SPD matrix (condition ≈ 10⁴: factors agree to ~κ·ε, so 1e-12 holds)."""
    rng = np.random.default_rng(seed)
    Y = rng.standard_normal((N, rank or N + 20)) * np.geomspace(1.0, 1e-2, rank or N + 20)
    A = np.asfortranarray(Y @ Y.T)
    A[np.arange(N), np.arange(N)] += 1e-6
    return A


@pytest.fixture
def small_tiles(monkeypatch):
    """Tiny blocks and call limits, so every tiling path runs on small matrices."""
    monkeypatch.setattr(la, "TRSM_BLOCK", 37)
    monkeypatch.setattr(la, "CALL_MAX", 150)
    monkeypatch.setattr(la, "SINGLE_THREAD_ABOVE", 100)  # few-RHS solves tiled too


@pytest.mark.parametrize("N, block", [(1, 4), (9, 4), (400, 64), (701, 128), (701, 1000)])
def test_blocked_cholesky_equals_lapack(small_tiles, N, block):
    A = _spd(N, N)
    ref = sl.cholesky(A, lower=True)
    upper = np.triu(A, 1).copy()
    assert la.cholesky_blocked(A, block=block) == 0
    L = np.tril(A)
    assert np.abs(L - ref).max() <= 1e-12 * np.abs(ref).max()
    assert np.array_equal(np.triu(A, 1), upper)  # the upper triangle is untouched


@pytest.mark.parametrize("one_call_max", [0, 12_000])  # cholesky_inplace: blocked / one dpotrf
def test_blocked_cholesky_reports_the_failing_minor(small_tiles, monkeypatch, one_call_max):
    monkeypatch.setattr(la, "SINGLE_THREAD_ABOVE", one_call_max)
    A = _spd(300, 3)
    A[250, 250] = -1.0  # leading minors of order ≤ 250 stay positive definite
    _, info = sl.lapack.dpotrf(A.copy(order="F"), lower=1)
    assert info == 251
    assert la.cholesky_blocked(A.copy(order="F"), block=64) == info
    # cholesky_inplace gives None and puts A back as it was; with α it factors like scipy
    B = A.copy(order="F")
    assert la.cholesky_inplace(B, 0.0) is None
    assert np.array_equal(B, A)
    B = _spd(300, 3)
    ref = sl.cholesky(B + 3.0 * np.eye(300), lower=True)
    assert la.cholesky_inplace(B, 3.0) is B
    assert np.abs(np.tril(B) - ref).max() <= 1e-12 * np.abs(ref).max()


@pytest.mark.parametrize("trans", [False, True])
def test_blocked_triangular_solves(small_tiles, trans):
    N, k, r = 500, 333, 170
    L = la.as_fortran(_spd(N, 5))
    assert la.cholesky_blocked(L) == 0
    rng = np.random.default_rng(1)
    C = rng.standard_normal((r, k))  # C-ordered: Cᵀ is an F array, solved in place
    ref = sl.solve_triangular(np.tril(L[:k, :k]), C.T, lower=True, trans=1 if trans else 0)
    Lk = L[:k, :k]  # a leading block is a view with leading dimension N
    X = la.trsm_blocked(Lk, C.T, trans=trans, block=64)
    assert np.shares_memory(X, C)
    assert np.abs(X - ref).max() <= 1e-11 * np.abs(ref).max()
    # (L Lᵀ)⁻¹ B by the two blocked solves equals LAPACK's dpotrs
    B = np.asfortranarray(rng.standard_normal((N, 9)))
    want, _ = sl.lapack.dpotrs(L, B, lower=1)
    got = la.cho_solve_blocked(L, B.copy(order="F"))
    assert np.abs(got - want).max() <= 1e-11 * np.abs(want).max()


def test_blocked_calls_refuse_rows_that_are_not_contiguous():
    A = np.ones((6, 6))  # C order: rows, not columns, are contiguous
    with pytest.raises(ValueError, match="contiguous columns"):
        la.cholesky_blocked(A[::2, ::2])


@pytest.mark.slow
def test_factor_at_n_16000_on_two_threads():
    """OpenBLAS 0.3.31's dpotrf segfaulted here with 2 threads; the blocked factor does not.

    The residual ``‖A v − L Lᵀ v‖ / (‖A‖ ‖v‖)`` on random vectors (``N²`` each, not ``N³``) and
    the leading block against scipy's factor of the leading block (they are equal in exact
    arithmetic). About 20-30 s on two idle cores; 2 GB.
    """
    N, r = 16_000, 48
    rng = np.random.default_rng(16)
    U = rng.standard_normal((N, r))
    A = np.empty((N, N), order="F")
    np.matmul(U, U.T, out=A)  # symmetric: the F-ordered result is the same matrix
    d = 1.0 + rng.random(N)
    A[np.arange(N), np.arange(N)] += d
    V = rng.standard_normal((N, 4))
    AV = A @ V
    lead = sl.cholesky(A[:1500, :1500], lower=True)
    with threadpool_limits(limits=2, user_api="blas"):
        assert la.cholesky_inplace(A, 0.0) is A
    L = A  # strict upper triangle still holds A: use only the lower one
    LtV = np.empty_like(V)
    for j0 in range(0, N, 2000):  # Lᵀ V by block columns of L (lower triangle only)
        j1 = min(j0 + 2000, N)
        LtV[j0:j1] = np.tril(L[j0:j1, j0:j1]).T @ V[j0:j1] + L[j1:, j0:j1].T @ V[j1:]
    LLtV = np.empty_like(V)
    for i0 in range(0, N, 2000):
        i1 = min(i0 + 2000, N)
        LLtV[i0:i1] = L[i0:i1, :i0] @ LtV[:i0] + np.tril(L[i0:i1, i0:i1]) @ LtV[i0:i1]
    norm_a = float(np.linalg.norm(AV, axis=0).max() / np.linalg.norm(V, axis=0).min())
    res = np.linalg.norm(AV - LLtV, axis=0) / (norm_a * np.linalg.norm(V, axis=0))
    assert res.max() < 1e-13
    assert np.abs(np.tril(L[:1500, :1500]) - lead).max() <= 1e-12 * np.abs(lead).max()


# -- the eigenvalue range EOF reports (eigenvalue_range, top_ritz) -------------------------------

def test_top_ritz_finds_a_separated_top_eigenvalue_in_a_few_passes():
    # A known spectrum with a gap below the top (as turbulence has): converged long before the
    # pass limit, to round-off, with its eigenvector; float32 iterations to float32 round-off.
    rng = np.random.default_rng(21)
    N = 600
    Q = np.linalg.qr(rng.standard_normal((N, N)))[0]
    w = np.concatenate([np.linspace(0.1, 1.0, N - 1), [3.0]])
    A = (Q * w) @ Q.T
    calls = []

    def apply(V):
        calls.append(V.shape[1])
        return A @ V

    theta, Y = la.top_ritz(apply, N, block=8, passes=30, tol=1e-12)
    assert theta == pytest.approx(3.0, rel=1e-12) and theta <= 3.0 * (1 + 1e-14)
    assert len(calls) < 30 and set(calls) == {8}
    assert abs(Y[:, 0] @ Q[:, -1]) == pytest.approx(1.0, abs=1e-10)
    A32 = A.astype(np.float32)
    theta32, _ = la.top_ritz(lambda V: A32 @ V, N, block=8, passes=30, dtype=np.float32)
    assert theta32 == pytest.approx(3.0, rel=1e-5)


@pytest.mark.parametrize("data", ["turbulence", "random"])
def test_eigenvalue_range_against_the_exact_spectrum(data):
    """The range EOF reports above N = 2 000 (float64 block Krylov on the factor; shown here at
    N = 980, where the exact spectrum is cheap) against the exact eigvalsh: λ_max a lower bound
    and λ_min an upper bound, both within RANGE_ACCURACY (of λ_max; of λ_min + α), on a
    frozen-flow gram (steep spectrum: its top converged to 1e-3, and early) and a random one
    (continuous edges, the slow case)."""
    from test_eof import frozen_flow

    from telemetry_tools.control.covariance import normal_equations

    n = 5
    if data == "turbulence":
        X, alpha = frozen_flow(4000, side=14, speed=0.37, seed=3), 50.0
    else:
        X = np.random.default_rng(22).standard_normal((4000, 196)) * np.linspace(0.5, 2, 196)
        alpha = 10.0
    G = np.array(normal_equations(X, n, 2).gram, order="F")  # N = 980
    lam = np.linalg.eigvalsh(G)
    L = la.cholesky_inplace(G, alpha)
    before = L.copy()
    lo, hi = la.eigenvalue_range(L, alpha)
    assert np.array_equal(L, before)  # the factor (and the gram in its upper triangle) intact
    acc = la.RANGE_ACCURACY
    top = acc if data == "random" else 1e-3  # (the top of turbulence's spectrum has a gap)
    assert lam[-1] * (1 - top) <= hi <= lam[-1] * (1 + 1e-12)
    assert -1e-12 <= (lo - lam[0]) / (lam[0] + alpha) <= acc
    assert (lo, hi) == (la.smallest_from_factor(L, alpha), la.largest_from_factor(L, alpha))
    # more passes: closer (the defaults trade accuracy for time; the bounds hold at any count)
    lo2, hi2 = la.eigenvalue_range(L, alpha, passes=(14, 14))
    assert hi <= hi2 <= lam[-1] * (1 + 1e-12) and lam[0] * (1 - 1e-12) <= lo2 <= lo


def test_eigenvalue_range_makes_no_copy_of_the_matrix():
    """No N × N work array (a fresh one costs page faults: seconds per GB on a first call):
    numpy's allocations during the range (the Krylov basis, N × 16·7) stay below a quarter of
    one float32 copy of L."""
    import tracemalloc

    N = 3000
    L = la.cholesky_inplace(_spd(N, 4, rank=200), 1.0)
    tracemalloc.start()
    la.eigenvalue_range(L, 1.0)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 0.25 * 4 * N * N


def test_exact_rank_from_factor_ignores_the_stale_upper_part_and_makes_one_copy():
    """The exact effective rank ``s − α‖L_s⁻¹‖²_F`` of every leading size, from a factor whose
    strict upper part holds leftovers (the factored gram's), bit-equal to the sums over
    ``np.tril`` of the inverse, with one N × N copy (for ``dtrtri``) and no second one: a fresh
    N × N array is page faults, seconds per GB on this machine."""
    import tracemalloc

    N, alpha = 700, 0.5
    L = la.cholesky_inplace(_spd(N, 5), alpha)
    L[np.triu_indices(N, 1)] = np.random.default_rng(2).standard_normal(N * (N - 1) // 2)
    before = L.copy(order="K")
    sizes = [1, 255, 256, 257, 513, N]
    inv = sl.lapack.dtrtri(np.tril(L), lower=1)[0]
    want = np.cumsum(np.einsum("ij,ij->i", np.tril(inv), np.tril(inv)))
    assert la.ridge_df_from_factor(L, alpha, sizes) == [float(s - alpha * want[s - 1])
                                                       for s in sizes]
    np.testing.assert_array_equal(L, before)  # L is not modified
    tracemalloc.start()
    la.ridge_df_from_factor(L, alpha)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 1.5 * 8 * N * N
