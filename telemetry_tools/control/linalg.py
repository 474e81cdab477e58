"""Dense symmetric solves for EOF: in-place Cholesky, eigen fallback, BLAS guards, rank estimates.

Pure numpy/scipy. Matrices are float64 and Fortran-ordered so LAPACK works in place (an ``N × N``
float64 matrix is 651 MB at ``N = 9 020``: no extra copies).

- :func:`blas_guard` ``(N)``: limits BLAS to one thread for ``N > 12 000`` (OpenBLAS 0.3.31 with
  two threads segfaulted in ``dsyrk`` / ``dpotrf`` above ``N ≈ 15 000``).
- :func:`cholesky_inplace` ``(A, alpha)``: ``A + αI = L Lᵀ`` in place (lower); on failure restores
  ``A`` and returns ``None``.
- :func:`solve_ridge` ``(gram, cross, alpha)``: ``F = cross (gram + αI)⁻¹`` by Cholesky, or by an
  eigen-decomposition (with a warning giving the eigenvalue range) when the matrix is not
  positive definite.
- :func:`ridge_df` / :func:`ridge_df_from_factor`: the effective rank
  ``Σ λᵢ / (λᵢ + α) = N − α·tr((gram + αI)⁻¹)``.
- :func:`largest_eigenvalue`: block subspace iteration on an operator (cheap extreme eigenvalues).
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

#: Above this matrix size BLAS/LAPACK calls run on one thread.
SINGLE_THREAD_ABOVE = 12_000
#: Up to this size the effective rank is exact (an ``N³/3`` triangular inverse); above, estimated.
EXACT_RANK_MAX = 4_000
_EPS = np.finfo(np.float64).eps


@contextlib.contextmanager
def blas_guard(N: int) -> Iterator[None]:
    """Run the enclosed BLAS/LAPACK calls on one thread when ``N > SINGLE_THREAD_ABOVE``."""
    if N > SINGLE_THREAD_ABOVE:
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"):
            yield
    else:
        yield


def as_fortran(A: np.ndarray) -> np.ndarray:
    """``A`` as a Fortran-ordered float64 array; a symmetric C array is viewed, not copied."""
    if A.flags.f_contiguous and A.dtype == np.float64:
        return A
    if A.flags.c_contiguous and A.dtype == np.float64 and A.shape[0] == A.shape[1]:
        return A.T  # callers pass symmetric matrices here: Aᵀ == A
    return np.asfortranarray(A, dtype=np.float64)


def _add_diagonal(A: np.ndarray, value: float) -> None:
    if value:
        i = np.arange(A.shape[0])
        A[i, i] += value


def cholesky_inplace(A: np.ndarray, alpha: float = 0.0) -> np.ndarray | None:
    """Factor ``A + αI = L Lᵀ`` in place (``A`` F-ordered, symmetric; only its lower part is used).

    Returns ``L`` (the same memory as ``A``; its strict upper triangle is left as it was), or
    ``None`` when the matrix is not positive definite, in which case ``A`` is restored.
    """
    from scipy.linalg import lapack

    if not A.flags.f_contiguous:
        raise ValueError("cholesky_inplace needs a Fortran-ordered matrix")
    N = A.shape[0]
    diag = A.diagonal().copy()
    _add_diagonal(A, alpha)
    with blas_guard(N):
        L, info = lapack.dpotrf(A, lower=1, clean=0, overwrite_a=1)
    if info == 0:
        if not np.shares_memory(L, A):  # pragma: no cover  (a LAPACK wrapper that copied)
            A[...] = L
        return A
    # potrf overwrote the lower triangle and the diagonal only: the upper triangle still holds A.
    _restore_from_upper(A, diag)
    return None


def _restore_from_upper(A: np.ndarray, diag: np.ndarray, block: int = 512) -> None:
    """Copy the strict upper triangle onto the lower one and put back the diagonal."""
    N = A.shape[0]
    for j0 in range(0, N, block):
        j1 = min(j0 + block, N)
        A[j1:, j0:j1] = A[j0:j1, j1:].T
        d = A[j0:j1, j0:j1]
        iu = np.triu_indices(j1 - j0, 1)
        d.T[iu] = d[iu]
    i = np.arange(N)
    A[i, i] = diag


@dataclass
class Solution:
    """What :func:`solve_ridge` did.

    Attributes
    ----------
    filter : array (m, N)
        ``F = cross (gram + αI)⁻¹``.
    method : str
        ``"cholesky"`` or ``"eigh"`` (the fallback).
    factor : array (N, N) or None
        The lower Cholesky factor (Fortran-ordered), when the Cholesky path was taken.
    eigenvalues : array (N,) or None
        The spectrum of ``gram`` (ascending), when the eigen path was taken.
    """

    filter: np.ndarray
    method: str
    factor: np.ndarray | None
    eigenvalues: np.ndarray | None


def solve_ridge(gram: np.ndarray, cross: np.ndarray, alpha: float,
                overwrite: bool = False) -> Solution:
    """``F = cross (gram + αI)⁻¹`` by one Cholesky factorisation (eigen fallback with a warning).

    Parameters
    ----------
    gram : array (N, N)
        Symmetric positive semi-definite (``D Dᵀ``).
    cross : array (m, N)
        ``P Dᵀ``.
    alpha : float
        Absolute regularisation (data units squared), ``≥ 0``.
    overwrite : bool
        Factor ``gram`` and solve into ``cross`` in place (no ``N × N`` copy). Both are then
        destroyed (``gram`` holds the factor, ``cross`` the filter, when their layouts allow).
    """
    from scipy.linalg import lapack

    N = gram.shape[0]
    A = as_fortran(gram) if overwrite else np.array(gram, dtype=np.float64, order="F")
    # Fᵀ = A⁻¹ crossᵀ: crossᵀ of a C-ordered (m, N) array is an F-ordered (N, m) one.
    Bt = np.asarray(cross, dtype=np.float64).T
    if not (overwrite and Bt.flags.f_contiguous):
        Bt = np.array(Bt, order="F")
    L = cholesky_inplace(A, alpha)
    if L is not None:
        with blas_guard(N):
            X, info = lapack.dpotrs(L, Bt, lower=1, overwrite_b=1)
        if info != 0:  # pragma: no cover  (only for malformed arguments)
            raise RuntimeError(f"dpotrs failed (info = {info})")
        return Solution(X.T, "cholesky", L, None)
    w, V = _eigh_inplace(A)
    warnings.warn(
        f"EOF: D Dᵀ + αI is not positive definite (α = {alpha:.4g}; eigenvalues of D Dᵀ from "
        f"{w[0]:.4g} to {w[-1]:.4g}); solved by eigen-decomposition instead, dropping directions "
        "with λ + α ≤ N·ε·λmax. Use a larger alpha for a well-posed filter.",
        RuntimeWarning, stacklevel=2)
    inv = _safe_inverse(w, alpha)
    F = ((Bt.T @ V) * inv) @ V.T
    return Solution(F, "eigh", None, w)


def _eigh_inplace(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from scipy.linalg import eigh

    with blas_guard(A.shape[0]):
        w, V = eigh(A, lower=True, overwrite_a=True, check_finite=False)
    return w, V


def _safe_inverse(w: np.ndarray, alpha: float) -> np.ndarray:
    """``1 / (λ + α)``, zero where ``λ + α`` is below round-off (a pseudo-inverse)."""
    d = w + alpha
    tol = len(w) * _EPS * max(float(np.max(np.abs(w))), alpha, np.finfo(float).tiny)
    out = np.zeros_like(d)
    ok = d > tol
    out[ok] = 1.0 / d[ok]
    return out


def ridge_df(eigenvalues: np.ndarray, alpha: float) -> float:
    """Effective rank ``Σ λᵢ / (λᵢ + α)`` (the ridge's degrees of freedom).

    Directions the data determine much better than the regulariser (``λ ≫ α``) count 1, those
    it swamps (``λ ≪ α``) count 0. With ``α = 0`` it is the numerical rank: the number of
    eigenvalues above ``N·ε·λmax``.
    """
    w = np.clip(np.asarray(eigenvalues, dtype=np.float64), 0.0, None)
    if alpha > 0:
        return float(np.sum(w / (w + alpha)))
    return float(np.count_nonzero(w > len(w) * _EPS * (w.max() if len(w) else 0.0)))


def ridge_df_from_factor(L: np.ndarray, alpha: float, sizes: list[int] | None = None,
                         probes: int = 64, seed: int = 0,
                         exact_max: int = EXACT_RANK_MAX) -> list[float]:
    """Effective rank ``N − α·tr((gram + αI)⁻¹)`` from the Cholesky factor, for leading sizes.

    ``tr(A⁻¹) = ‖L⁻¹‖²_F`` and ``L⁻¹`` of a leading block is the leading block of ``L⁻¹``, so one
    pass gives every leading size. Exact (a triangular inverse of a copy, ``N³/3`` flops) for
    ``N ≤ exact_max`` (default ``EXACT_RANK_MAX``); above, a Hutchinson estimate with ``probes`` Rademacher vectors
    (``N²·probes`` flops; standard deviation ≈ ``√(2·(N − df)/probes)``). ``L`` is not modified.
    """
    from scipy.linalg import blas, lapack

    N = L.shape[0]
    sizes = [N] if sizes is None else [int(s) for s in sizes]
    if alpha <= 0:
        return [float(s) for s in sizes]
    with blas_guard(N):
        if N <= exact_max:
            Linv, info = lapack.dtrtri(np.array(L, order="F"), lower=1, overwrite_c=1)
            if info != 0:  # pragma: no cover
                raise RuntimeError(f"dtrtri failed (info = {info})")
            Linv = np.tril(Linv)  # the strict upper part held leftovers of the input
            # ‖L_s⁻¹‖²_F: row i of a lower-triangular matrix lies inside every leading block
            # that contains row i, so cumulated row sums give every leading size at once.
            sq = np.cumsum(np.einsum("ij,ij->i", Linv, Linv))
            return [float(s - alpha * sq[s - 1]) for s in sizes]
        rng = np.random.default_rng(seed)
        Om = np.asfortranarray(rng.choice([-1.0, 1.0], size=(N, probes)))
        Z = blas.dtrsm(1.0, L, Om, side=0, lower=1, trans_a=0, diag=0, overwrite_b=1)
    sq = np.cumsum(np.einsum("ij,ij->i", Z, Z))  # lower-triangular solve: leading rows nest
    return [float(s - alpha * sq[s - 1] / probes) for s in sizes]


def largest_eigenvalue(apply: Callable[[np.ndarray], np.ndarray], N: int, block: int = 8,
                       iters: int = 60, tol: float = 1e-3, seed: int = 0) -> float:
    """Largest eigenvalue of a symmetric positive semi-definite operator (LOBPCG).

    ``apply(V)`` maps an ``(N, k)`` array to ``A V``. A block method, so each step is a few
    BLAS-3 products; for a matrix it costs about ``2·N²·block`` flops per iteration (and reads
    the whole matrix once). ``tol`` is relative: iterations stop once the residual norms are
    below ``tol`` times the operator's scale, which puts the eigenvalue within about ``tol²``
    of the true one. The result is a Rayleigh quotient, a lower bound of the true value.
    """
    from scipy.sparse.linalg import LinearOperator, lobpcg

    rng = np.random.default_rng(seed)
    k = min(block, max(N // 5, 1))
    if N < 5 * k or N <= 64:  # small: lobpcg is meant for large problems
        M = apply(np.eye(N))
        return float(np.linalg.eigvalsh(0.5 * (M + M.T))[-1])
    op = LinearOperator((N, N), matvec=lambda v: apply(v.reshape(N, 1)).ravel(),
                        matmat=apply, dtype=np.float64)
    X0 = rng.standard_normal((N, k))
    # lobpcg's tol is absolute: scale it by the operator (‖A x‖ / ‖x‖ of the start block, a
    # lower bound of the largest eigenvalue), or a 1e10-scale D Dᵀ never "converges".
    AX = apply(X0)
    scale = float(np.max(np.linalg.norm(AX, axis=0) / np.linalg.norm(X0, axis=0)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "did not converge" only means less than tol
        w, _ = lobpcg(op, X0, largest=True, tol=tol * max(scale, np.finfo(float).tiny),
                      maxiter=iters)
    return float(np.max(w))
