"""EOF predictive filters: ``F = P Dᵀ (D Dᵀ + αI)⁻¹`` from streamed lag covariances.

Pure numpy/scipy; no files. Notation as in :mod:`telemetry_tools.control.covariance`: history
``h_t = [x_t; x_{t-1}; …; x_{t-n+1}]`` (newest first, ``N = m·n``), target ``x_{t+lag}``,
prediction ``F h_t`` made at ``t`` for frame ``t + lag``.

Public API
----------
- :class:`EOF` ``(n=5, alpha=1.0, lag=2, target="state")``: scikit-learn style estimator.
  ``fit(X)`` trains on every history of ``X (T, m)`` whose target is inside ``X`` (prediction
  times ``n-1 … T-lag-1``, ``l = T-n+1-lag``); ``partial_fit(block)`` streams the same frames in
  blocks of any size (identical result); ``finalize()`` solves now (otherwise the first access to
  a fitted attribute or ``predict`` does); ``predict(X)`` returns the predictions made at
  ``t = n-1 … T-1``, shape ``(T-n+1, m)``. Fitted: ``filter_ (m, N)`` (columns grouped newest
  frame first), ``n_train_``, ``alpha_`` (absolute α used), ``eigenvalues_`` (min, max of
  ``D Dᵀ``), ``rank_`` (effective rank, see below), ``full_rank_`` (``n`` × the numerical rank of
  one frame's covariance), ``spectrum_`` (eigenvalues of the lag-0 block ``Σ x_t x_tᵀ``,
  descending), ``method_`` (``"cholesky"`` or ``"eigh"``).
- :func:`parse_alpha` ``(value) -> (float, relative)`` and :func:`resolve_alpha`
  ``(value, alpha_unit) -> float``: ``alpha`` is in data units squared (nm² for OPD); a string
  ``"1e-6rel"`` means that fraction of the mean eigenvalue per coordinate,
  ``trace(Σ_t x_t x_tᵀ)/m`` over the training prediction times (= ``trace(D Dᵀ)/N`` up to edge
  terms, but independent of ``n`` so one factorisation serves a grid's every ``n``).
- :class:`FactoredFilters` ``(equations, alpha)``: one Cholesky factor ``L`` of the ``n_max``
  system serves every ``n ≤ n_max`` (the factor of a leading block is the leading block of the
  factor; ``G = (P Dᵀ) L⁻ᵀ`` has leading columns equal to the smaller problem's).
  ``filter(n)``, ``rank(ns)``, ``residual_rms(frames, t0, E, ns)`` → ``{n: (E,)}``, the
  evaluation frames scored for every ``n`` in one pass over them, by whichever of two exact
  schemes costs less (:func:`score_costs`): a running sum over history blocks,
  ``F_n h = Σ_{b<n} G_b z_b`` with ``z = L⁻¹ h_{n_max}`` (``N²·E`` in a triangular solve plus
  ``2·m·N·E``), or explicit filters (``m·N_n²`` each) applied by one GEMM per ``n``
  (``2·m·N_n·E``) — the second wins for a few ``n`` (annealing, single cells) and for a whole
  grid when ``N ≪ E``.
- :class:`EigenFilters` ``(equations)``: one eigen-decomposition serves many α for one ``(l, n)``
  (``filter(alpha)``, ``residual_rms(frames, t0, E, alphas)``). It costs ≈ 7× a Cholesky solve
  once, then ``2·m·N²`` per filter (or ``2·m·N·E`` per scored α); it pays from ≈ 14 α values
  on (DESIGN.md, ``N = 5 412``; ``benchmarks/bench_eof.py`` measures it here).
- :func:`residual_rms` ``(frames, l, n, alpha, lag, start, eval_frames, target)``: per-frame
  residual RMS (nm, piston removed) of one cell, evaluation prediction times
  ``[start + l, start + l + E)``, as ``tt replay`` scores it.

Effective rank
--------------
``rank_`` is the ridge's degrees of freedom rounded, ``Σ λᵢ/(λᵢ + α) = N − α·tr((D Dᵀ + αI)⁻¹)``:
directions the data determine much better than the regulariser count 1, those α swamps count 0
(with ``α = 0``: the number of eigenvalues above ``N·ε·λmax``). Exact for ``N ≤ 4 000``, above
that a 64-probe Hutchinson estimate (± ≈ ``√(2(N − df)/64)``). Data with piston/tip/tilt removed
have ``3n`` null directions, so ``full_rank_`` (``n`` × the numerical rank of one frame's
covariance) is the rank such data can reach. :class:`EOF` warns when ``rank_ < 0.7·full_rank_``
(almost a third of the history directions are not determined by the training data; on the
paper's 48 px case the long, good windows reach 0.93-1.0 of it, the default 24 px case 0.80, the
short windows where EOF is worse than no prediction 0.15-0.59) and when
``n_train_ < 10·m·n`` (EOF needs ``l`` of tens of times ``m·n`` before it beats no prediction).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from telemetry_tools.control.covariance import (
    LagCovariances,
    NormalEquations,
    _check_lag_n,
    _check_target,
    normal_equations,
)
from telemetry_tools.errors import TTError

#: Up to this ``N`` :class:`EOF` computes the whole spectrum of ``D Dᵀ`` (exact extremes).
SPECTRUM_EXACT_MAX = 2_000
_SCORE_CHUNK = 1024
#: Measured rate of a triangular solve with many right-hand sides over a GEMM of the same flops
#: (OpenBLAS 0.3.31, 2 cores: ≈ 38 vs 52 GF/s); weights the two scoring schemes' flop counts.
TRSM_SLOWDOWN = 1.35


def score_costs(m: int, ns: Sequence[int], E: int) -> dict[str, float]:
    """GEMM-equivalent flops of scoring ``E`` frames for every ``n`` in ``ns`` by each scheme.

    ``"running"``: ``z = L⁻¹ h`` (``N_top²·E`` triangular) then ``Σ_b G_b z_b``
    (``2·m·N_top·E``); ``"filters"``: ``F_n = G_n L_n⁻¹`` (``m·N_n²`` triangular) then
    ``F_n h`` (``2·m·N_n·E``) for each ``n``.
    """
    top = m * max(ns)
    running = TRSM_SLOWDOWN * top * top * E + 2.0 * m * top * E
    filters = sum(TRSM_SLOWDOWN * m * (m * n) ** 2 + 2.0 * m * (m * n) * E for n in ns)
    return {"running": running, "filters": filters}


def parse_alpha(value: float | int | str) -> tuple[float, bool]:
    """``(number, relative)`` from ``1.0``, ``"6333"`` or ``"1e-6rel"`` (relative form).

    Raises TTError for anything else, for negative values and for NaN.
    """
    rel = False
    if isinstance(value, str):
        s = value.strip().lower().replace(" ", "")
        if s.endswith("rel"):
            rel, s = True, s[:-3]
        try:
            v = float(s)
        except ValueError:
            raise TTError(f"alpha must be a number ≥ 0 in data units squared, or a fraction of "
                          f"the mean eigenvalue like '1e-6rel'; got {value!r}") from None
    elif isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool):
        v = float(value)
    else:
        raise TTError(f"alpha must be a number or a string like '1e-6rel'; got {value!r}")
    if not math.isfinite(v) or v < 0:
        raise TTError(f"alpha must be finite and ≥ 0 (got {value!r}); it is the ridge "
                      "regularisation in data units squared")
    return v, rel


def resolve_alpha(value: float | int | str, alpha_unit: float) -> float:
    """Absolute α: the number itself, or ``fraction × alpha_unit`` for the relative form."""
    v, rel = parse_alpha(value)
    return v * float(alpha_unit) if rel else v


def _histories(x: np.ndarray, t0: int, t1: int, n: int) -> np.ndarray:
    """Rows ``h_tᵀ`` for ``t ∈ [t0, t1)``, C-ordered ``(t1 - t0, m·n)`` float64."""
    m = x.shape[1]
    H = np.empty((t1 - t0, m * n))
    for b in range(n):
        H[:, b * m:(b + 1) * m] = x[t0 - b:t1 - b]
    return H


def _eval_window(frames: np.ndarray, t0: int, E: int | None, n: int,
                 lag: int) -> tuple[np.ndarray, int]:
    x = np.asarray(frames)
    if x.ndim != 2:
        raise TTError(f"frames must be a (frames, points) array, got shape {x.shape}")
    avail = x.shape[0] - lag - t0
    E = avail if E is None else int(E)
    if t0 < n - 1:
        raise TTError(f"evaluation starts at prediction time {t0} but a history of n = {n} "
                      f"needs t ≥ {n - 1}")
    if E < 1 or E > avail:
        raise TTError(f"{E} evaluation frames do not fit: from prediction time {t0} with lag "
                      f"{lag} the {x.shape[0]} frames leave {max(avail, 0)}")
    return x, E


def _rms(R: np.ndarray) -> np.ndarray:
    from telemetry_tools.metrics import rms_lastaxis

    return rms_lastaxis(R, remove_piston=True)


class FactoredFilters:
    """Filters for every ``n ≤ n_max`` of one training window from one Cholesky factor.

    Parameters
    ----------
    equations : NormalEquations
        The ``n_max`` normal equations (any ``target``).
    alpha : float or str
        Absolute (data units²) or relative (``"1e-6rel"``) regularisation.
    overwrite : bool
        Factor ``equations.gram`` and solve into ``equations.cross`` in place (saves ``N²``).
    rms_fn : callable, optional
        Per-frame score of residual rows ``(k, m) -> (k,)``; default the RMS over the points with
        piston removed. DM modal coefficients use their Euclidean norm (the pupil RMS in nm).

    Attributes
    ----------
    alpha_ : float
        Absolute α used.
    method_ : str
        ``"cholesky"``, or ``"eigh"`` when ``D Dᵀ + αI`` was not positive definite (then every
        ``n`` falls back to its own eigen-decomposition, with a warning).
    """

    def __init__(self, equations: NormalEquations, alpha: float | str = 1.0,
                 overwrite: bool = False, rms_fn: Any = None) -> None:
        from scipy.linalg import blas

        from telemetry_tools.control.linalg import as_fortran, blas_guard, cholesky_inplace

        eq = equations
        self.rms_fn = rms_fn or _rms
        self.m, self.n_max, self.lag, self.target = eq.m, eq.n, eq.lag, eq.target
        self.l = eq.l
        self.alpha_ = resolve_alpha(alpha, eq.alpha_unit)
        A = as_fortran(eq.gram) if overwrite else np.array(eq.gram, dtype=np.float64, order="F")
        C = eq.cross if overwrite and eq.cross.flags.c_contiguous else np.array(eq.cross)
        N = A.shape[0]
        L = cholesky_inplace(A, self.alpha_)
        if L is None:
            warnings.warn(f"EOF: D Dᵀ + αI is not positive definite at α = {self.alpha_:.4g} "
                          f"(l = {eq.l}, n = {eq.n}); each n falls back to an eigen-"
                          "decomposition. Use a larger alpha.", RuntimeWarning, stacklevel=2)
            self.method_ = "eigh"
            self._eq = NormalEquations(A, C, eq.l, eq.n, eq.lag, eq.m, eq.target, eq.alpha_unit)
            self.L = self.G = None
            return
        self.method_ = "cholesky"
        with blas_guard(N):
            # Gᵀ = L⁻¹ crossᵀ (crossᵀ of a C array is an F array: solved in place)
            Gt = blas.dtrsm(1.0, L, C.T, side=0, lower=1, trans_a=0, diag=0, overwrite_b=1)
        self.L = L
        self.G = Gt.T  # (m, N)
        self._eq = None

    def filter(self, n: int) -> np.ndarray:
        """``F_n = G_n L_n⁻¹`` (``(m, m·n)``), equal to a separate fit with history length ``n``."""
        from scipy.linalg import blas

        from telemetry_tools.control.linalg import blas_guard

        self._check_n(n)
        if self.method_ == "eigh":
            return EigenFilters(self._eq.leading(n)).filter(self.alpha_)
        k = self.m * n
        with blas_guard(k):
            Ft = blas.dtrsm(1.0, self.L[:k, :k], np.array(self.G[:, :k].T, order="F"), side=0,
                            lower=1, trans_a=1, diag=0, overwrite_b=1)
        return Ft.T

    def rank(self, ns: Sequence[int]) -> dict[int, float]:
        """Effective rank ``Σ λ/(λ+α)`` of ``D Dᵀ`` for each ``n`` (see the module docstring)."""
        from telemetry_tools.control.linalg import ridge_df, ridge_df_from_factor

        ns = [int(v) for v in ns]
        for n in ns:
            self._check_n(n)
        if self.method_ == "eigh":
            from scipy.linalg import eigvalsh

            return {n: ridge_df(eigvalsh(self._eq.leading(n).gram), self.alpha_) for n in ns}
        dfs = ridge_df_from_factor(self.L, self.alpha_, [self.m * n for n in ns])
        return dict(zip(ns, dfs, strict=True))

    def _check_n(self, n: int) -> None:
        if not 1 <= int(n) <= self.n_max:
            raise TTError(f"n = {n} is outside 1 … {self.n_max} for these filters")

    def residual_rms(self, frames: np.ndarray, t0: int, E: int | None = None,
                     ns: Sequence[int] | None = None, chunk: int = _SCORE_CHUNK,
                     scheme: str = "auto") -> dict[int, np.ndarray]:
        """Per-frame residual RMS (piston removed) for prediction times ``[t0, t0 + E)``.

        ``frames`` is the whole array (absolute indexing); targets are ``t + lag``. Returns
        ``{n: (E,)}`` for every ``n`` in ``ns`` (default ``1 … n_max``). ``scheme`` is
        ``"running"``, ``"filters"`` or ``"auto"`` (the cheaper by :func:`score_costs`); both
        give the same numbers to rounding.
        """
        if scheme not in ("auto", "running", "filters"):
            raise TTError(f"scheme must be 'auto', 'running' or 'filters', got {scheme!r}")
        from scipy.linalg import blas

        from telemetry_tools.control.linalg import blas_guard

        ns = sorted({int(v) for v in (ns if ns is not None else range(1, self.n_max + 1))})
        for n in ns:
            self._check_n(n)
        if self.method_ == "eigh":
            return {n: EigenFilters(self._eq.leading(n), rms_fn=self.rms_fn).residual_rms(
                frames, t0, E, [self.alpha_], chunk)[self.alpha_] for n in ns}
        nmax, m, lag = ns[-1], self.m, self.lag
        x, E = _eval_window(frames, t0, E, self.n_max, lag)
        k = m * nmax
        out = {n: np.empty(E) for n in ns}
        if scheme == "auto":
            cost = score_costs(m, ns, E)
            scheme = "filters" if cost["filters"] < cost["running"] else "running"
        if scheme == "filters":
            self._score_with_filters(x, t0, E, ns, out, chunk)
            return out
        L = self.L if nmax == self.n_max else self.L[:k, :k]
        if nmax != self.n_max:
            L = np.array(L, order="F")  # trsm needs a contiguous factor
        tmp = None
        for c0 in range(t0, t0 + E, chunk):
            c1 = min(c0 + chunk, t0 + E)
            H = _histories(x, c0, c1, nmax)
            with blas_guard(k):
                # Zᵀ rows: z_t = L⁻¹ h_t, solved in place on Hᵀ (an F array)
                blas.dtrsm(1.0, L, H.T, side=0, lower=1, trans_a=0, diag=0, overwrite_b=1)
            R = np.array(x[c0 + lag:c1 + lag], dtype=np.float64)
            if self.target == "increment":
                R -= x[c0:c1]
            if tmp is None or tmp.shape[0] != c1 - c0:
                tmp = np.empty((c1 - c0, m))
            for b in range(nmax):
                np.matmul(H[:, b * m:(b + 1) * m], self.G[:, b * m:(b + 1) * m].T, out=tmp)
                R -= tmp
                if b + 1 in out:
                    out[b + 1][c0 - t0:c1 - t0] = self.rms_fn(R)
        return out


    def _score_with_filters(self, x: np.ndarray, t0: int, E: int, ns: list[int],
                            out: dict[int, np.ndarray], chunk: int) -> None:
        """Explicit filters, one GEMM per ``n`` over the shared history rows of a chunk."""
        from telemetry_tools.control.linalg import blas_guard

        m, lag = self.m, self.lag
        Fts = {n: self.filter(n).T for n in ns}  # (m·n, m) F-ordered: GEMM reads it in place
        tmp = np.empty((min(chunk, E), m))
        for c0 in range(t0, t0 + E, chunk):
            c1 = min(c0 + chunk, t0 + E)
            H = _histories(x, c0, c1, ns[-1])
            Y = np.asarray(x[c0 + lag:c1 + lag], dtype=np.float64)
            if self.target == "increment":
                Y = Y - x[c0:c1]
            R = tmp[:c1 - c0]
            for n in ns:
                k = m * n
                with blas_guard(k):
                    np.matmul(H[:, :k], Fts[n], out=R)  # a strided view: BLAS uses its lda
                R -= Y  # the sign does not change the RMS
                out[n][c0 - t0:c1 - t0] = self.rms_fn(R)


class EigenFilters:
    """Filters for many α of one ``(l, n)`` from one eigen-decomposition ``D Dᵀ = V Λ Vᵀ``.

    ``F_α = (P Dᵀ V) (Λ + αI)⁻¹ Vᵀ``. Directions with ``λ + α`` below round-off are dropped
    (a pseudo-inverse), so ``α = 0`` works on rank-deficient data.

    Parameters
    ----------
    equations : NormalEquations
    overwrite : bool
        Decompose ``equations.gram`` in place.
    rms_fn : callable, optional
        Per-frame score of residual rows, as for :class:`FactoredFilters`.
    """

    def __init__(self, equations: NormalEquations, overwrite: bool = False,
                 rms_fn: Any = None) -> None:
        self.rms_fn = rms_fn or _rms
        from scipy.linalg import eigh

        from telemetry_tools.control.linalg import as_fortran, blas_guard

        eq = equations
        self.m, self.n, self.lag, self.target = eq.m, eq.n, eq.lag, eq.target
        self.alpha_unit = eq.alpha_unit
        A = as_fortran(eq.gram) if overwrite else np.array(eq.gram, dtype=np.float64, order="F")
        with blas_guard(A.shape[0]):
            self.eigenvalues, self.V = eigh(A, lower=True, overwrite_a=True, check_finite=False)
        self.BV = np.asarray(eq.cross) @ self.V  # (m, N)

    def _inverse(self, alpha: float | str) -> np.ndarray:
        from telemetry_tools.control.linalg import _safe_inverse

        return _safe_inverse(self.eigenvalues, resolve_alpha(alpha, self.alpha_unit))

    def filter(self, alpha: float | str) -> np.ndarray:
        """``F_α`` ``(m, m·n)``; costs ``2·m·N²`` flops."""
        return (self.BV * self._inverse(alpha)) @ self.V.T

    def residual_rms(self, frames: np.ndarray, t0: int, E: int | None = None,
                     alphas: Sequence[float | str] = (1.0,),
                     chunk: int = _SCORE_CHUNK) -> dict[Any, np.ndarray]:
        """Per-frame residual RMS (piston removed) for each α (keys as given), ``(E,)`` each.

        ``Vᵀ h_t`` is computed once per frame, then each α costs ``2·m·N`` flops per frame.
        """
        x, E = _eval_window(frames, t0, E, self.n, self.lag)
        inv = {a: self._inverse(a) for a in alphas}
        out = {a: np.empty(E) for a in alphas}
        for c0 in range(t0, t0 + E, chunk):
            c1 = min(c0 + chunk, t0 + E)
            Q = _histories(x, c0, c1, self.n) @ self.V  # rows (Vᵀ h_t)ᵀ
            Y = np.array(x[c0 + self.lag:c1 + self.lag], dtype=np.float64)
            if self.target == "increment":
                Y -= x[c0:c1]
            for a in alphas:
                R = Y - (Q * inv[a]) @ self.BV.T
                out[a][c0 - t0:c1 - t0] = self.rms_fn(R)
        return out


def residual_rms(frames: np.ndarray, l: int, n: int, alpha: float | str = 1.0,  # noqa: E741
                 lag: int = 2, start: int | None = None, eval_frames: int | None = None,
                 target: str = "state") -> np.ndarray:
    """Per-frame residual RMS (nm, piston removed) of one EOF cell, as ``tt replay`` scores it.

    Training prediction times ``[start, start + l)`` (``start`` defaults to ``n - 1``), evaluation
    prediction times ``[start + l, start + l + E)`` with targets ``lag`` frames later; ``E``
    defaults to every frame left. Returns ``(E,)``.
    """
    n, lag = _check_lag_n(n, lag)
    _check_target(target)
    start = n - 1 if start is None else int(start)
    eq = normal_equations(frames, n, lag, start, l, target)
    ff = FactoredFilters(eq, alpha, overwrite=True)
    return ff.residual_rms(frames, start + int(l), eval_frames, [n])[n]


class EOF:
    """EOF predictive filter ``F = P Dᵀ (D Dᵀ + αI)⁻¹`` (scikit-learn style).

    Parameters
    ----------
    n : int
        History length in frames (``≥ 1``).
    alpha : float or str
        Ridge regularisation in data units squared (nm² for OPD; 1 rad² at 500 nm ≈ 6 333 nm²),
        or a fraction of the mean eigenvalue per coordinate such as ``"1e-6rel"``.
    lag : int
        Frames between the newest history frame and the predicted one (``≥ 1``).
    target : str
        ``"state"`` fits ``x(t+lag)``; ``"increment"`` fits ``x(t+lag) − x(t)`` and predicts
        ``x(t) + F h_t``, so the regularisation shrinks toward "no prediction" instead of zero.
    chunk : int
        Frames per GEMM in the covariance pass.

    Attributes are listed in the module docstring; they are computed by :meth:`finalize`, which
    runs by itself on first access after :meth:`fit` / :meth:`partial_fit`.
    """

    def __init__(self, n: int = 5, alpha: float | str = 1.0, lag: int = 2,
                 target: str = "state", chunk: int = 2048) -> None:
        self.n = n
        self.alpha = alpha
        self.lag = lag
        self.target = target
        self.chunk = chunk
        self._acc: LagCovariances | None = None
        self._earlier: NormalEquations | None = None  # runs closed by break_run()
        self._released = False
        self._fitted: dict[str, Any] | None = None

    # -- training --------------------------------------------------------------------------
    def _validate(self) -> None:
        _check_lag_n(self.n, self.lag)
        _check_target(self.target)
        parse_alpha(self.alpha)

    def fit(self, X: np.ndarray) -> EOF:
        """Train on every history of ``X (T, m)`` whose target is inside ``X``."""
        self._validate()
        x = np.asarray(X)
        if x.ndim != 2:
            raise TTError(f"frames must be a (frames, points) array, got shape {x.shape}")
        need = self.n + self.lag
        if x.shape[0] < need:
            raise TTError(f"EOF needs at least n + lag = {need} frames to train, got "
                          f"{x.shape[0]}")
        self._acc, self._earlier, self._released, self._fitted = None, None, False, None
        for s in range(0, x.shape[0], max(self.chunk, 1)):
            self.partial_fit(x[s:s + self.chunk])
        self.finalize(release=True)
        return self

    def partial_fit(self, block: np.ndarray) -> EOF:
        """Add the next consecutive frames ``(k, m)`` (any ``k``); results equal :meth:`fit`."""
        if self._released:
            raise TTError("this EOF was trained with fit(), which releases its streaming state; "
                          "use partial_fit from the start to keep adding frames")
        x = np.asarray(block)
        if x.ndim != 2:
            raise TTError(f"a block of frames must be (frames, points), got shape {x.shape}")
        if self._acc is None:
            self._validate()
            self._acc = LagCovariances(x.shape[1], self.n, self.lag, chunk=self.chunk)
        self._acc.update(x)
        self._fitted = None
        return self

    def break_run(self) -> EOF:
        """The next :meth:`partial_fit` block does not follow the last one (dropped frames).

        No history spans the break: the frames so far form a run of their own, whose normal
        equations are added to those of the later runs (a run too short for one history adds
        nothing).
        """
        if self._acc is not None:
            if self._acc.l >= 1:
                eq = self._acc.sums(copy=False).equations(target=self.target)
                self._earlier = eq if self._earlier is None else self._earlier + eq
            self._acc, self._fitted = None, None
        return self

    def finalize(self, release: bool = False) -> EOF:
        """Solve for the filter now (``release`` frees the streaming state)."""
        if self._fitted is None:
            eq = None
            if self._acc is not None and self._acc.l >= 1:
                # Without release the accumulator may go on, so its sums are copied.
                sums = self._acc.sums(copy=not release)
                eq = sums.equations(target=self.target)
                del sums  # the lag covariances are not needed for the solve: free them first
            if self._earlier is not None:
                eq = self._earlier if eq is None else self._earlier + eq
            if eq is None:
                if self._acc is not None:
                    self._acc.sums()  # raises the "not enough frames" error
                raise AttributeError("this EOF is not fitted yet: call fit or partial_fit")
            if release:
                self._acc, self._earlier, self._released = None, None, True
            self._fitted = self._solve(eq)
        return self

    def _solve(self, eq: NormalEquations) -> dict[str, Any]:
        from scipy.linalg import eigvalsh, lapack

        from telemetry_tools.control.linalg import (
            blas_guard,
            largest_eigenvalue,
            ridge_df,
            ridge_df_from_factor,
            solve_ridge,
        )

        m, n, N = eq.m, eq.n, eq.N
        alpha = resolve_alpha(self.alpha, eq.alpha_unit)
        spectrum = eigvalsh(np.array(eq.gram[:m, :m]), overwrite_a=True,
                            check_finite=False)[::-1].copy()
        s_tol = m * np.finfo(float).eps * max(float(spectrum[0]), 0.0)
        full_rank = n * int(np.count_nonzero(spectrum > s_tol))
        lam = None
        if N <= SPECTRUM_EXACT_MAX:
            lam = eigvalsh(np.array(eq.gram), overwrite_a=True, check_finite=False)
            ev = (float(lam[0]), float(lam[-1]))
        else:
            gram = eq.gram
            # The range is reported to 3 digits: a dozen block iterations (each reads the whole
            # matrix) give that; 30 cost 2 s more at N = 9 020 for digits nobody reads.
            with blas_guard(N):
                ev_max = largest_eigenvalue(lambda V: gram @ V, N, iters=12)
        sol = solve_ridge(eq.gram, eq.cross, alpha, overwrite=True)
        if sol.method == "eigh":
            lam = sol.eigenvalues
            ev = (float(lam[0]), float(lam[-1]))
        if lam is not None:
            df = ridge_df(lam, alpha)
        else:
            L = sol.factor
            df = ridge_df_from_factor(L, alpha)[0]

            def apply_inv(V: np.ndarray) -> np.ndarray:
                out, _ = lapack.dpotrs(L, np.asfortranarray(V), lower=1, overwrite_b=1)
                return out

            with blas_guard(N):
                mu = largest_eigenvalue(apply_inv, N, iters=8)
            ev = (max(1.0 / mu - alpha, 0.0), ev_max)
        rank = int(round(df))
        fitted = {"filter_": sol.filter, "n_train_": eq.l, "alpha_": alpha,
                  "eigenvalues_": ev, "rank_": rank, "full_rank_": full_rank,
                  "spectrum_": spectrum, "method_": sol.method, "m_": m}
        if rank < 0.7 * full_rank:
            warnings.warn(
                f"EOF: D Dᵀ is rank-deficient: effective rank {rank} of m·n = {N} (m = {m}, "
                f"n = {n}; these data reach at most {full_rank}) at α = {alpha:.4g}; the filter "
                f"is under-determined: use a longer training window (l = {eq.l}), a smaller n, a "
                "larger alpha or target='increment'", RuntimeWarning, stacklevel=3)
        if eq.l < 10 * N:
            warnings.warn(
                f"EOF: {eq.l} training histories is less than 10·m·n = {10 * N}; EOF needs l of "
                "tens of times m·n before it beats no prediction (use a longer l, a smaller n, "
                "or target='increment')", RuntimeWarning, stacklevel=3)
        return fitted

    def _get(self, name: str) -> Any:
        self.finalize()
        assert self._fitted is not None
        return self._fitted[name]

    filter_ = property(lambda self: self._get("filter_"), doc="Filter ``(m, m·n)``.")
    n_train_ = property(lambda self: self._get("n_train_"), doc="Training histories ``l``.")
    alpha_ = property(lambda self: self._get("alpha_"), doc="Absolute α used.")
    eigenvalues_ = property(lambda self: self._get("eigenvalues_"),
                            doc="(min, max) eigenvalue of ``D Dᵀ`` (estimates above N = 2 000).")
    rank_ = property(lambda self: self._get("rank_"), doc="Effective rank of ``D Dᵀ``.")
    full_rank_ = property(lambda self: self._get("full_rank_"),
                          doc="``n`` × numerical rank of one frame's covariance.")
    spectrum_ = property(lambda self: self._get("spectrum_"),
                         doc="Eigenvalues of the lag-0 block ``Σ x_t x_tᵀ``, descending.")
    method_ = property(lambda self: self._get("method_"), doc="'cholesky' or 'eigh'.")

    # -- prediction ------------------------------------------------------------------------
    def predict(self, X: np.ndarray, chunk: int = 4096) -> np.ndarray:
        """Predictions made at ``t = n-1 … T-1`` (for frames ``t + lag``), ``(T-n+1, m)``."""
        F = self.filter_
        m, n = self._fitted["m_"], int(self.n)
        x = np.asarray(X)
        if x.ndim != 2 or x.shape[1] != m:
            raise TTError(f"frames must have shape (frames, {m}) like the training data; got "
                          f"{x.shape}")
        T = x.shape[0]
        if T < n:
            raise TTError(f"prediction needs at least n = {n} frames, got {T}")
        out = np.empty((T - n + 1, m))
        for c0 in range(n - 1, T, chunk):
            c1 = min(c0 + chunk, T)
            o = out[c0 - n + 1:c1 - n + 1]
            o[...] = x[c0:c1] if self.target == "increment" else 0.0
            for b in range(n):
                o += x[c0 - b:c1 - b].astype(np.float64, copy=False) @ F[:, b * m:(b + 1) * m].T
        return out
