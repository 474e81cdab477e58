"""EOF filters from normal equations: one Cholesky factor for every n, eigen-filters for many
alphas, alpha parsing.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from telemetry_tools.control.covariance import (
    NormalEquations,
)
from telemetry_tools.control.workspace import work_array
from telemetry_tools.errors import TTError
from telemetry_tools.validation import check_points

#: Up to this ``N`` :class:`EOF` computes the whole spectrum of ``D Dᵀ`` (exact extremes).
SPECTRUM_EXACT_MAX = 2_000


_SCORE_CHUNK = 1024

#: Arithmetic of scoring (:meth:`FactoredFilters.residual_rms`): the factor and ``G`` are
#: always float64; ``"float32"`` solves and projects the evaluation histories in float32
#: (SGEMM runs ~2× DGEMM here) and takes the residuals in float64.
PRECISIONS = ("float64", "float32")
#: float32 scoring is checked on the first this many evaluation frames against float64 (the
#: running scheme, ~2.6 % of the float64 cost at E = 10 000) ...
CHECK_FRAMES = 256
#: ... and the whole call is scored in float64 instead when the median over those frames of
#: ``|rms₃₂ − rms₆₄| / rms₆₄`` exceeds this, for any ``n``. Measured at the paper's
#: conditioning (tests/test_precision.py): 1e-6 … 3e-5, the medians' own shift below 3e-5;
#: near-exact predictions (residuals at float32 round-off of the data) give ~1.
CHECK_TOL = 5e-5


def check_precision(value: str) -> str:
    """``value`` if it is one of :data:`PRECISIONS`, else a TTError saying what to give."""
    if value not in PRECISIONS:
        raise TTError(f"precision must be 'float32' or 'float64' (the arithmetic of scoring "
                      f"the evaluation frames), got {value!r}", params=("precision",))
    return str(value)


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


def _histories(x: np.ndarray, t0: int, t1: int, n: int,
               buf: np.ndarray | None = None) -> np.ndarray:
    """Rows ``h_tᵀ`` for ``t ∈ [t0, t1)``, C-ordered ``(t1 - t0, m·n)`` float64 (or the
    dtype of ``buf``).

    ``buf``: a C-ordered array of at least that many rows and exactly ``m·n`` columns to fill
    (its leading rows are returned). Scoring reuses one per call: a chunk is 148 MB at
    ``N = 18 040``, above malloc's mmap threshold, so a fresh one faults in new pages each time.
    """
    m = x.shape[1]
    if buf is not None and buf.shape[0] >= t1 - t0 and buf.shape[1] == m * n:
        H = buf[:t1 - t0]
    else:
        H = np.empty((t1 - t0, m * n), dtype=np.float64 if buf is None else buf.dtype)
    for b in range(n):
        H[:, b * m:(b + 1) * m] = x[t0 - b:t1 - b]
    return H


def _eval_window(frames: np.ndarray, t0: int, E: int | None, n: int,
                 lag: int) -> tuple[np.ndarray, int]:
    x = check_points(frames)
    avail = x.shape[0] - lag - t0
    E = avail if E is None else int(E)
    if t0 < n - 1:
        raise TTError(f"evaluation starts at prediction time {t0} but a history of n = {n} "
                      f"needs t ≥ {n - 1}")
    if E < 1 or E > avail:
        raise TTError(f"{E} evaluation frames do not fit: from prediction time {t0} with lag "
                      f"{lag} the {x.shape[0]} frames leave {max(avail, 0)}")
    return x, E


def _targets(x: np.ndarray, targets: np.ndarray | None) -> np.ndarray:
    """What residuals are taken against: ``targets`` (checked against ``x``), else ``x``."""
    if targets is None:
        return x
    y = check_points(targets)
    if y.shape != x.shape:
        raise TTError(f"targets have shape {y.shape}, the frames {x.shape}; give one target row "
                      "per frame")
    return y


def _rms(R: np.ndarray) -> np.ndarray:
    from telemetry_tools.control.metrics import rms_lastaxis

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
    workspace : dict, optional
        Work arrays that scoring reuses across calls and across filters (a grid passes one for
        every ``l``); default new arrays per call. Not thread-safe: one user at a time.
    precision : {"float64", "float32"}
        Arithmetic of :meth:`residual_rms`. The factor, ``G`` and :meth:`filter` are float64
        either way; ``"float32"`` casts the factor's lower triangle and ``G`` once per call
        into float32 work arrays (kept in ``workspace``), solves and projects the float32
        histories with SGEMM, and subtracts the predictions from the float64 targets.
        Measured against float64 (``tests/test_precision.py``): medians within 1e-4 relative
        at the paper's conditioning. Each call checks the first ``CHECK_FRAMES`` evaluation
        frames against float64 and scores in float64 instead, with a warning, when they moved
        by more than ``CHECK_TOL`` (``precision_used_``, ``float32_check_``). The eigen
        fallback always scores in float64.

    Attributes
    ----------
    alpha_ : float
        Absolute α used.
    method_ : str
        ``"cholesky"``, or ``"eigh"`` when ``D Dᵀ + αI`` was not positive definite (then every
        ``n`` falls back to its own eigen-decomposition, with a warning).
    timings_ : dict
        Seconds per stage: ``factor`` (``N³/3`` flops), ``project`` (``G``, ``m·N²``) and, added
        by each :meth:`residual_rms`, ``score`` (the flops of :func:`score_costs`).
    """

    def __init__(self, equations: NormalEquations, alpha: float | str = 1.0,
                 overwrite: bool = False, rms_fn: Any = None,
                 workspace: dict[str, np.ndarray] | None = None,
                 precision: str = "float64") -> None:
        import time

        from telemetry_tools.control.linalg import as_fortran, cholesky_inplace, trsm_blocked

        self.precision = check_precision(precision)
        self.precision_used_ = self.precision
        self.float32_check_: dict[str, Any] | None = None
        eq = equations
        self.rms_fn = rms_fn or _rms
        self.workspace = workspace
        self.m, self.n_max, self.lag, self.target = eq.m, eq.n, eq.lag, eq.target
        self.l = eq.l
        self.alpha_ = resolve_alpha(alpha, eq.alpha_unit)
        A = as_fortran(eq.gram) if overwrite else np.array(eq.gram, dtype=np.float64, order="F")
        C = eq.cross if overwrite and eq.cross.flags.c_contiguous else np.array(eq.cross)
        t0 = time.perf_counter()
        L = cholesky_inplace(A, self.alpha_)
        self.timings_ = {"factor": time.perf_counter() - t0, "project": 0.0, "score": 0.0}
        if L is None:
            warnings.warn(f"EOF: D Dᵀ + αI is not positive definite at α = {self.alpha_:.4g} "
                          f"(l = {eq.l}, n = {eq.n}); each n falls back to an eigen-"
                          "decomposition. Use a larger alpha.", RuntimeWarning, stacklevel=2)
            self.method_ = "eigh"
            self.precision_used_ = "float64"
            self._eq = NormalEquations(A, C, eq.l, eq.n, eq.lag, eq.m, eq.target, eq.alpha_unit)
            self.L = self.G = None
            return
        self.method_ = "cholesky"
        # Gᵀ = L⁻¹ crossᵀ (crossᵀ of a C array is an F array: solved in place)
        t0 = time.perf_counter()
        Gt = trsm_blocked(L, C.T)
        self.timings_["project"] = time.perf_counter() - t0
        self.L = L
        self.G = Gt.T  # (m, N)
        self._eq = None

    def filter(self, n: int) -> np.ndarray:
        """``F_n = G_n L_n⁻¹`` (``(m, m·n)``), equal to a separate fit with history length ``n``."""
        from telemetry_tools.control.linalg import trsm_blocked

        self._check_n(n)
        if self.method_ == "eigh":
            return EigenFilters(self._eq.leading(n)).filter(self.alpha_)
        k = self.m * n
        # Fᵀ = L_n⁻ᵀ G_nᵀ; the leading block of L is a view (its columns stay contiguous)
        Ft = trsm_blocked(self.L[:k, :k], np.array(self.G[:, :k].T, order="F"), trans=True)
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
                     scheme: str = "auto", targets: np.ndarray | None = None
                     ) -> dict[int, np.ndarray]:
        """Per-frame residual RMS (piston removed) for prediction times ``[t0, t0 + E)``.

        ``frames`` is the whole array (absolute indexing); targets are ``t + lag``. Returns
        ``{n: (E,)}`` for every ``n`` in ``ns`` (default ``1 … n_max``). ``scheme`` is
        ``"running"``, ``"filters"`` or ``"auto"`` (the cheaper by :func:`score_costs`); both
        give the same numbers to rounding. ``targets`` (same shape as ``frames``): score the
        predictions, made from ``frames``, against ``targets[t + lag]`` instead (the noise-free
        truth of a noisy measurement).
        """
        if scheme not in ("auto", "running", "filters"):
            raise TTError(f"scheme must be 'auto', 'running' or 'filters', got {scheme!r}")
        import time

        t_start = time.perf_counter()
        try:
            return self._residual_rms(frames, t0, E, ns, chunk, scheme, targets)
        finally:
            self.timings_["score"] += time.perf_counter() - t_start

    def _residual_rms(self, frames: np.ndarray, t0: int, E: int | None,
                      ns: Sequence[int] | None, chunk: int, scheme: str,
                      targets: np.ndarray | None = None) -> dict[int, np.ndarray]:
        ns = sorted({int(v) for v in (ns if ns is not None else range(1, self.n_max + 1))})
        for n in ns:
            self._check_n(n)
        if self.method_ == "eigh":
            return {n: EigenFilters(self._eq.leading(n), rms_fn=self.rms_fn).residual_rms(
                frames, t0, E, [self.alpha_], chunk, targets=targets)[self.alpha_] for n in ns}
        x, E = _eval_window(frames, t0, E, self.n_max, self.lag)
        y = _targets(x, targets)
        if scheme == "auto":
            cost = score_costs(self.m, ns, E)
            scheme = "filters" if cost["filters"] < cost["running"] else "running"
        self.precision_used_ = self.precision
        if self.precision == "float64":
            return self._score(x, y, t0, E, ns, chunk, scheme, "float64")
        S = min(E, CHECK_FRAMES)
        ref = self._score(x, y, t0, S, ns, chunk, "running", "float64")
        out = self._score(x, y, t0, E, ns, chunk, scheme, "float32")
        dev = {n: float(np.median(np.abs(out[n][:S] - ref[n]) / np.maximum(ref[n], 1e-300)))
               for n in ns}
        worst = max(dev, key=dev.__getitem__)
        self.float32_check_ = {"frames": S, "deviation": dev[worst], "n": worst,
                               "tol": CHECK_TOL}
        if not dev[worst] <= CHECK_TOL:  # (NaN too)
            warnings.warn(f"EOF: float32 scoring moved the residual RMS of the first {S} "
                          f"evaluation frames by {dev[worst]:.2g} relative (median over the "
                          f"frames, n = {worst}; allowed {CHECK_TOL:g}) at l = {self.l}, "
                          f"α = {self.alpha_:.4g}: the residuals are near float32 round-off "
                          "of the data, so these cells were scored in float64",
                          RuntimeWarning, stacklevel=3)
            self.precision_used_ = "float64"
            out = self._score(x, y, t0, E, ns, chunk, scheme, "float64")
        return out

    def _score(self, x: np.ndarray, y: np.ndarray, t0: int, E: int, ns: list[int],
               chunk: int, scheme: str, precision: str) -> dict[int, np.ndarray]:
        """``{n: (E,)}`` by one scheme in one precision (see :meth:`residual_rms`)."""
        from telemetry_tools.control.linalg import trsm_blocked

        nmax, m, lag = ns[-1], self.m, self.lag
        k = m * nmax
        out = {n: np.empty(E) for n in ns}
        if scheme == "filters":
            self._score_with_filters(x, t0, E, ns, out, chunk, y, precision)
            return out
        rows, ws = min(chunk, E), self.workspace
        single = precision == "float32"
        if single:
            dt = np.float32
            L = self._single_factor(k)
            G = work_array(ws, "projection32", m, k, dt)
            G[...] = self.G[:, :k]
        else:
            dt = np.float64
            L = self.L[:k, :k]  # a view: the blocked solve takes a leading dimension
            G = self.G
        # (float32 arrays under their own names: a call's float64 check keeps both)
        buf = work_array(ws, "histories32" if single else "histories", rows, k, dt)
        tmp_buf = work_array(ws, "product32" if single else "projection", rows, m, dt)
        res_buf = work_array(ws, "residual", rows, m)
        for c0 in range(t0, t0 + E, chunk):
            c1 = min(c0 + chunk, t0 + E)
            H = _histories(x, c0, c1, nmax, buf)
            # Zᵀ rows: z_t = L⁻¹ h_t, solved in place on Hᵀ (an F array)
            trsm_blocked(L, H.T)
            R = res_buf[:c1 - c0]
            R[...] = y[c0 + lag:c1 + lag]  # float64 (the same numbers as a fresh copy)
            if self.target == "increment":
                R -= x[c0:c1]
            tmp = tmp_buf[:c1 - c0]
            for b in range(nmax):
                np.matmul(H[:, b * m:(b + 1) * m], G[:, b * m:(b + 1) * m].T, out=tmp)
                R -= tmp  # float64 residual (a float32 prediction is widened exactly)
                if b + 1 in out:
                    out[b + 1][c0 - t0:c1 - t0] = self.rms_fn(R)
        return out

    def _single_factor(self, k: int) -> np.ndarray:
        """The lower triangle of ``L[:k, :k]`` in a float32 F-ordered work array (the
        workspace's ``factor32``: at ``N = 18 040`` it is 1.3 GB, whose fresh pages would cost
        seconds per ``l``). Its strict upper triangle holds whatever was there (never read)."""
        F = work_array(self.workspace, "factor32", k, k, np.float32).T  # F-ordered view
        step = 1024
        for j0 in range(0, k, step):  # column blocks of the lower part: half the copy
            j1 = min(j0 + step, k)
            F[j0:, j0:j1] = self.L[j0:k, j0:j1]
        return F

    def _score_with_filters(self, x: np.ndarray, t0: int, E: int, ns: list[int],
                            out: dict[int, np.ndarray], chunk: int,
                            y: np.ndarray | None = None, precision: str = "float64") -> None:
        """Explicit filters, one GEMM per ``n`` over the shared history rows of a chunk;
        residuals against ``y[t + lag]`` (default ``x``)."""
        m, lag = self.m, self.lag
        single = precision == "float32"
        dt = np.float32 if single else np.float64
        # (m·n, m) F-ordered: GEMM reads it in place
        Fts = {n: np.asfortranarray(self.filter(n).T, dtype=dt) for n in ns}
        rows, ws = min(chunk, E), self.workspace
        tmp = work_array(ws, "product32" if single else "projection", rows, m, dt)
        res = work_array(ws, "residual", rows, m) if single else None
        buf = work_array(ws, "histories32" if single else "histories", rows, m * ns[-1], dt)
        for c0 in range(t0, t0 + E, chunk):
            c1 = min(c0 + chunk, t0 + E)
            H = _histories(x, c0, c1, ns[-1], buf)
            Y = np.asarray((x if y is None else y)[c0 + lag:c1 + lag], dtype=np.float64)
            if self.target == "increment":
                Y = Y - x[c0:c1]
            R = tmp[:c1 - c0]
            for n in ns:
                k = m * n
                # a strided view: BLAS uses its lda. GEMM did not crash with 2 threads at
                # k = 18 040 (only dsyrk / dpotrf did), so it needs no guard.
                np.matmul(H[:, :k], Fts[n], out=R)
                if res is not None:  # float32 prediction, float64 residual
                    np.subtract(R, Y, out=res[:c1 - c0])
                    out[n][c0 - t0:c1 - t0] = self.rms_fn(res[:c1 - c0])
                    continue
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
                     chunk: int = _SCORE_CHUNK,
                     targets: np.ndarray | None = None) -> dict[Any, np.ndarray]:
        """Per-frame residual RMS (piston removed) for each α (keys as given), ``(E,)`` each.

        ``Vᵀ h_t`` is computed once per frame, then each α costs ``2·m·N`` flops per frame.
        ``targets``: as :meth:`FactoredFilters.residual_rms`.
        """
        x, E = _eval_window(frames, t0, E, self.n, self.lag)
        y = _targets(x, targets)
        inv = {a: self._inverse(a) for a in alphas}
        out = {a: np.empty(E) for a in alphas}
        for c0 in range(t0, t0 + E, chunk):
            c1 = min(c0 + chunk, t0 + E)
            Q = _histories(x, c0, c1, self.n) @ self.V  # rows (Vᵀ h_t)ᵀ
            Y = np.array(y[c0 + self.lag:c1 + self.lag], dtype=np.float64)
            if self.target == "increment":
                Y -= x[c0:c1]
            for a in alphas:
                R = Y - (Q * inv[a]) @ self.BV.T
                out[a][c0 - t0:c1 - t0] = self.rms_fn(R)
        return out
