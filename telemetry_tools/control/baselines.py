"""Baselines that predictive control is compared against: the open-loop hold and an integrator.

Both are replayed on a recorded open-loop (or pseudo-open-loop) input ``X (T, m)`` with perfect
sensing and a perfect DM, and both report residuals at the same *target* frames
``τ = t + lag`` for prediction times ``t in [t0, t1)``, the frames where an EOF prediction made at
``t`` would be applied. So every table compares like with like.

Integrator convention (documented once, used everywhere)
--------------------------------------------------------
``c_τ`` is the DM shape on the mirror during frame ``τ``; the sensor measures the residual

    e_τ = x_τ − c_τ

and the command computed from it reaches the mirror ``lag`` frames later:

    c_{τ+lag} = (1 − leak) · c_{τ+lag−1} + gain · e_τ.

The loop is closed at a start frame ``s`` with a flat mirror, ``c_s = … = c_{s+lag−1} = 0``.
In z-transforms the error transfer from input to residual is

    E/X = 1 / (1 + gain · z^{−lag} / (1 − (1 − leak) z^{−1})),

with characteristic polynomial ``z^lag − (1 − leak) z^{lag−1} + gain``. For ``lag = 2`` and no
leak that is ``z² − z + gain``: stable for ``0 < gain < 1``; at ``gain = 1`` the roots are
``e^{±iπ/3}`` on the unit circle (marginally unstable, a period-6 oscillation that never decays).
That is why "no prediction" is the open-loop :class:`Hold`, not an integrator setting.

One integrator: the update ``c ← (1 − leak) c + gain · e`` is :func:`integrator_step`, used here
(all gains at once) and by :class:`~telemetry_tools.control.loop.IntegratorController` (one
frame at a time). The closed-loop model's command ``c(t)`` computed from exposure ``t`` is on
the mirror during ``t + latency``, i.e. it is this module's ``c_{t+lag}``: ``Integrator(gain,
leak, lag)`` on ``X`` gives exactly the residuals ``r(t) = x(t) − c_a(t)`` of
``ClosedLoop(I, I, latency=lag).run(X, IntegratorController(gain, leak))`` (a test pins it).

Dropped frames (``frames`` given with gaps): the loop cannot run through a gap, so it is closed
again, with a flat mirror, at the first frame of every gap-free stretch (as a real loop that
lost its input would be), and a residual is *settled* only from :func:`settle_frames` frames
after that closing: ``lag + ceil(ln(1e-3) / ln ρ)``, ``ρ`` the largest modulus of the roots of the
characteristic polynomial, i.e. once the start-up transient has decayed to 0.1 % (24 frames at
gain 0.2, lag 2). :meth:`Integrator.settled` says which target frames are.

At low temporal frequency the integrator leaves ``|E| ≈ ω/gain · |X|`` while the hold leaves
``|1 − z^{−lag}| ≈ lag·ω · |X|``, so on smooth frozen flow the integrator is ≈ ``1/(lag·gain)``
times worse than the hold: 2.5× at gain 0.2, lag 2 (the reference runs measured 57 nm vs 24 nm).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from telemetry_tools.control.base import ParamsMixin
from telemetry_tools.control.metrics import rms_lastaxis
from telemetry_tools.errors import TTError
from telemetry_tools.progress import ProgressArg, track
from telemetry_tools.validation import check_points

# Size of one block of residuals kept while scanning gains (bytes of the (B, G, m) buffer).
_SCAN_BLOCK_BYTES = 16 * 2**20


def _check_lag(lag: int) -> int:
    if isinstance(lag, bool) or int(lag) != lag or lag < 1:
        raise TTError(f"lag must be a whole number of frames >= 1, got {lag!r}")
    return int(lag)


def _check_range(X: np.ndarray, t0: int, t1: int, lag: int) -> tuple[int, int]:
    T = X.shape[0]
    t0, t1 = int(t0), int(t1)
    if t0 < 0 or t1 <= t0:
        raise TTError(f"prediction times [{t0}, {t1}) are empty or negative; "
                      "give 0 <= t0 < t1")
    if t1 + lag > T:
        raise TTError(f"prediction times up to {t1 - 1} need target frames up to {t1 + lag - 1} "
                      f"but there are only {T} frames; use t1 <= {T - lag}")
    return t0, t1


def _check_gain_leak(gain: float, leak: float) -> tuple[float, float]:
    gain, leak = float(gain), float(leak)
    if not (np.isfinite(gain) and gain >= 0.0):
        raise TTError(f"integrator gain must be a finite number >= 0, got {gain}")
    if not (0.0 <= leak <= 1.0):
        raise TTError(f"integrator leak must be between 0 and 1, got {leak}")
    return gain, leak


def integrator_step(c_prev: np.ndarray, e: np.ndarray, gain: float | np.ndarray, a: float,
                    out: np.ndarray, tmp: np.ndarray | None = None) -> np.ndarray:
    """The integrator update, written once: ``out = a · c_prev + gain · e`` (``a = 1 − leak``).

    ``gain`` is a number or broadcasts against ``e`` (a ``(G, 1)`` column runs every gain at
    once); ``tmp`` is an optional scratch array of ``e``'s shape. ``out`` may be ``c_prev``.
    """
    tmp = np.multiply(e, gain, out=tmp)
    if a == 1.0:
        np.add(c_prev, tmp, out=out)
    else:
        np.multiply(c_prev, a, out=out)
        out += tmp
    return out


class Hold(ParamsMixin):
    """No prediction: the frame measured at ``t`` is applied at ``t + lag``.

    Parameters
    ----------
    lag : int
        Frames between measuring and applying (default 2).
    """

    def __init__(self, lag: int = 2) -> None:
        self.lag = lag

    def fit(self, X: np.ndarray | None = None) -> Hold:
        """Nothing to learn; checks the parameters (for a uniform estimator interface)."""
        _check_lag(self.lag)
        return self

    def predictions(self, X: np.ndarray, t0: int, t1: int) -> np.ndarray:
        """Shapes applied at target frames ``t + lag`` for ``t in [t0, t1)``: ``X[t]`` (float64)."""
        lag = _check_lag(self.lag)
        X = check_points(X)
        t0, t1 = _check_range(X, t0, t1, lag)
        return np.asarray(X[t0:t1], dtype=np.float64)

    def residuals(self, X: np.ndarray, t0: int, t1: int) -> np.ndarray:
        """Residuals ``X[t + lag] − X[t]`` for ``t in [t0, t1)``, shape ``(t1 − t0, m)`` float64."""
        lag = _check_lag(self.lag)
        X = check_points(X)
        t0, t1 = _check_range(X, t0, t1, lag)
        out = np.asarray(X[t0 + lag:t1 + lag], dtype=np.float64).copy()
        out -= X[t0:t1]
        return out


def _closed_loop(X: np.ndarray, start: int, keep: int, stop: int, gains: np.ndarray,
                 leak: float, lag: int, block: np.ndarray,
                 on_block: Callable[[np.ndarray], None] | None = None,
                 progress: Any = None) -> None:
    """Run the integrator loop over frames ``[start, stop)`` for every gain at once.

    The residuals of frames ``[keep, stop)`` are written, in order, into ``block (B, G, m)``;
    each time it is full ``on_block(block)`` is called (and once more with the filled leading
    part at the end). The state ``(lag, G, m)`` is float64 whatever the input dtype.
    """
    G, m = gains.shape[0], X.shape[1]
    a = 1.0 - leak
    g = gains.reshape(G, 1)
    # Ring buffer: slot (τ − start) % lag holds c_τ, the shape on the mirror during frame τ.
    # Frames τ … τ+lag−1 are in flight at any time, so `lag` slots suffice: once e_τ is known,
    # slot of c_τ is free and receives c_{τ+lag}.
    buf = np.zeros((lag, G, m), dtype=np.float64)
    tmp = np.empty((G, m), dtype=np.float64)
    scratch = np.empty((G, m), dtype=np.float64)
    B = block.shape[0]
    j = 0
    for tau in range(start, stop):
        i = (tau - start) % lag
        k = (i + lag - 1) % lag              # slot of c_{τ+lag−1}, the latest command
        e = block[j] if tau >= keep else scratch
        np.subtract(X[tau], buf[i], out=e)   # e_τ = x_τ − c_τ (float32 rows upcast here)
        integrator_step(buf[k], e, g, a, buf[i], tmp)  # c_{τ+lag} = a c_{τ+lag−1} + g e_τ
        if tau >= keep:
            j += 1
            if j == B:
                if on_block is not None:
                    on_block(block)
                if progress is not None:
                    progress.update(B)
                j = 0
    if j and on_block is not None:
        on_block(block[:j])
    if j and progress is not None:
        progress.update(j)


def _loop_start(t0: int, warmup: int | None) -> int:
    if warmup is None:
        return 0
    if isinstance(warmup, bool) or int(warmup) != warmup or warmup < 0:
        raise TTError(f"integrator warmup must be a whole number of frames >= 0, got {warmup!r}")
    return max(0, t0 - int(warmup))


SETTLE_TOL = 1e-3
"""The start-up transient must have decayed to this fraction before a residual is scored."""


def settle_frames(gain: float, leak: float = 0.0, lag: int = 2,
                  tol: float = SETTLE_TOL) -> int | None:
    """Frames after the loop is closed (flat mirror) before its residuals are scored.

    ``lag + ceil(ln(tol) / ln ρ)`` with ``ρ`` the largest root modulus of
    ``z^lag − (1 − leak) z^(lag−1) + gain``; ``0`` for gain 0 (the mirror stays flat, nothing
    to settle); ``None`` when ``ρ >= 1`` (an unstable or marginal loop never settles).
    """
    lag = _check_lag(lag)
    gain, leak = _check_gain_leak(gain, leak)
    if gain == 0.0:
        return 0
    poly = np.zeros(lag + 1)
    poly[0] = 1.0
    poly[1] -= 1.0 - leak
    poly[lag] += gain
    rho = float(np.max(np.abs(np.roots(poly))))
    if rho >= 1.0 - 1e-12:
        return None
    if rho <= 0.0:
        return lag
    return lag + int(np.ceil(np.log(tol) / np.log(rho)))


def loop_runs(frames: np.ndarray | None, T: int) -> list[tuple[int, int]]:
    """Positions ``[a, b)`` of the gap-free stretches the loop runs through (one if no frames)."""
    if frames is None:
        return [(0, T)]
    f = np.asarray(frames)
    if f.shape != (T,):
        raise TTError(f"frames must be one frame number per row ({T}), got shape {f.shape}")
    breaks = np.flatnonzero(np.diff(f) != 1) + 1
    edges = np.concatenate([[0], breaks, [T]])
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def _run_loop(X: np.ndarray, runs: list[tuple[int, int]], start: int, t0: int, t1: int,
              gains: np.ndarray, leak: float, lag: int, block: np.ndarray,
              on_block: Callable[[np.ndarray], None] | None = None,
              progress: Any = None) -> None:
    """:func:`_closed_loop` over target frames ``[t0 + lag, t1 + lag)``, closed again (flat
    mirror) at the first frame of each run; residual rows land in order in ``block`` (with
    ``on_block``) or, without it, at their own rows of ``block``."""
    lo, hi = t0 + lag, t1 + lag
    for a, b in runs:
        keep, stop = max(a, lo), min(b, hi)
        if stop <= keep:
            continue
        out = block if on_block is not None else block[keep - lo:stop - lo]
        _closed_loop(X, max(a, start), keep, stop, gains, leak, lag, out, on_block, progress)


def _settled(runs: list[tuple[int, int]], start: int, t0: int, t1: int, lag: int,
             settle: int | None) -> np.ndarray:
    """Bool ``(t1 − t0,)``: target frame ``t + lag`` is ``settle`` or more frames after the loop
    was closed (``settle = None``: never)."""
    lo, hi = t0 + lag, t1 + lag
    ok = np.zeros(hi - lo, dtype=bool)
    if settle is None:
        return ok
    for a, b in runs:
        keep, stop = max(a, lo), min(b, hi)
        if stop > keep:
            first = max(keep, max(a, start) + settle)
            if first < stop:
                ok[first - lo:stop - lo] = True
    return ok


class Integrator(ParamsMixin):
    """A leaky integrator in closed loop with a ``lag``-frame delay, on open-loop input.

    Perfect sensing and a perfect DM: ``e_τ = x_τ − c_τ`` and
    ``c_{τ+lag} = (1 − leak) c_{τ+lag−1} + gain · e_τ`` (see the module docstring).

    Parameters
    ----------
    gain : float
        Loop gain (default 0.2). With ``lag = 2`` and no leak the loop is stable for gain < 1.
    leak : float
        Fraction of the command forgotten each frame, in [0, 1] (default 0).
    lag : int
        Frames between measuring ``e_τ`` and the command it produces being on the mirror.
    warmup : int or None
        Where the loop is closed (flat mirror): ``None`` (default) closes it at frame 0, as a
        loop that had been running since the start of the recording; an integer ``w`` closes it
        at ``max(0, t0 − w)``.
    """

    def __init__(self, gain: float = 0.2, leak: float = 0.0, lag: int = 2,
                 warmup: int | None = None) -> None:
        self.gain = gain
        self.leak = leak
        self.lag = lag
        self.warmup = warmup

    def fit(self, X: np.ndarray | None = None) -> Integrator:
        """Nothing to learn; checks the parameters (for a uniform estimator interface)."""
        _check_lag(self.lag)
        _check_gain_leak(self.gain, self.leak)
        _loop_start(0, self.warmup)
        return self

    def residuals(self, X: np.ndarray, t0: int, t1: int,
                  frames: np.ndarray | None = None) -> np.ndarray:
        """Closed-loop residuals at target frames ``τ = t + lag``, ``t in [t0, t1)``.

        ``frames`` (one frame number per row of ``X``): with gaps, the loop is closed again
        with a flat mirror at the first frame of each gap-free stretch (see the module
        docstring); :meth:`settled` tells which residuals have left the start-up transient.

        Returns
        -------
        array (t1 − t0, m) float64
            ``e_τ = x_τ − c_τ``; float32 input is accepted, the loop runs in float64.
        """
        lag = _check_lag(self.lag)
        gain, leak = _check_gain_leak(self.gain, self.leak)
        X = check_points(X)
        t0, t1 = _check_range(X, t0, t1, lag)
        start = _loop_start(t0, self.warmup)
        out = np.empty((t1 - t0, 1, X.shape[1]), dtype=np.float64)
        with np.errstate(over="ignore", invalid="ignore"):
            _run_loop(X, loop_runs(frames, X.shape[0]), start, t0, t1, np.array([gain]),
                      leak, lag, out)
        return out[:, 0, :]

    def settle_frames(self) -> int | None:
        """:func:`settle_frames` of this loop."""
        return settle_frames(self.gain, self.leak, self.lag)

    def settled(self, T: int, t0: int, t1: int, frames: np.ndarray | None = None,
                settle: int | None = None) -> np.ndarray:
        """Bool ``(t1 − t0,)``: which residuals of :meth:`residuals` are settled, i.e. at least
        ``settle`` (default :meth:`settle_frames`) frames after the loop was (re)closed."""
        lag = _check_lag(self.lag)
        start = _loop_start(int(t0), self.warmup)
        s = self.settle_frames() if settle is None else int(settle)
        return _settled(loop_runs(frames, int(T)), start, int(t0), int(t1), lag, s)

    def commands(self, X: np.ndarray, t0: int, t1: int) -> np.ndarray:
        """DM shapes ``c_τ`` on the mirror at the same target frames (``x_τ − e_τ``)."""
        e = self.residuals(X, t0, t1)
        lag = _check_lag(self.lag)
        return np.asarray(X[t0 + lag:t1 + lag], dtype=np.float64) - e


class GainScan(NamedTuple):
    """Result of :func:`gain_scan`."""

    gains: np.ndarray
    """Gains tried, (G,)."""
    median_rms_nm: np.ndarray
    """Median over target frames of the per-frame residual RMS, (G,); ``inf`` if it diverged."""
    best_gain: float
    """The gain with the smallest median."""


def gain_scan(X: np.ndarray, t0: int, t1: int, gains: np.ndarray | None = None,
              leak: float = 0.0, lag: int = 2, warmup: int | None = None,
              remove_piston: bool = True, progress: ProgressArg = None,
              rms_fn: Any = None, frames: np.ndarray | None = None) -> GainScan:
    """Find the integrator gain with the smallest median residual RMS (like cacao's mscangain).

    All gains run in one pass over the frames with a ``(G, m)`` state, so the input is read
    once; per-frame RMS (piston removed by default) is taken block by block, never keeping the
    ``(frames, G, m)`` residuals.

    Parameters
    ----------
    X : array (T, m)
        Open-loop input.
    t0, t1 : int
        Prediction times; residuals are scored at ``τ = t + lag`` as for :class:`Integrator`.
    gains : array (G,), optional
        Default ``np.linspace(0.05, 1.0, 20)``.
    leak, lag, warmup
        As for :class:`Integrator`.
    remove_piston : bool
        Remove each frame's mean before the RMS.
    progress : callable or Reporter, optional
        Told the work done (see :mod:`telemetry_tools.progress`).
    rms_fn : callable, optional
        Per-frame score of residual rows ``(k, m) -> (k,)`` instead of the RMS over the points
        (DM vectors: nm on the pupil through the influence functions, as replay scores them).
    frames : array (T,), optional
        Frame numbers of the rows: the loop restarts at each gap-free stretch, and each gain's
        median is over its settled residuals only (:meth:`Integrator.settled`); a gain that
        never settles (unstable or marginal) gets ``inf``.
    """
    lag = _check_lag(lag)
    g = np.linspace(0.05, 1.0, 20) if gains is None else np.asarray(gains, dtype=np.float64).ravel()
    if g.size == 0:
        raise TTError("gain scan needs at least one gain; give e.g. --gains 0.05:1.0:20")
    for gi in g:
        _check_gain_leak(gi, leak)
    leak = float(leak)
    X = check_points(X)
    t0, t1 = _check_range(X, t0, t1, lag)
    start = _loop_start(t0, warmup)
    G, m, n = g.size, X.shape[1], t1 - t0
    B = int(max(1, min(n, _SCAN_BLOCK_BYTES // (8 * G * m))))
    block = np.empty((B, G, m), dtype=np.float64)
    scores = np.empty((n, G), dtype=np.float64)
    filled = 0

    def on_block(blk: np.ndarray) -> None:
        nonlocal filled
        k = blk.shape[0]
        scores[filled:filled + k] = rms_lastaxis(blk, remove_piston) if rms_fn is None \
            else rms_fn(blk.reshape(k * G, m)).reshape(k, G)
        filled += blk.shape[0]

    runs = loop_runs(frames, X.shape[0])
    with np.errstate(over="ignore", invalid="ignore"), \
            track(progress, n, "gain scan") as prog:
        _run_loop(X, runs, start, t0, t1, g, leak, lag, block, on_block, prog)
    scores[~np.isfinite(scores)] = np.inf
    if frames is None:
        med = np.median(scores, axis=0)
    else:
        med = np.full(G, np.inf)
        for i, gi in enumerate(g):
            ok = _settled(runs, start, t0, t1, lag, settle_frames(gi, leak, lag))
            if ok.any():
                med[i] = np.median(scores[ok, i])
    return GainScan(gains=g, median_rms_nm=med, best_gain=float(g[int(np.argmin(med))]))
