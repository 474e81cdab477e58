"""Dense symmetric solves for EOF: in-place Cholesky, eigen fallback, BLAS guards, rank estimates.

Pure numpy/scipy. Matrices are float64 and Fortran-ordered so LAPACK works in place (an ``N × N``
float64 matrix is 651 MB at ``N = 9 020``: no extra copies).

- :func:`blas_guard` ``(N)``: limits BLAS to one thread for ``N > 12 000`` (OpenBLAS 0.3.31 with
  two threads segfaulted in ``dsyrk`` / ``dpotrf`` above ``N ≈ 15 000``). Only the calls that
  cannot be blocked still need it (``eigh`` of a large matrix, a large GEMM against few columns).
- :func:`cholesky_blocked` ``(A)``, :func:`trsm_blocked` ``(L, B, trans)``: right-looking blocked
  Cholesky and blocked triangular solves, in place, on every thread: LAPACK ``dpotrf`` / BLAS
  ``dtrsm`` on diagonal blocks of ``BLOCK`` and ``dgemm`` / ``dsyrk`` updates, every call's
  dimensions at most ``CALL_MAX`` (below the size that crashed). They call scipy's own
  BLAS/LAPACK through its Cython function pointers, with a leading dimension, so sub-blocks are
  worked on where they lie (the f2py wrappers would copy a non-contiguous block).
- :func:`cholesky_inplace` ``(A, alpha)``: ``A + αI = L Lᵀ`` in place (lower; blocked above
  ``N = 12 000``); on failure restores ``A`` and returns ``None``.
- :func:`solve_ridge` ``(gram, cross, alpha)``: ``F = cross (gram + αI)⁻¹`` by Cholesky, or by an
  eigen-decomposition (with a warning giving the eigenvalue range) when the matrix is not
  positive definite.
- :func:`ridge_df` / :func:`ridge_df_from_factor`: the effective rank
  ``Σ λᵢ / (λᵢ + α) = N − α·tr((gram + αI)⁻¹)``.
- :func:`top_ritz`: block Krylov (Rayleigh–Ritz) for the largest eigenvalue of an operator;
  :func:`eigenvalue_range`: both ends of ``gram``'s spectrum from its factor (float64
  passes on the factor itself, no ``N × N`` copy; a diagnostic, to a few per cent).
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

#: Above this matrix size the calls that are not blocked (``eigh``) run on one thread, and
#: :func:`cholesky_inplace` uses the blocked factor instead of one ``dpotrf``.
SINGLE_THREAD_ABOVE = 12_000
#: Diagonal block of the blocked Cholesky. Fewer, larger calls won on the shared 2-core
#: machine (N = 9 020 under load: 4 000 → 24 GF/s, 2 048 → 13, 1 024 → 10; one thread: the
#: same rate for all); idle, 4 000-blocks gave 66 GF/s at N = 16 000 (issue 10).
BLOCK = 4_000
#: Diagonal block of the blocked triangular solves and of the Cholesky's panel (the rest GEMM).
TRSM_BLOCK = 1_024
#: The same for float32 solves (scoring with ``precision="float32"``). With many right-hand
#: sides ``strsm`` is as fast as SGEMM here, so the block size hardly matters: N = 9 020, 1 024
#: right-hand sides, measured: float64 (1 024-blocks) 0.66 s = 126 GF/s; float32 0.342 /
#: 0.346 / 0.354 / 0.360 s for 1 024 / 2 048 / 4 096 / 8 192-blocks (244-231 GF/s, 1.9×). (It
#: is with few right-hand sides, memory-bound, that float32 solves were slower: see
#: :func:`eigenvalue_range`.)
TRSM_BLOCK32 = 1_024
#: Up to this many right-hand sides a triangular solve uses the largest blocks (CALL_MAX).
FEW_RHS = 64
#: No dimension of one blocked BLAS/LAPACK call exceeds this (OpenBLAS 0.3.31 with 2 threads
#: crashed in ``dsyrk`` / ``dpotrf`` above ``N ≈ 15 000``; 8 192 leaves a margin).
CALL_MAX = 8_192
#: Up to this size the effective rank is exact (an ``N³/3`` triangular inverse); above, estimated.
EXACT_RANK_MAX = 4_000
#: Block Krylov of the eigenvalue range (:func:`eigenvalue_range`): vectors per block, passes
#: for (λ_max, λ_min), early stop once the value moves by less than this (relative) in a pass.
#: 16-vector blocks reached a given accuracy sooner than 32 or 64 (N = 9 020 random, measured
#: under load: a pass costs 1.5× / 2.3× as much and gains less).
RANGE_BLOCK = 16
RANGE_PASSES = (6, 6)
RANGE_TOL = 1e-3
#: What the eigenvalue range is tested to (relative to λ_max; to λ_min + α) at its slowest case.
RANGE_ACCURACY = 5e-2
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


class _Raw:
    """scipy's BLAS/LAPACK (``cython_blas`` / ``cython_lapack``) called through ctypes.

    Fortran calling convention: every argument by address. Matrices are addresses of an element
    of a Fortran-ordered array plus its leading dimension, so a call works on a sub-block in
    place. ctypes releases the GIL during each call.
    """

    def __init__(self) -> None:
        import scipy.linalg.cython_blas as cb
        import scipy.linalg.cython_lapack as cl

        get = ctypes.pythonapi.PyCapsule_GetPointer
        get.restype, get.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
        name = ctypes.pythonapi.PyCapsule_GetName
        name.restype, name.argtypes = ctypes.c_char_p, [ctypes.py_object]

        def fn(mod: object, sym: str, nargs: int) -> Callable[..., None]:
            cap = mod.__pyx_capi__[sym]  # type: ignore[attr-defined]
            return ctypes.CFUNCTYPE(None, *[ctypes.c_void_p] * nargs)(get(cap, name(cap)))

        self.dgemm = fn(cb, "dgemm", 13)
        self.dsyrk = fn(cb, "dsyrk", 10)
        self.dtrsm = fn(cb, "dtrsm", 11)
        self.sgemm = fn(cb, "sgemm", 13)
        self.strsm = fn(cb, "strsm", 11)
        self.dpotrf = fn(cl, "dpotrf", 5)
        self._chars = {c: ctypes.c_char(c.encode()) for c in "LRNTU"}

    def c(self, ch: str) -> ctypes._Pointer:  # type: ignore[type-arg]
        return ctypes.byref(self._chars[ch])


@functools.lru_cache(maxsize=1)
def _raw() -> _Raw:
    return _Raw()


def _i(v: int) -> ctypes._Pointer:  # type: ignore[type-arg]
    return ctypes.byref(ctypes.c_int(int(v)))


def _d(v: float) -> ctypes._Pointer:  # type: ignore[type-arg]
    return ctypes.byref(ctypes.c_double(float(v)))


def _s(v: float) -> ctypes._Pointer:  # type: ignore[type-arg]
    return ctypes.byref(ctypes.c_float(float(v)))


def _ld(A: np.ndarray) -> int:
    """Leading dimension (in elements) of a float64 or float32 array whose columns are
    contiguous (F order, or a view)."""
    if A.dtype not in (np.float64, np.float32) or A.ndim != 2:
        raise ValueError("blocked BLAS needs a float64 or float32 array with contiguous columns")
    size = A.itemsize
    if (A.shape[0] > 1 and A.strides[0] != size) or A.strides[1] % size \
            or A.strides[1] < size * A.shape[0]:
        raise ValueError("blocked BLAS needs a float64 or float32 array with contiguous columns")
    return max(A.strides[1] // size, 1)


def _at(A: np.ndarray, i: int, j: int, ld: int) -> int:
    """Address of ``A[i, j]`` (F layout with leading dimension ``ld``)."""
    return A.ctypes.data + A.itemsize * (i + j * ld)


def _gemm(ta: str, tb: str, M: int, Nc: int, K: int, alpha: float, a: int, lda: int, b: int,
          ldb: int, beta: float, c: int, ldc: int, single: bool = False) -> None:
    """``C ← α op(A) op(B) + β C`` with ``M`` and ``Nc`` tiled to at most ``CALL_MAX``
    (``single``: the operands are float32, ``sgemm``)."""
    r = _raw()
    gemm, scalar, size = (r.sgemm, _s, 4) if single else (r.dgemm, _d, 8)
    for i0 in range(0, M, CALL_MAX):
        mi = min(CALL_MAX, M - i0)
        for j0 in range(0, Nc, CALL_MAX):
            nj = min(CALL_MAX, Nc - j0)
            ai = a + size * (i0 if ta == "N" else i0 * lda)
            bj = b + size * (j0 * ldb if tb == "N" else j0)
            gemm(r.c(ta), r.c(tb), _i(mi), _i(nj), _i(K), scalar(alpha), ai, _i(lda), bj,
                 _i(ldb), scalar(beta), c + size * (i0 + j0 * ldc), _i(ldc))


def cholesky_blocked(A: np.ndarray, block: int = BLOCK) -> int:
    """Lower Cholesky factor of ``A`` in place (right-looking, blocked); returns LAPACK's info.

    ``A`` is float64 with contiguous columns (F order or a leading-block view); only its lower
    triangle is read and written, the strict upper triangle is left as it was. ``info > 0``:
    the leading minor of that order is not positive definite (the lower triangle is then
    partly overwritten). Every call's dimensions stay at or below ``CALL_MAX``, so it runs on
    every thread at any ``N``. Flops: ``N³/3``, nearly all in ``dgemm`` / ``dsyrk``.
    """
    N = A.shape[0]
    if A.shape != (N, N) or A.dtype != np.float64:
        raise ValueError("cholesky_blocked needs a square float64 matrix")
    ld = _ld(A)
    r = _raw()
    nb = max(1, min(int(block), CALL_MAX))
    info = ctypes.c_int(0)
    for k0 in range(0, N, nb):
        k1 = min(k0 + nb, N)
        b = k1 - k0
        r.dpotrf(r.c("L"), _i(b), _at(A, k0, k0, ld), _i(ld), ctypes.byref(info))
        if info.value:
            return k0 + info.value
        if k1 == N:
            break
        # panel: A[k1:, k0:k1] ← A[k1:, k0:k1] L_kk⁻ᵀ, itself blocked by columns of L_kk so
        # that dtrsm (slower than GEMM in OpenBLAS) only does a TRSM_BLOCK-wide part of it
        for i0 in range(k1, N, CALL_MAX):
            rows = min(CALL_MAX, N - i0)
            for s0 in range(k0, k1, TRSM_BLOCK):
                s1 = min(s0 + TRSM_BLOCK, k1)
                r.dtrsm(r.c("R"), r.c("L"), r.c("T"), r.c("N"), _i(rows), _i(s1 - s0),
                        _d(1.0), _at(A, s0, s0, ld), _i(ld), _at(A, i0, s0, ld), _i(ld))
                if s1 < k1:  # later columns: P[:, s1:k1] -= X[:, s0:s1] L[s1:k1, s0:s1]ᵀ
                    _gemm("N", "T", rows, k1 - s1, s1 - s0, -1.0, _at(A, i0, s0, ld), ld,
                          _at(A, s1, s0, ld), ld, 1.0, _at(A, i0, s1, ld), ld)
        # trailing update, one block column at a time: A[j0:, j0:j1] -= P[j0:] P[j0:j1]ᵀ
        for j0 in range(k1, N, nb):
            j1 = min(j0 + nb, N)
            r.dsyrk(r.c("L"), r.c("N"), _i(j1 - j0), _i(b), _d(-1.0), _at(A, j0, k0, ld),
                    _i(ld), _d(1.0), _at(A, j0, j0, ld), _i(ld))
            if j1 < N:
                _gemm("N", "T", N - j1, j1 - j0, b, -1.0, _at(A, j1, k0, ld), ld,
                      _at(A, j0, k0, ld), ld, 1.0, _at(A, j1, j0, ld), ld)
    return 0


def trsm_blocked(L: np.ndarray, B: np.ndarray, trans: bool = False,
                 block: int | None = None) -> np.ndarray:
    """Solve ``L X = B`` (or ``Lᵀ X = B`` with ``trans``) in place on ``B`` and return it.

    ``L`` (N, N) lower triangular (its strict upper triangle is not read), ``B`` (N, r); both
    float64, or both float32, with contiguous columns (``B`` may be the transpose of a
    C-ordered array). Blocked: ``?trsm`` on ``block`` rows (default ``TRSM_BLOCK``, float32
    ``TRSM_BLOCK32``), ``?gemm`` for the rest (``N²·r`` flops at the GEMM rate), every call at
    most ``CALL_MAX`` in each dimension. Leading rows nest: rows ``[:s]`` of the forward
    solution are the solution with ``L[:s, :s]``.
    """
    N = L.shape[0]
    if L.shape != (N, N) or B.shape[0] != N:
        raise ValueError(f"trsm_blocked: L {L.shape} and B {B.shape} do not match")
    if L.dtype != B.dtype:
        raise ValueError(f"trsm_blocked: L is {L.dtype} and B {B.dtype}; give one precision")
    ldl, ldb = _ld(L), _ld(B)
    nr = B.shape[1]
    if N == 0 or nr == 0:
        return B
    r = _raw()
    single = L.dtype == np.float32
    trsm, scalar = (r.strsm, _s) if single else (r.dtrsm, _d)
    if block is None:
        block = TRSM_BLOCK32 if single else TRSM_BLOCK
    # Few right-hand sides: reading L is the cost (memory-bound), so fewer, larger calls (each
    # call's threads must meet; on a busy machine that dominated: 4.2 s vs 0.8 s, N = 2 000),
    # and up to SINGLE_THREAD_ABOVE one call, as before (safe there with two threads).
    if nr > FEW_RHS:
        nb = max(1, min(int(block), CALL_MAX))
    else:
        nb = N if N <= SINGLE_THREAD_ABOVE else CALL_MAX
    starts = list(range(0, N, nb))
    for k0 in (reversed(starts) if trans else starts):
        k1 = min(k0 + nb, N)
        b = k1 - k0
        for j0 in range(0, nr, CALL_MAX):
            nj = min(CALL_MAX, nr - j0)
            trsm(r.c("L"), r.c("L"), r.c("T" if trans else "N"), r.c("N"), _i(b), _i(nj),
                 scalar(1.0), _at(L, k0, k0, ldl), _i(ldl), _at(B, k0, j0, ldb), _i(ldb))
        if not trans and k1 < N:  # B[k1:] -= L[k1:, k0:k1] X[k0:k1]
            _gemm("N", "N", N - k1, nr, b, -1.0, _at(L, k1, k0, ldl), ldl,
                  _at(B, k0, 0, ldb), ldb, 1.0, _at(B, k1, 0, ldb), ldb, single)
        elif trans and k0 > 0:  # B[:k0] -= L[k0:k1, :k0]ᵀ X[k0:k1]
            _gemm("T", "N", k0, nr, b, -1.0, _at(L, k0, 0, ldl), ldl,
                  _at(B, k0, 0, ldb), ldb, 1.0, _at(B, 0, 0, ldb), ldb, single)
    return B


def cho_solve_blocked(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``(L Lᵀ)⁻¹ B`` in place on ``B`` (two blocked triangular solves)."""
    return trsm_blocked(L, trsm_blocked(L, B), trans=True)


def _add_diagonal(A: np.ndarray, value: float) -> None:
    if value:
        i = np.arange(A.shape[0])
        A[i, i] += value


def cholesky_inplace(A: np.ndarray, alpha: float = 0.0) -> np.ndarray | None:
    """Factor ``A + αI = L Lᵀ`` in place (``A`` F-ordered, symmetric; only its lower part is used).

    Returns ``L`` (the same memory as ``A``; its strict upper triangle is left as it was), or
    ``None`` when the matrix is not positive definite, in which case ``A`` is restored. Every
    thread at any ``N``: one ``dpotrf`` up to ``SINGLE_THREAD_ABOVE``, blocked
    (:func:`cholesky_blocked`) above, where one call crashed with two threads.
    """
    if not A.flags.f_contiguous:
        raise ValueError("cholesky_inplace needs a Fortran-ordered matrix")
    diag = A.diagonal().copy()
    _add_diagonal(A, alpha)
    N = A.shape[0]
    if N <= SINGLE_THREAD_ABOVE:
        # One LAPACK call on every thread: safe at this size (the guard's threshold) and, on
        # the busy machine, faster than the blocked loop (N = 9 020: 8.4 vs 10.4 s).
        from scipy.linalg import lapack

        L, info = lapack.dpotrf(A, lower=1, clean=0, overwrite_a=1)
        if info == 0 and not np.shares_memory(L, A):  # pragma: no cover  (a wrapper copied)
            A[...] = L
    else:
        info = cholesky_blocked(A)
    if info == 0:
        return A
    # The factorisation overwrote the lower triangle and the diagonal only: the upper triangle
    # still holds A.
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
    A = as_fortran(gram) if overwrite else np.array(gram, dtype=np.float64, order="F")
    # Fᵀ = A⁻¹ crossᵀ: crossᵀ of a C-ordered (m, N) array is an F-ordered (N, m) one.
    Bt = np.asarray(cross, dtype=np.float64).T
    if not (overwrite and Bt.flags.f_contiguous):
        Bt = np.array(Bt, order="F")
    L = cholesky_inplace(A, alpha)
    if L is not None:
        # (Not dpotrs, 12 % faster idle at N = 9 020: its filter differs from these solves'
        # by κ·ε, 1.4e-9 relative on a frozen-flow gram with κ ≈ 10⁷, measured; results keep
        # today's values.)
        X = cho_solve_blocked(L, Bt)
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


def _lower_row_squares(A: np.ndarray, rows: int = 256) -> np.ndarray:
    """``Σ_j A[i, j]²`` over the lower triangle (``j ≤ i``) of every row ``i`` of ``A``.

    The strict upper part of ``A`` is ignored (``dtrtri`` leaves the input's leftovers there).
    Rows go through a C-ordered buffer of ``rows`` rows, zeroed above the diagonal, so the sums
    are those of ``einsum`` over ``np.tril(A)`` (bit-equal: each row is summed alone) without
    a second ``N × N`` array, whose fresh pages cost more than the sums.
    """
    N = A.shape[0]
    out = np.empty(N)
    buf = np.empty((min(rows, N), A.shape[1]))
    for i0 in range(0, N, rows):
        i1 = min(i0 + rows, N)
        b = buf[:i1 - i0]
        b[...] = A[i0:i1]
        for r in range(i1 - i0):
            b[r, i0 + r + 1:] = 0.0
        np.einsum("ij,ij->i", b, b, out=out[i0:i1])
    return out


def ridge_df_from_factor(L: np.ndarray, alpha: float, sizes: list[int] | None = None,
                         probes: int = 64, seed: int = 0,
                         exact_max: int = EXACT_RANK_MAX) -> list[float]:
    """Effective rank ``N − α·tr((gram + αI)⁻¹)`` from the Cholesky factor, for leading sizes.

    ``tr(A⁻¹) = ‖L⁻¹‖²_F`` and ``L⁻¹`` of a leading block is the leading block of ``L⁻¹``, so one
    pass gives every leading size. Exact (a triangular inverse of a copy, ``N³/3`` flops) for
    ``N ≤ exact_max`` (default ``EXACT_RANK_MAX``); above, a Hutchinson estimate with ``probes`` Rademacher vectors
    (``N²·probes`` flops; standard deviation ≈ ``√(2·(N − df)/probes)``). ``L`` is not modified.
    """
    from scipy.linalg import lapack

    N = L.shape[0]
    sizes = [N] if sizes is None else [int(s) for s in sizes]
    if alpha <= 0:
        return [float(s) for s in sizes]
    if N <= exact_max:
        Linv, info = lapack.dtrtri(np.array(L, order="F"), lower=1, overwrite_c=1)
        if info != 0:  # pragma: no cover
            raise RuntimeError(f"dtrtri failed (info = {info})")
        # ‖L_s⁻¹‖²_F: row i of a lower-triangular matrix lies inside every leading block
        # that contains row i, so cumulated row sums give every leading size at once.
        sq = np.cumsum(_lower_row_squares(Linv))
        return [float(s - alpha * sq[s - 1]) for s in sizes]
    rng = np.random.default_rng(seed)
    Om = np.asfortranarray(rng.choice([-1.0, 1.0], size=(N, probes)))
    Z = trsm_blocked(L, Om)
    sq = np.cumsum(np.einsum("ij,ij->i", Z, Z))  # lower-triangular solve: leading rows nest
    return [float(s - alpha * sq[s - 1] / probes) for s in sizes]


def top_ritz(apply: Callable[[np.ndarray], np.ndarray], N: int, block: int = 16,
             passes: int = 12, tol: float = 1e-4, seed: int = 0, dtype: type = np.float64,
             vectors: int = 4) -> tuple[float, np.ndarray]:
    """Largest eigenvalue of a symmetric operator and its leading Ritz vectors (block Krylov).

    Rayleigh–Ritz on the whole block Krylov space ``[V, A V, A² V, …]`` (``V``: ``block``
    random vectors from ``default_rng(seed)``, every new block orthogonalised twice against all
    earlier ones), ``apply(V)`` once per pass. Stops after ``passes`` passes or once the largest
    Ritz value moved by less than ``tol`` (relative) in one pass. For a matrix one pass reads it
    once (memory-bound for small blocks: the block size is nearly free), so the cost is the
    number of passes. The largest Ritz value is a lower bound of the largest eigenvalue; its
    error falls like the square of the Ritz vector's angle (a spectrum with a gap below the top
    converges in a few passes; a continuous edge, as of a random matrix, like ``1/passes²``).

    Returns the largest Ritz value and the ``vectors`` leading Ritz vectors ``(N, vectors)``
    (float64). ``apply`` is given blocks in ``dtype`` (float32 halves the bytes a matrix
    operator reads per pass).
    """
    rng = np.random.default_rng(seed)
    b = max(1, min(int(block), N))
    if N <= max(64, 4 * b):  # small: the dense operator is cheaper than any iteration
        M = np.asarray(apply(np.eye(N, dtype=dtype)), dtype=np.float64)
        w, U = np.linalg.eigh(0.5 * (M + M.T))
        return float(w[-1]), U[:, ::-1][:, :vectors]
    passes = max(1, min(int(passes), N // b - 1))
    # The basis and the projection stay float64 whatever ``dtype``: float32 orthogonalisation
    # loses the basis' orthogonality against a dominant direction (a Ritz value above the top
    # eigenvalue, measured on a turbulence gram with λ₁/λ₂ = 2·10⁴).
    K = np.empty((N, b * (passes + 1)), order="F")  # orthonormal basis
    T = np.zeros((b * passes, b * passes))  # Kᵀ A K
    K[:, :b] = np.linalg.qr(rng.standard_normal((N, b)))[0]
    theta, prev, u = 0.0, None, None
    for j in range(passes):
        q0, q1 = j * b, (j + 1) * b
        AQ = np.asarray(apply(np.asfortranarray(K[:, q0:q1], dtype=dtype)), dtype=np.float64)
        # The rest is small (N × a few hundred): on one thread. Two threads' hand-overs cost
        # more than these products themselves, badly so on a busy machine (measured: 0.3 s per
        # 200 × 200 eigh under load).
        with _one_blas_thread():
            C = K[:, :q1].T @ AQ  # new columns of the projected operator
            T[:q1, q0:q1] = C
            T[q0:q1, :q0] = C[:q0].T
            w, U = np.linalg.eigh(0.5 * (T[:q1, :q1] + T[:q1, :q1].T))
            theta, u = float(w[-1]), U[:, ::-1][:, :vectors]
            if prev is not None and abs(theta - prev) <= tol * abs(theta):
                break
            prev = theta
            if j + 1 < passes:
                W = AQ - K[:, :q1] @ C
                W -= K[:, :q1] @ (K[:, :q1].T @ W)  # twice is enough (Kahan)
                K[:, q1:q1 + b] = np.linalg.qr(W)[0]
    with _one_blas_thread():
        return theta, K[:, :u.shape[0]] @ u


def _one_blas_thread() -> contextlib.AbstractContextManager[object]:
    """BLAS on one thread for the enclosed (small) calls."""
    return _blas_controller().limit(limits=1, user_api="blas")


@functools.lru_cache(maxsize=1)
def _blas_controller() -> object:
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController()


def eigenvalue_range(L: np.ndarray, alpha: float, passes: tuple[int, int] = RANGE_PASSES,
                     block: int = RANGE_BLOCK, tol: float = RANGE_TOL,
                     seed: int = 0) -> tuple[float, float]:
    """Smallest and largest eigenvalue of ``gram`` from its Cholesky factor ``L Lᵀ = gram + αI``.

    Both by :func:`top_ritz` (block Krylov, stopping early once the value settles) in float64
    on ``L`` itself: no copy of an ``N × N`` matrix (a fresh one costs page faults, seconds per
    GB on the first call), one pass reads the lower triangle twice (``8·N²`` bytes, what one
    product with a full float32 copy read; float32 triangular solves with these 16 vectors
    were slower than float64 ones in OpenBLAS, unlike those with many right-hand sides), on
    one BLAS thread (memory-bound; see :func:`largest_from_factor`):

    - largest: iterations on ``L Lᵀ`` (two ``dtrmm``); ``λ_max = θ − α`` with ``θ`` the largest
      Ritz value, a Rayleigh quotient: a lower bound;
    - smallest: iterations on ``(L Lᵀ)⁻¹`` (two ``dtrsm``); ``λ_min = 1/μ − α`` with ``μ`` the
      largest Ritz value: an upper bound, accurate relative to ``λ_min + α``.

    A diagnostic (the conditioning of the ridge system), reported to a few per cent: the error
    falls like the square of the Ritz vectors' angle, fast where the spectrum has a gap below
    its end (turbulence: converged to ``tol`` in a few passes), slowest at a continuous edge
    (random data, Marchenko–Pastur; ``N = 9 020``, 16-vector blocks, measured: λ_max 3.2e-2
    low after 6 passes, 7.6e-3 after 10; λ_min 2.6e-2 of ``λ_min + α`` high after 6, 1.2e-3
    after 10). The default passes (``RANGE_PASSES``) keep both within ``RANGE_ACCURACY`` there.
    Returns ``(λ_min, λ_max)``; ``L`` is not modified (its strict upper triangle is not read).
    """
    # (Both ends at once in two threads, one BLAS thread each, was no faster under load:
    # 3.5 vs 3.2 s at N = 9 020, measured.)
    hi = largest_from_factor(L, alpha, passes[0], block, tol, seed)
    return smallest_from_factor(L, alpha, passes[1], block, tol, seed + 1), hi


def largest_from_factor(L: np.ndarray, alpha: float, passes: int = RANGE_PASSES[0],
                        block: int = RANGE_BLOCK, tol: float = RANGE_TOL,
                        seed: int = 0) -> float:
    """``λ_max`` of ``gram`` as :func:`eigenvalue_range` computes it (passes on ``L Lᵀ``)."""
    from scipy.linalg import blas

    N = L.shape[0]

    def llt(V: np.ndarray) -> np.ndarray:  # (L Lᵀ) V
        X = blas.dtrmm(1.0, L, V, lower=1, trans_a=1)  # (V may be the basis: no overwrite)
        return blas.dtrmm(1.0, L, X, lower=1, overwrite_b=1)

    # One BLAS thread: a product with 16 columns is memory-bound and OpenBLAS splits it by
    # columns, so two threads each stream all of L (N = 9 020 under load, measured: dtrmm
    # 0.075 s on one thread, 0.12-0.13 s on two; dtrsm alike).
    with _one_blas_thread():
        theta = top_ritz(llt, N, block, passes, tol, seed, vectors=1)[0]
    return theta - alpha


def smallest_from_factor(L: np.ndarray, alpha: float, passes: int = RANGE_PASSES[1],
                         block: int = RANGE_BLOCK, tol: float = RANGE_TOL,
                         seed: int = 1) -> float:
    """``λ_min`` of ``gram`` as :func:`eigenvalue_range` computes it (passes on
    ``(L Lᵀ)⁻¹``; ``1/μ − α`` from its largest Ritz value ``μ``)."""
    from scipy.linalg import blas

    N = L.shape[0]

    def inv(V: np.ndarray) -> np.ndarray:  # (L Lᵀ)⁻¹ V
        X = blas.dtrsm(1.0, L, V, lower=1)  # (V may be the basis: no overwrite)
        return blas.dtrsm(1.0, L, X, lower=1, trans_a=1, overwrite_b=1)

    with _one_blas_thread():  # (memory-bound: see largest_from_factor)
        mu = top_ritz(inv, N, block, passes, tol, seed, vectors=1)[0]
    return max(1.0 / mu - alpha, 0.0)
