"""Rolling EOF: retrain every ``K`` frames on the most recent ``l`` histories (what on-sky runs do).

Pure numpy/scipy; no files. Notation as in :mod:`telemetry_tools.control.covariance`: the history
at prediction time ``t`` is ``h_t = [x_t; …; x_{t-n+1}]`` (newest first), the prediction ``F h_t``
is for frame ``t + lag``.

Schedule (the replay split, repeated)
-------------------------------------
Evaluation prediction times ``[t0, t1)`` are cut into segments ``[t0 + u·K, t0 + (u+1)·K)``.
The filter that serves segment ``u`` starting at ``p = t0 + u·K`` is trained on the ``l``
histories with prediction times ``[p − l, p)`` (frames ``[p − l − n + 1, p + lag)``): exactly
``replay.split`` with ``start = p − l``, so every residual frame of a segment (``≥ p + lag``)
comes after every frame its filter was trained on, and segment 0 is a plain EOF fit on the
``l`` histories before ``t0``.

Blending (``blend = β``): at every retrain after the first,

    F ← β · F_old + (1 − β) · F_new,

so ``β = 0`` (default) uses the fresh filter alone and ``β → 1`` changes the filter slowly (an
exponential forgetting of past windows, as on-sky systems do to avoid jumps); ``β = 1`` keeps
the first filter for ever (the static filter, a search's end point). With
``target="increment"`` the same blend applies to the increment filter; as the state filter is the
increment filter plus ``[I, 0, …]``, blending either one gives the same predictions.

Incremental retraining
----------------------
The window's lag covariances ``S_k = Σ_s x_s x_{s-k}ᵀ`` (over its target frames) are what
:class:`~telemetry_tools.control.covariance.LagSums` turns into ``D Dᵀ`` and ``P Dᵀ`` (plus the
window's first and last ``n − 1 + lag`` frames for the exact edge terms). When the window moves by
``K`` frames, the new sums are the old ones plus the ``K`` target frames that entered minus the
``K`` that left: ``2·K`` frames of GEMMs instead of re-reading ``l``. That is used when
``2·K < l`` (``incremental=True``, default); otherwise each retrain re-accumulates its window,
through :class:`~telemetry_tools.control.eof.EOF` ``.fit``. The solve itself (one Cholesky of
``m·n × m·n``) is the same either way and dominates for large ``m·n``.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from telemetry_tools.control.base import ParamsMixin, not_fitted
from telemetry_tools.errors import TTError
from telemetry_tools.progress import ProgressArg, track
from telemetry_tools.validation import check_points


def _window_sums(X: np.ndarray, s0: int, s1: int, n: int, lag: int):
    """:class:`LagSums` of the target frames ``[s0, s1)`` (reads frames ``[s0 − K, s1)``)."""
    from telemetry_tools.control.covariance import LagCovariances

    K = n - 1 + lag
    acc = LagCovariances(X.shape[1], n, lag)
    acc.update(X[s0 - K:s1])
    return acc.sums()


class RollingEOF(ParamsMixin):
    """EOF filter retrained every ``every`` frames on the latest ``l`` histories.

    Parameters
    ----------
    n : int
        History length in frames.
    alpha : float or str
        Ridge regularisation (data units², or relative like ``"1e-6rel"``; a relative α is
        resolved against each window's own data).
    lag : int
        Prediction lag in frames.
    l : int
        Training histories per window.
    every : int
        Frames between retrains, ``K`` (default ``l``: consecutive, non-overlapping windows).
    blend : float
        ``β`` in ``F ← β F_old + (1 − β) F_new``, in [0, 1] (default 0: no blending; 1: the
        first filter is never replaced).
    target : str
        ``"state"`` or ``"increment"`` (see :class:`~telemetry_tools.control.eof.EOF`).
    incremental : bool
        Update the window's lag covariances by adding entering and subtracting leaving frames
        when that is cheaper (``2·every < l``); otherwise re-accumulate each window.

    Attributes
    ----------
    Set by :meth:`segments` (so by :meth:`residuals` / :meth:`predict`); before, reading one
    raises :class:`~telemetry_tools.errors.NotFittedError`.

    filter_ : array (m, m·n)
        The filter in use at the end of the run.
    updates_ : list of int
        Prediction times at which a filter was (re)trained (segment starts).
    """

    def __init__(self, n: int = 5, alpha: float | str = 1.0, lag: int = 2,
                 l: int = 60_000, every: int | None = None, blend: float = 0.0,  # noqa: E741
                 target: str = "state", incremental: bool = True) -> None:
        self.n = n
        self.alpha = alpha
        self.lag = lag
        self.l = l
        self.every = every
        self.blend = blend
        self.target = target
        self.incremental = incremental

    def __getattr__(self, name: str) -> Any:
        # Only reached when normal lookup fails: nothing has been trained yet.
        if name in ("filter_", "updates_"):
            raise not_fitted(self, "segments, predict or residuals")
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    # -- checks ----------------------------------------------------------------------------
    def _params(self) -> tuple[int, int, int, int, float]:
        from telemetry_tools.control.covariance import _check_lag_n, _check_target
        from telemetry_tools.control.filters import parse_alpha

        n, lag = _check_lag_n(self.n, self.lag)
        _check_target(self.target)
        parse_alpha(self.alpha)
        l = self.l  # noqa: E741
        if isinstance(l, bool) or int(l) != l or l < 1:
            raise TTError(f"training length l must be a whole number ≥ 1, got {l!r}")
        every = int(l) if self.every is None else self.every
        if isinstance(every, bool) or int(every) != every or every < 1:
            raise TTError(f"retrain interval 'every' must be a whole number of frames ≥ 1, "
                          f"got {every!r}")
        blend = float(self.blend)
        if not 0.0 <= blend <= 1.0:
            raise TTError(f"blend must be in [0, 1] (the weight of the old filter), got {blend}")
        return n, lag, int(l), int(every), blend

    def _check_range(self, X: np.ndarray, t0: int, t1: int, n: int, lag: int,
                     l: int) -> tuple[np.ndarray, int, int]:  # noqa: E741
        x = check_points(X)
        T = x.shape[0]
        t0, t1 = int(t0), int(t1)
        if t1 <= t0:
            raise TTError(f"prediction times [{t0}, {t1}) are empty; give t0 < t1")
        if t0 - l < n - 1:
            raise TTError(f"the first window of l = {l} histories before prediction time {t0} "
                          f"needs frames from {t0 - l - n + 1}; use t0 ≥ {l + n - 1} or a "
                          f"smaller l (at most {max(t0 - n + 1, 0)})")
        if t1 + lag > T:
            raise TTError(f"prediction times up to {t1 - 1} need target frames up to "
                          f"{t1 + lag - 1} but there are only {T} frames; use t1 ≤ {T - lag}")
        return x, t0, t1

    # -- training --------------------------------------------------------------------------
    def _fit_window(self, x: np.ndarray, p: int, n: int, lag: int, l: int) -> np.ndarray:  # noqa: E741
        """Plain EOF fit on prediction times ``[p − l, p)``."""
        from telemetry_tools.control.eof import EOF

        eof = EOF(n=n, alpha=self.alpha, lag=lag, target=self.target)
        eof.fit(x[p - l - n + 1:p + lag])
        return np.array(eof.filter_)

    def _solve(self, sums, n: int) -> np.ndarray:
        from telemetry_tools.control.filters import resolve_alpha
        from telemetry_tools.control.linalg import solve_ridge

        eq = sums.equations(n, target=self.target)
        alpha = resolve_alpha(self.alpha, eq.alpha_unit)
        return solve_ridge(eq.gram, eq.cross, alpha, overwrite=True).filter

    def segments(self, X: np.ndarray, t0: int, t1: int,
                 progress: ProgressArg = None) -> Iterator[tuple[int, int, np.ndarray]]:
        """Yield ``(a, b, F)``: filter ``F (m, m·n)`` serves prediction times ``[a, b)``.

        Lazy: one filter in memory at a time (plus the previous one when blending).
        """
        from telemetry_tools.control.covariance import LagSums

        n, lag, l, every, blend = self._params()  # noqa: E741
        x, t0, t1 = self._check_range(X, t0, t1, n, lag, l)
        K = n - 1 + lag
        use_inc = bool(self.incremental) and 2 * every < l
        self.updates_: list[int] = []
        F = None
        sums = None
        starts = list(range(t0, t1, every))
        with track(progress, len(starts), "rolling EOF", "retrains") as bar:
            for p in starts:
                if not use_inc:
                    F_new = self._fit_window(x, p, n, lag, l)
                else:
                    # targets of the window [p − l, p) are frames [p − l + lag, p + lag)
                    if sums is None:
                        sums = _window_sums(x, p - l + lag, p + lag, n, lag)
                    else:
                        q = p - every  # previous window start
                        enter = _window_sums(x, q + lag, p + lag, n, lag)
                        leave = _window_sums(x, q - l + lag, p - l + lag, n, lag)
                        S = sums.S + enter.S - leave.S
                        a0 = p - l - n + 1            # the window's first frame
                        b0 = p + lag                   # one past its last frame
                        sums = LagSums(S, np.array(x[a0:a0 + K], dtype=np.float64),
                                       np.array(x[b0 - K:b0], dtype=np.float64), l, n, lag)
                    F_new = self._solve(sums, n)
                F = F_new if F is None or blend == 0.0 else blend * F + (1.0 - blend) * F_new
                self.updates_.append(p)
                self.filter_ = F
                bar.update(1)
                yield p, min(p + every, t1), F

    # -- prediction ------------------------------------------------------------------------
    def _apply(self, x: np.ndarray, a: int, b: int, F: np.ndarray, n: int,
               out: np.ndarray) -> None:
        apply_filter(x, a, b, F, n, self.target, out)

    def predict(self, X: np.ndarray, t0: int, t1: int, progress: ProgressArg = None) -> np.ndarray:
        """Predictions made at ``t ∈ [t0, t1)`` for frames ``t + lag``, ``(t1 − t0, m)`` float64."""
        n = int(self.n)
        x = np.asarray(X)
        out = None
        for a, b, F in self.segments(x, t0, t1, progress):
            if out is None:
                out = np.empty((int(t1) - int(t0), x.shape[1]))
            self._apply(x, a, b, F, n, out[a - t0:b - t0])
        assert out is not None
        return out

    def residuals(self, X: np.ndarray, t0: int, t1: int, progress: ProgressArg = None) -> np.ndarray:
        """Residuals ``x_{t+lag} − F h_t`` at target frames ``t + lag``, ``t ∈ [t0, t1)``."""
        x = np.asarray(X)
        pred = self.predict(x, t0, t1, progress)
        lag = int(self.lag)
        np.subtract(x[int(t0) + lag:int(t1) + lag], pred, out=pred)
        return pred


def apply_filter(x: np.ndarray, a: int, b: int, F: np.ndarray, n: int, target: str,
                 out: np.ndarray) -> None:
    """Predictions ``F h_t`` (plus ``x_t`` for ``target="increment"``) made at ``t ∈ [a, b)``
    into ``out`` ``(b − a, m)``."""
    m = x.shape[1]
    out[...] = x[a:b] if target == "increment" else 0.0
    for j in range(n):
        out += x[a - j:b - j].astype(np.float64, copy=False) @ F[:, j * m:(j + 1) * m].T
