"""Streamed lag covariances and the EOF normal equations, without ever forming ``D``.

Pure numpy/scipy; no files. This module is the shared engine of ``EOF`` (replay) and of the
hyper-parameter grid (``search``).

Notation
--------
Frames ``x_s`` are the rows of ``X (T, m)``. The history at prediction time ``t`` is
``h_t = [x_t; x_{t-1}; …; x_{t-n+1}]`` (newest first, length ``N = m·n``); its target is
``x_{t+lag}``. A training window is the prediction times ``[start, start + l)``; it reads the
frames ``[start - n + 1, start + l + lag)``, i.e. ``K + l`` frames with ``K = n - 1 + lag``.
The normal equations of the window are::

    gram  = D Dᵀ = Σ_t h_t h_tᵀ          (N, N)   block (i, j) = Σ_t x_{t-i} x_{t-j}ᵀ
    cross = P Dᵀ = Σ_t x_{t+lag} h_tᵀ    (m, N)   block j      = Σ_t x_{t+lag} x_{t-j}ᵀ

and the filter is ``F = cross (gram + αI)⁻¹`` (see :mod:`telemetry_tools.control.eof`).

How they are computed
---------------------
One streaming pass accumulates, in float64, the lag covariances over the *target* frames::

    S_k = Σ_{s = start+lag}^{start+l+lag-1} x_s x_{s-k}ᵀ        k = 0 … K

with one GEMM per lag of each block of frames against its shifted copy (``dsyrk`` for ``k = 0``),
``2·m²·(K + ½)`` flops per frame. Then ``cross`` block ``j`` is exactly ``S_{lag+j}``, and
``gram`` block ``(i, i+k)`` is ``S_k`` plus ``lag + i`` outer products of the first frames of the
window minus ``lag + i`` of the last ones (block-Toeplitz up to exact edge terms). A window only
needs ``S`` plus its first and last ``K`` frames (:class:`LagSums`, ``(K+1)·m²`` numbers), so
windows that share ``start`` and grow in ``l`` are all served by one pass (checkpoints), and the
equations for every ``n ≤ n_max`` are leading blocks of the ``n_max`` ones.

Public API
----------
- :class:`LagCovariances` ``(m, n, lag, checkpoints=None, chunk=2048)``: the streaming
  accumulator. Feed it the frames of the window from frame ``start - n + 1`` on, in blocks of any
  size, with :meth:`~LagCovariances.update`; it returns a :class:`LagSums` at every checkpoint
  ``l`` reached (and :meth:`~LagCovariances.sums` gives the current one).
- :class:`LagSums`: ``.equations(n=None, target="state") -> NormalEquations`` assembles the
  (leading-``n``) normal equations; ``.lag0()`` is the ``m × m`` block ``Σ_t x_t x_tᵀ``.
- :class:`NormalEquations`: ``gram`` (F-ordered, ready for in-place LAPACK), ``cross``, ``l``,
  ``n``, ``lag``, ``m``, ``target``, ``alpha_unit`` (the mean eigenvalue per coordinate that a
  relative α multiplies), ``leading(n)``.
- :func:`normal_equations` ``(X, n, lag, start=None, l=None, target="state")``: the same for an
  in-memory array in one call.
- :class:`GridCovariance` ``(n_max, lag, start, checkpoints)``: one pass over a frames array with a
  checkpoint at every grid ``l``; ``.equations(l, n)``, and ``.score(frames, l, ns, alpha,
  eval_frames, target)`` → ``{n: per-frame residual RMS (E,)}`` through one Cholesky factor for
  every ``n`` (:class:`telemetry_tools.control.filters.FactoredFilters`).
- :func:`history_matrix`, :func:`dense_normal_equations`: the naive reference (forms ``D``), for
  tests and benchmarks only.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.progress import ProgressArg
from telemetry_tools.validation import check_points

TARGETS = ("state", "increment")


def _check_target(target: str) -> str:
    if target not in TARGETS:
        raise TTError(f"unknown EOF target {target!r}; use 'state' or 'increment'")
    return target


def _check_lag_n(n: int, lag: int) -> tuple[int, int]:
    if int(n) != n or n < 1:
        raise TTError(f"history length n must be an integer ≥ 1 (got {n})")
    if int(lag) != lag or lag < 1:
        raise TTError(f"lag must be an integer ≥ 1 frame (got {lag})")
    return int(n), int(lag)


@dataclass
class NormalEquations:
    """``gram = D Dᵀ`` and ``cross = P Dᵀ`` of one training window (float64).

    Attributes
    ----------
    gram : array (N, N)
        Symmetric, Fortran-ordered so LAPACK can factor it in place.
    cross : array (m, N)
        ``Σ_t y_t h_tᵀ`` with ``y_t = x_{t+lag}`` (state) or ``x_{t+lag} - x_t`` (increment).
    l, n, lag, m : int
        Training histories, history length, prediction lag, points per frame.
    target : str
        ``"state"`` or ``"increment"``.
    alpha_unit : float
        ``trace(Σ_t x_t x_tᵀ) / m`` over the window's prediction times: the mean eigenvalue per
        history coordinate, the unit of a relative α. It equals ``trace(gram)/N`` up to edge
        terms and, unlike it, does not depend on ``n``, so one factorisation serves every ``n``.
    """

    gram: np.ndarray
    cross: np.ndarray
    l: int  # noqa: E741
    n: int
    lag: int
    m: int
    target: str
    alpha_unit: float

    @property
    def N(self) -> int:  # noqa: N802
        """History length in numbers, ``m·n``."""
        return self.m * self.n

    def __add__(self, other: NormalEquations) -> NormalEquations:
        """The equations of both windows together: ``D Dᵀ``, ``P Dᵀ`` and the history count are
        sums over histories (windows separated by dropped frames, never spanned by one)."""
        if (self.m, self.n, self.lag, self.target) != (other.m, other.n, other.lag,
                                                       other.target):
            raise TTError("normal equations of different m, n, lag or target cannot be added")
        gram = np.empty(self.gram.shape, order="F")  # LAPACK's layout, one allocation
        np.add(self.gram, other.gram, out=gram)
        return NormalEquations(gram, self.cross + other.cross,
                               self.l + other.l, self.n, self.lag, self.m, self.target,
                               self.alpha_unit + other.alpha_unit)

    def leading(self, n: int) -> NormalEquations:
        """The equations for a shorter history (views of the leading blocks, no copy)."""
        if not 1 <= n <= self.n:
            raise TTError(f"n = {n} is outside 1 … {self.n} for these normal equations")
        k = self.m * n
        return NormalEquations(self.gram[:k, :k], self.cross[:, :k], self.l, n, self.lag,
                               self.m, self.target, self.alpha_unit)


@dataclass
class LagSums:
    """Everything a training window's normal equations need: lag covariances and edge frames.

    Attributes
    ----------
    S : array (K+1, m, m)
        ``S[k] = Σ_s x_s x_{s-k}ᵀ`` over the window's target frames, ``K = n - 1 + lag``.
    head, tail : array (K, m)
        The window's first and last ``K`` frames (float64).
    l, n, lag : int
        Training histories, the largest history length served, prediction lag.
    """

    S: np.ndarray
    head: np.ndarray
    tail: np.ndarray
    l: int  # noqa: E741
    n: int
    lag: int

    @property
    def m(self) -> int:
        return self.S.shape[1]

    def lag0(self) -> np.ndarray:
        """``Σ_t x_t x_tᵀ`` over the prediction times (block (0, 0) of ``D Dᵀ``), ``(m, m)``."""
        return self._gram_block(0, 0)

    def alpha_unit(self) -> float:
        """Mean eigenvalue per history coordinate, ``trace(Σ_t x_t x_tᵀ) / m``."""
        c, K = self.n - 1, self.S.shape[0] - 1
        # trace of block (0,0) = trace(S_0) + Σ head terms − Σ tail terms (lag outer products each)
        h, t = self.head[c:K], self.tail[c:K]
        return float((np.trace(self.S[0]) + np.einsum("ij,ij->", h, h)
                      - np.einsum("ij,ij->", t, t)) / self.m)

    def _edge(self, i: int, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Frames for the edge terms of gram block ``(i, i+k)``.

        Stream index ``s'`` counts frames from the window's first frame; prediction times are
        ``s' ∈ [c, c + l)`` with ``c = n - 1``; targets ``[K, K + l)``. Block ``(i, i+k)`` sums
        ``x_{s'} x_{s'-k}ᵀ`` over ``s' ∈ [c-i, c-i+l)`` while ``S_k`` sums over ``[K, K+l)``:
        add ``s' ∈ [c-i, K)`` (head) and remove ``s' ∈ [c-i+l, K+l)`` (tail), ``lag+i`` terms each.
        Returns ``U`` (2r, m) and ``V`` (2r, m) with the correction ``Uᵀ V``.
        """
        c, K = self.n - 1, self.S.shape[0] - 1
        lo, hi = c - i, K
        # head: s' in [lo, hi) -> head rows s' and s'-k (both >= 0 since i + k <= n - 1)
        hu = self.head[lo:hi]
        hv = self.head[lo - k:hi - k]
        # tail: s' in [lo + l, K + l) -> tail rows s' - l and s' - l - k (tail starts at stream l)
        tu = self.tail[lo:hi]
        tv = self.tail[lo - k:hi - k]
        return np.concatenate([hu, tu]), np.concatenate([hv, -tv])

    def _gram_block(self, i: int, j: int) -> np.ndarray:
        """Block ``(i, j)`` of ``D Dᵀ`` (``j ≥ i``) as a new F-ordered ``(m, m)`` array."""
        from scipy.linalg import blas

        k = j - i
        u, v = self._edge(i, k)
        # out = S_k + uᵀ v, computed as outᵀ = S_kᵀ + vᵀ u in Fortran order, in place.
        out = np.array(self.S[k].T, order="F")  # = S_kᵀ as an F array; its .T is S_k (C)
        out = blas.dgemm(1.0, v.T, u.T, beta=1.0, c=out, trans_b=1, overwrite_c=1)
        return out.T  # C-ordered view of S_k + uᵀ v

    def equations(self, n: int | None = None, target: str = "state",
                  out: np.ndarray | None = None,
                  cross_out: np.ndarray | None = None) -> NormalEquations:
        """Assemble ``D Dᵀ`` and ``P Dᵀ`` for history length ``n ≤ self.n`` (default ``self.n``).

        Exact: the same numbers (to rounding) as forming ``D`` and ``P`` for this window with
        prediction times ``[start, start + l)`` where ``start`` was fixed by ``self.n``.
        ``out``: an F-ordered float64 ``(N, N)`` array to assemble ``gram`` into (a grid reuses
        one buffer for every ``l``: first touching 2.6 GB of fresh pages at ``N = 18 040`` cost
        2-14 s on the shared machine, more than the assembly itself). ``cross_out``: a
        C-ordered float64 ``(m, N)`` array to assemble ``cross`` into, for the same reason.
        """
        _check_target(target)
        n = self.n if n is None else int(n)
        if not 1 <= n <= self.n:
            raise TTError(f"n = {n} is outside 1 … {self.n} served by these lag sums")
        m, lag = self.m, self.lag
        N = m * n
        if out is not None:
            if out.shape != (N, N) or out.dtype != np.float64 or not out.flags.f_contiguous:
                raise ValueError(f"out must be an F-ordered float64 ({N}, {N}) array")
            gram = out
        else:
            gram = np.empty((N, N), order="F")
        from telemetry_tools.control.linalg import _gemm

        for k in range(n):
            for i in range(n - k):
                j = i + k
                # Block (j, i) = S_kᵀ + vᵀ u (the transpose of _gram_block(i, j), the same
                # operations) built where it lies: S_k's C memory is S_kᵀ in F order, and the
                # edge product goes straight into it (no m × m temporaries: at n = 10, m = 1 804
                # the copies and small GEMMs of the temporaries took 14 of the 23 s of assembly
                # on the busy machine).
                u, v = self._edge(i, k)
                u, v = np.ascontiguousarray(u), np.ascontiguousarray(v)
                low = gram[j * m:(j + 1) * m, i * m:(i + 1) * m]
                low[...] = self.S[k].T
                _gemm("N", "T", m, m, u.shape[0], 1.0, v.ctypes.data, m, u.ctypes.data, m,
                      1.0, low.ctypes.data, N)
                if k:
                    gram[i * m:(i + 1) * m, j * m:(j + 1) * m] = low.T
        # The lag-0 blocks came from dsyrk (one triangle) plus exact symmetric edge terms:
        # symmetrise them so gram is exactly symmetric.
        for i in range(n):
            d = gram[i * m:(i + 1) * m, i * m:(i + 1) * m]
            d += d.T
            d *= 0.5
        if cross_out is not None:
            if cross_out.shape != (m, N) or cross_out.dtype != np.float64 \
                    or not cross_out.flags.c_contiguous:
                raise ValueError(f"cross_out must be a C-ordered float64 ({m}, {N}) array")
            cross = cross_out
        else:
            cross = np.empty((m, N))
        for j in range(n):
            cross[:, j * m:(j + 1) * m] = self.S[lag + j]
        if target == "increment":
            cross -= gram[:m, :]
        return NormalEquations(gram, cross, self.l, n, lag, m, target, self.alpha_unit())


class LagCovariances:
    """Streaming accumulator of the lag covariances of one training window.

    Feed it the frames of the window, starting with frame ``start - n + 1`` (the oldest frame of
    the first history), in consecutive blocks of any size. After ``K + l`` frames
    (``K = n - 1 + lag``) it holds the sums of a window of ``l`` training histories.

    Parameters
    ----------
    m : int
        Points per frame.
    n : int
        Largest history length to serve.
    lag : int
        Frames from the newest history frame to its target.
    checkpoints : sequence of int, optional
        Training lengths ``l`` (increasing) at which :meth:`update` returns a :class:`LagSums`.
    chunk : int
        Frames per GEMM. Smaller blocks are buffered up to this size so the products stay
        efficient whatever block size the caller streams.
    copy_snapshots : bool
        The sums :meth:`update` returns at a checkpoint are copies (default). ``False`` shares
        the accumulator's arrays (saves a ``(K+1)·m²`` copy per checkpoint: 312 MB at the
        paper's size) for a caller that has finished with each snapshot before its next
        :meth:`update`; every block must then end at the checkpoint it reaches (ValueError
        otherwise), so that no later frame is added to a snapshot before it is used.
    """

    def __init__(self, m: int, n: int, lag: int, checkpoints: Sequence[int] | None = None,
                 chunk: int = 2048, copy_snapshots: bool = True) -> None:
        n, lag = _check_lag_n(n, lag)
        if int(m) != m or m < 1:
            raise TTError(f"frames need at least one point (got m = {m})")
        self.m, self.n, self.lag = int(m), n, lag
        self.K = n - 1 + lag
        cps = sorted({int(c) for c in (checkpoints or ())})
        if cps and cps[0] < 1:
            raise TTError(f"training lengths must be ≥ 1 (got {cps[0]})")
        self._checkpoints = cps
        self.chunk = max(int(chunk), 1)
        self.S = np.zeros((self.K + 1, self.m, self.m))
        self._head = np.empty((0, self.m))
        self._carry = np.empty((0, self.m))  # the last K processed frames
        self._pending: list[np.ndarray] = []
        self._n_pending = 0
        self.frames_seen = 0  # frames received (processed + pending)
        self.copy_snapshots = bool(copy_snapshots)
        # One float64 work array for every flush: a fresh one (30 MB at m = 1 804) is new
        # pages each time, and on the 2-core VM a fresh huge page costs far more to fault in
        # than the GEMMs spend on it (1-25 s per GB measured, against 0.03 s to rewrite one).
        self._work = np.empty((0, self.m))

    @property
    def l(self) -> int:  # noqa: E743
        """Complete training histories received so far."""
        return max(self.frames_seen - self.K, 0)

    def update(self, block: np.ndarray) -> list[LagSums]:
        """Add the next frames ``(k, m)``; return the sums of every checkpoint reached."""
        x = np.asarray(block)
        if x.ndim != 2 or x.shape[1] != self.m:
            raise TTError(f"a block of frames must have shape (frames, {self.m}); got {x.shape}")
        if not np.isfinite(x).all():
            raise TTError("frames contain NaN or infinite values; drop or repair those frames "
                          "before training")
        out: list[LagSums] = []
        pos, k = 0, x.shape[0]
        while pos < k:
            take = k - pos
            if self._checkpoints:
                take = min(take, self.K + self._checkpoints[0] - self.frames_seen)
            self._pending.append(x[pos:pos + take])
            self._n_pending += take
            self.frames_seen += take
            pos += take
            if self._checkpoints and self.frames_seen == self.K + self._checkpoints[0]:
                self._flush()
                out.append(self._snapshot(self._checkpoints.pop(0), self.copy_snapshots))
                if not self.copy_snapshots and pos < k:
                    raise ValueError("with copy_snapshots=False a block must end at the "
                                     "checkpoint it reaches")
            elif self._n_pending >= self.chunk:
                self._flush()
        return out

    def sums(self, copy: bool = True) -> LagSums:
        """The sums of the window received so far (``l = frames_seen - K`` histories).

        ``copy=False`` shares the accumulator's arrays (saves ``(K+1)·m²`` numbers) for a caller
        that will not add frames afterwards.
        """
        if self.l < 1:
            raise TTError(f"not enough frames for one training history: got {self.frames_seen}, "
                          f"need at least n + lag = {self.K + 1}")
        self._flush()
        return self._snapshot(self.l, copy)

    def _flush(self) -> None:
        if not self._n_pending:
            return
        from scipy.linalg import blas

        pending, total = self._pending, self._n_pending
        self._pending, self._n_pending = [], 0
        K = self.K
        c = self._carry.shape[0]
        rows = c + total
        if self._work.shape[0] < rows:
            self._work = np.empty((max(rows, K + self.chunk), self.m))
        W = self._work[:rows]  # float64 whatever the input (one copy)
        W[:c] = self._carry
        pos = c
        for piece in pending:
            W[pos:pos + piece.shape[0]] = piece
            pos += piece.shape[0]
        if self._head.shape[0] < K:
            self._head = W[:K].copy()
        if W.shape[0] <= K:
            self._carry = W.copy()  # W is the shared work array
            return
        B = W.shape[0] - K
        Y = W[K:]
        # S_k += Σ_s y_s x_{s-k}ᵀ. k = 0 is symmetric (dsyrk, one triangle); every other lag is
        # one GEMM accumulating straight into S_k (beta = 1). Measured on an idle 2-core machine
        # this beats one wide GEMM against side-by-side shifted copies by 1.5x at m = 448 and
        # 1.24x at m = 1804 (91 vs 60 and 138 vs 112 GFLOP/s): the copies and the adds back
        # into S_k cost more memory traffic than the wider product saves.
        blas.dsyrk(1.0, Y.T, beta=1.0, c=self.S[0].T, trans=0, lower=0, overwrite_c=1)
        for k in range(1, K + 1):
            Xk = W[K - k:K - k + B]
            blas.dgemm(1.0, Xk.T, Y.T, beta=1.0, c=self.S[k].T, trans_b=1, overwrite_c=1)
        self._carry = W[-K:].copy()  # W is rewritten by the next flush

    def _snapshot(self, l: int, copy: bool = True) -> LagSums:  # noqa: E741
        S = self.S.copy() if copy else self.S
        # dsyrk fills one triangle of S_0 (the upper one in Fortran order = lower in C order);
        # mirroring it is harmless to later updates, which only ever touch that triangle.
        S0 = S[0]
        m, step = self.m, 256
        for j0 in range(0, m, step):  # row blocks: no m² index arrays
            j1 = min(j0 + step, m)
            S0[j0:j1, j1:] = S0[j1:, j0:j1].T
            d = S0[j0:j1, j0:j1]
            iu = np.triu_indices(j1 - j0, 1)
            d[iu] = d.T[iu]
        return LagSums(S, self._head.copy(), self._carry.copy(), int(l), self.n, self.lag)


def normal_equations(X: np.ndarray, n: int, lag: int, start: int | None = None,
                     l: int | None = None, target: str = "state",  # noqa: E741
                     chunk: int = 2048) -> NormalEquations:
    """``D Dᵀ`` and ``P Dᵀ`` of prediction times ``[start, start + l)`` of an in-memory array.

    ``start`` defaults to ``n - 1`` and ``l`` to every history whose target is inside ``X``.
    """
    n, lag = _check_lag_n(n, lag)
    x = check_points(X)
    start = n - 1 if start is None else int(start)
    if start < n - 1:
        raise TTError(f"start {start} is too early for n = {n}: use start ≥ {n - 1}")
    avail = x.shape[0] - start - lag
    l = avail if l is None else int(l)  # noqa: E741
    if l < 1 or l > avail:
        raise TTError(f"l = {l} training histories do not fit {x.shape[0]} frames with start "
                      f"{start} and lag {lag}; the largest l that fits is {max(avail, 0)}")
    acc = LagCovariances(x.shape[1], n, lag, chunk=chunk)
    a = start - n + 1
    step = max(chunk, 1)
    for s in range(a, start + l + lag, step):
        acc.update(x[s:min(s + step, start + l + lag)])
    return acc.sums().equations(target=target)


class GridCovariance:
    """One pass over a frames array serving a whole ``l × n`` grid (shared ``start``).

    Parameters
    ----------
    n_max : int
        Largest history length of the grid.
    lag : int
        Prediction lag in frames.
    start : int
        First training prediction time of every cell (``≥ n_max - 1``; the replay split).
    checkpoints : sequence of int
        The grid's training lengths ``l``.
    chunk : int
        Frames per GEMM.

    After :meth:`fit`, :meth:`sums` / :meth:`equations` give any checkpoint's data and
    :meth:`score` scores cells. Memory: ``(n_max + lag)·m²`` float64 per checkpoint.
    """

    def __init__(self, n_max: int, lag: int, start: int, checkpoints: Iterable[int],
                 chunk: int = 2048) -> None:
        self.n_max, self.lag = _check_lag_n(n_max, lag)
        self.start = int(start)
        if self.start < self.n_max - 1:
            raise TTError(f"start {start} is too early for n = {n_max}: use start ≥ {n_max - 1}")
        self.checkpoints = sorted({int(c) for c in checkpoints})
        if not self.checkpoints or self.checkpoints[0] < 1:
            raise TTError("the grid needs at least one training length l ≥ 1")
        self.chunk = chunk
        self._sums: dict[int, LagSums] = {}

    def fit(self, frames: np.ndarray, progress: ProgressArg = None) -> GridCovariance:
        """Accumulate every checkpoint in one pass over ``frames (T, m)`` (absolute indexing)."""
        from telemetry_tools.progress import track

        x = check_points(frames)
        a = self.start - self.n_max + 1
        b = self.start + self.checkpoints[-1] + self.lag
        if b > x.shape[0]:
            raise TTError(f"the largest training length l = {self.checkpoints[-1]} needs frames "
                          f"up to {b} but there are {x.shape[0]}; the largest l that fits is "
                          f"{max(x.shape[0] - self.start - self.lag, 0)}")
        acc = LagCovariances(x.shape[1], self.n_max, self.lag, self.checkpoints, self.chunk)
        step = max(self.chunk, 1)
        with track(progress, b - a, "lag covariances") as bar:
            for s in range(a, b, step):
                e = min(s + step, b)
                for snap in acc.update(x[s:e]):
                    self._sums[snap.l] = snap
                bar.update(e - s)
        return self

    def sums(self, l: int) -> LagSums:  # noqa: E741
        """The lag sums of checkpoint ``l``."""
        if l not in self._sums:
            raise TTError(f"l = {l} is not a checkpoint of this grid (have {sorted(self._sums)})")
        return self._sums[l]

    def equations(self, l: int, n: int | None = None,  # noqa: E741
                  target: str = "state") -> NormalEquations:
        """Normal equations of cell ``(l, n)`` (default ``n = n_max``)."""
        return self.sums(l).equations(n, target)

    def score(self, frames: np.ndarray, l: int, ns: Sequence[int],  # noqa: E741
              alpha: float | str = 1.0, eval_frames: int | None = None,
              target: str = "state") -> dict[int, np.ndarray]:
        """Per-frame residual RMS (nm, piston removed) of the evaluation frames for every ``n``.

        Evaluation prediction times are ``[start + l, start + l + eval_frames)``; one Cholesky
        factor of the ``max(ns)`` equations serves every ``n`` in ``ns``.
        """
        from telemetry_tools.control.filters import FactoredFilters

        ns = sorted({int(v) for v in ns})
        if not ns or ns[0] < 1 or ns[-1] > self.n_max:
            raise TTError(f"history lengths must be within 1 … {self.n_max} (got {ns})")
        eq = self.equations(l, ns[-1], target)
        ff = FactoredFilters(eq, alpha, overwrite=True)
        t0 = self.start + l
        return ff.residual_rms(frames, t0, eval_frames, ns)


def history_matrix(X: np.ndarray, n: int, t0: int, t1: int) -> np.ndarray:
    """``D``: the histories ``h_t`` of prediction times ``[t0, t1)`` as columns, ``(m·n, t1-t0)``.

    The naive reference: it costs ``m·n·l`` memory. For tests and benchmarks only.
    """
    x = np.asarray(X, dtype=np.float64)
    if t0 < n - 1 or t1 > x.shape[0]:
        raise TTError(f"prediction times [{t0}, {t1}) need frames [{t0 - n + 1}, {t1}) "
                      f"inside the {x.shape[0]} frames")
    return np.concatenate([x[t0 - b:t1 - b].T for b in range(n)], axis=0)


def dense_normal_equations(X: np.ndarray, n: int, lag: int, start: int, l: int,  # noqa: E741
                           target: str = "state") -> tuple[np.ndarray, np.ndarray]:
    """``(D Dᵀ, P Dᵀ)`` by forming ``D`` and ``P`` (the naive formula; tests and benchmarks)."""
    x = np.asarray(X, dtype=np.float64)
    D = history_matrix(x, n, start, start + l)
    P = x[start + lag:start + l + lag].T
    if target == "increment":
        P = P - x[start:start + l].T
    return D @ D.T, P @ D.T
