"""The closed-loop check: EOF trained offline, then run in the emulated loop against the
integrator.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from telemetry_tools.control.latency import _MAX_LATENCY, split_latency
from telemetry_tools.control.loop import (
    ClosedLoop,
    Controller,
    IntegratorController,
    PredictiveController,
)
from telemetry_tools.control.workspace import work_array
from telemetry_tools.errors import TTError
from telemetry_tools.progress import ProgressArg
from telemetry_tools.scenarios.bench import BenchScenario, load_bench_scenario
from telemetry_tools.sim.bench import Bench

if TYPE_CHECKING:  # pragma: no cover
    from telemetry_tools.log.checkpoints import CheckpointSource

_ROWS = 1024
"""Rows per chunk of the check's own products and RMS (not the emulator's blocks)."""


def closed_loop_check_for_scenario(scenario: BenchScenario | str | os.PathLike[str], *,
                                   l: int = 60_000, n: int = 5, alpha: float = 1.0,  # noqa: E741
                                   lag: int | None = None, eval_frames: int = 10_000,
                                   mix: float = 1.0, latency: float | None = None,
                                   model: Any = None, trained_on: tuple[int, int] | None = None,
                                   progress: ProgressArg = None,
                                   reference: bool = False,
                                   filter_dtype: type | None = None,
                                   checkpoints: CheckpointSource | None = None
                                   ) -> ClosedLoopCheck:
    """Run :func:`experiments.closed_loop.closed_loop_check` on a fresh bench of this scenario
    (``latency``, ``model``: the POL latency and a fitted filter to reuse; ``filter_dtype``:
    the loop's filter precision; see there). ``checkpoints(first, block)``: the latest saved
    bench state at a block boundary at or before frame ``first``, as ``(frame, state)`` or
    ``(None, why not)`` (:func:`log_checkpoints`); the check then starts there."""
    from threadpoolctl import threadpool_limits

    sc = scenario if isinstance(scenario, BenchScenario) else load_bench_scenario(scenario)
    bench = Bench(sc)
    # The metric's m x m eigh: 2 BLAS threads on a busy 2-core machine took seconds (as
    # blas.eigh_one_thread says), one thread ~0.1 s.
    with threadpool_limits(limits=1, user_api="blas"):
        metric = bench.metric()
    restore = None
    if checkpoints is not None:
        def restore(first: int) -> tuple[Bench, int, str]:
            frame, state = checkpoints(first, sc.block)
            if frame is None:
                return bench, 0, f"re-run from frame 0: {state}"
            try:
                # into a copy: a checkpoint that does not fit leaves the fresh bench as it was
                new = bench.copy()
                new.set_state(state)
                if new.frame != frame:
                    raise TTError(f"it holds frame {new.frame}")
            except TTError as exc:
                return bench, 0, (f"re-run from frame 0: the log's checkpoint at frame {frame} "
                                  f"does not fit this bench ({exc})")
            return new, frame, f"restored from the log's checkpoint at frame {frame}"

    return closed_loop_check(bench, metric.rms_nm, l=l, n=n, alpha=alpha, lag=lag,
                             eval_frames=eval_frames, gain=sc.gain, leak=sc.leak, mix=mix,
                             latency=latency, model=model, trained_on=trained_on,
                             block=sc.block, progress=progress, reference=reference,
                             filter_dtype=filter_dtype, restore=restore)


def closed_loop_check_for_log(metadata: dict[str, dict[str, str]], *,
                              path: str | os.PathLike[str] | None = None, **kwargs: Any
                              ) -> ClosedLoopCheck | None:
    """The closed-loop check for a bench log (its ``telemetry_tools`` metadata), else None.

    ``tt replay`` calls this for closed-loop logs: the loop can only be closed again on an
    emulated bench, rebuilt from the scenario TOML stored in the log. With the log's ``path``
    the emulator starts from the log's latest checkpoint before the frames the check reads
    (:func:`telemetry_tools.log.checkpoints.log_checkpoints`; the same numbers as from frame 0); ``extra["emulator"]`` says
    where it started and why.
    """
    top = metadata.get("telemetry_tools", {})
    if top.get("source") != "bench" or not top.get("scenario_toml"):
        return None
    toml = top["scenario_toml"]
    if path is not None:
        from telemetry_tools.log.checkpoints import log_checkpoints

        src = log_checkpoints(path, toml)
    else:
        def src(first: int, block: int) -> tuple[Any, Any]:
            return None, "no log file given to read checkpoints from"
    return closed_loop_check_for_scenario(load_bench_scenario(toml), checkpoints=src, **kwargs)


@dataclass
class ClosedLoopCheck:
    """EOF inside the loop against what the open-loop POL replay predicted (nm, medians)."""

    eof_closed_loop_nm: float
    """EOF in the loop, residual seen by the WFS (``R s`` through the influence functions)."""
    eof_replay_nm: float
    """Open-loop replay of the same filter on the POL data: ``POL(t + lag) − prediction(t)``."""
    integrator_closed_loop_nm: float
    """The integrator in the loop, residual seen by the WFS."""
    integrator_replay_nm: float
    """``baselines.Integrator`` replayed on the POL data."""
    eof_closed_loop_true_nm: float
    """EOF in the loop, true residual ``x − c_a`` (only an emulator knows it)."""
    integrator_closed_loop_true_nm: float
    """Integrator in the loop, true residual."""
    hold_replay_nm: float
    """No prediction replayed on the POL data."""
    latency_frames: float
    """Latency used for the POL (estimated from the data unless given)."""
    l: int  # noqa: E741 - the paper's name
    n: int
    alpha: float
    lag: int
    eval_frames: int
    extra: dict = field(default_factory=dict)

    @property
    def gain_closed_loop(self) -> float:
        """Integrator / EOF residual in the loop (> 1: EOF better)."""
        return self.integrator_closed_loop_nm / self.eof_closed_loop_nm

    @property
    def gain_replay(self) -> float:
        """Integrator / EOF residual in the replay."""
        return self.integrator_replay_nm / self.eof_replay_nm

    def as_dict(self) -> dict:
        """Plain numbers for ``--json`` output."""
        out = {k: getattr(self, k) for k in (
            "eof_closed_loop_nm", "eof_replay_nm", "integrator_closed_loop_nm",
            "integrator_replay_nm", "eof_closed_loop_true_nm", "integrator_closed_loop_true_nm",
            "hold_replay_nm", "latency_frames", "l", "n", "alpha", "lag", "eval_frames")}
        out["gain_closed_loop"] = self.gain_closed_loop
        out["gain_replay"] = self.gain_replay
        out.update(self.extra)
        return out


class LoopPlant(Protocol):
    """What :func:`closed_loop_check` needs from an emulated system (``sim.bench.Bench``)."""

    loop: ClosedLoop

    def disturbance(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Next ``k`` frames: ``x (k, m)`` disturbance in actuator space, ``n (k, n_s)`` noise."""

    def copy(self) -> LoopPlant:
        """An independent copy with the same future disturbance."""


def closed_loop_check(plant: LoopPlant, rms_nm: Callable[[np.ndarray], np.ndarray], *,
                      l: int = 60_000, n: int = 5, alpha: float = 1.0, lag: int | None = None,  # noqa: E741
                      eval_frames: int = 10_000, gain: float = 0.2, leak: float = 0.0,
                      latency: float | None = None, mix: float = 1.0, block: int = 4096,
                      model: Any = None, trained_on: tuple[int, int] | None = None,
                      progress: ProgressArg = None, reference: bool = False,
                      filter_dtype: type | None = None,
                      restore: Callable[[int], tuple[LoopPlant, int, str]] | None = None
                      ) -> ClosedLoopCheck:
    """Train EOF on POL from an integrator run, close the loop with it, compare with the replay.

    Timeline (frames of the plant): the integrator runs frames ``[0, T0)`` with
    ``T0 = n − 1 + l + lag`` (the training split of ``replay.split`` with ``start = n − 1``:
    training prediction times ``[n − 1, n − 1 + l)``). From ``T0`` the plant is copied: one copy
    keeps the integrator, the other switches to EOF, both for ``eval_frames`` frames of the same
    turbulence and noise. The replay numbers score the integrator run's POL on the same frames.

    Parameters
    ----------
    plant : LoopPlant
        A fresh emulated system (its loop must be at frame 0).
    rms_nm : callable
        ``(k, m) actuator-space residuals -> (k,)`` RMS in nm (``pol.DMMetric.rms_nm``).
    l, n, alpha, lag
        EOF hyper-parameters (``lag`` default: the loop latency rounded to whole frames).
    eval_frames : int
        Frames in the comparison window.
    gain, leak : float
        The integrator (the bench's default: gain 0.2).
    latency : float, optional
        Latency for the POL; default estimated from the training data (``pol.estimate_latency``).
    mix : float
        Prediction fraction of the EOF command (see :class:`PredictiveController`).
    model : fitted EOF, optional
        The filter to close the loop with (``tt replay`` hands over the one it just trained on
        the log's POL, with the log's POL ``latency``): then no EOF is trained here, and the
        check tests the very filter the replay reported. It must predict the state of
        ``(n, lag)`` histories in actuator space (``filter_`` of shape ``(m, m*n)``).
    trained_on : (first, stop), optional
        Frames ``model`` was trained on. If they overlap the compared frames (a replay with a
        later ``start``), scoring it there would be in-sample: the check then trains its own.
    reference : bool
        Run the straightforward way (the check before issue 10's last round, kept as the
        reference the tests and ``benchmarks/bench_bench.py`` compare with): every frame's
        slopes, commands and POL formed, the integrator replayed from the first frame, the EOF
        branch re-simulated and run on the default BLAS threads.
    filter_dtype : numpy dtype, optional
        Precision of the EOF branch's per-frame filter product (:class:`PredictiveController`
        ``dtype``): float32 by default on the fast path (half the bytes read per frame; the
        compared medians stay within 1e-4 relative of float64, ``tests/test_closed_loop.py``),
        float64 on the reference path. The check's ``extra`` says which.
    restore : callable, optional
        ``restore(first) -> (plant, frame, message)``: the plant (``plant`` itself or one
        restored from a checkpoint) at ``frame``, a multiple of ``block`` at or before
        ``first``, the first frame whose outputs the fast path reads; frames before it are
        then not run. Only used on the fast path (the others read every frame); ``message``
        goes to ``extra["emulator"]``. The plant's integrator must continue the same bits as
        the run from frame 0 (``sim.bench.Bench.state``).

    Notes
    -----
    What the default (fast) way changes, every number equal to the reference to rounding
    (``tests/test_closed_loop.py`` checks 1e-9 relative): with ``latency`` and ``model`` given
    nothing reads the training frames, so the loop runs through them without forming their
    slopes and commands (:meth:`ClosedLoop.run_disturbance` ``outputs=False``, the same state
    bits), POL is formed only from the frames the comparison reads, and the replayed integrator
    is closed :func:`~telemetry_tools.control.baselines.settle_frames` (tolerance 1e-18)
    before the first compared frame instead of at the first frame (its start-up transient has
    then decayed below 1e-18 of the signal: the same residuals to rounding); the EOF branch
    reuses the integrator branch's turbulence and noise (the same draws) instead of drawing
    them again, and its per-frame loop runs on one BLAS thread (each frame is an ``m × m·n``
    matrix-vector product; waking a second BLAS thread every frame made it 5-10x slower on a
    busy 2-core machine). With ``latency`` and ``model`` given, the POL is formed block by
    block as the integrator runs and each compared block's EOF branch runs right after the
    integrator's, so no block's slopes, commands or ``(x, R (D x + n))`` are kept (the same
    operations on the same values: the same bits), and the check's own products and RMS run
    on row chunks of reused work arrays (fresh memory costs this class of machine 5-13 s per
    GB).
    """
    from telemetry_tools.control.baselines import Hold, Integrator
    from telemetry_tools.control.eof import EOF
    from telemetry_tools.control.latency import estimate_latency
    from telemetry_tools.control.pol import POLReconstructor, reconstruct
    from telemetry_tools.playback.split import split
    from telemetry_tools.progress import track

    loop = plant.loop
    own_model = model is None
    if lag is None:
        lag = max(1, int(round(loop.latency)))
    l, n, lag, E = int(l), int(n), int(lag), int(eval_frames)  # noqa: E741
    if model is not None:
        shape = np.shape(getattr(model, "filter_", None))
        if (getattr(model, "target", "state") != "state" or getattr(model, "n", n) != n
                or getattr(model, "lag", lag) != lag or shape != (loop.m, loop.m * n)):
            raise TTError(f"closed-loop check: the filter handed over (shape {shape}) is not a "
                          f"state filter of n={n}, lag={lag} on the {loop.m} actuators")
    if l < 1 or n < 1 or lag < 1 or E < 1:
        raise TTError(f"closed-loop check needs l, n, lag, eval_frames >= 1, got l={l} n={n} "
                      f"lag={lag} eval_frames={E}")
    # POL needs the commands of up to ``max_latency + 1`` earlier frames; those leading frames
    # are run but never enter training.
    margin = int(math.floor(_MAX_LATENCY)) + 2
    # The replay split of the stretch after the margin: training reads its frames
    # [0, n − 1 + l + lag), the compared (target) frames follow.
    sp = split(n - 1 + l + lag + E, l, n, lag, start=n - 1, eval_frames=E)
    T0 = margin + sp.eval_frames[0]               # first compared frame
    in_sample = (model is not None and trained_on is not None
                 and int(trained_on[1]) > T0 and int(trained_on[0]) < T0 + E)
    if in_sample:
        model = None
        own_model = True
    m = loop.m
    R = loop.R
    from threadpoolctl import threadpool_limits

    from telemetry_tools.control.baselines import settle_frames

    # Which frames are read later: every one when the check estimates the latency or trains
    # (both read the whole run), else only the POL of the compared window and what it needs
    # before it (the filter's history, the replayed integrator's settling).
    need_all = reference or latency is None or model is None
    warm = None if reference else settle_frames(gain, leak, lag, tol=1e-18)
    first_stored = 0
    if not need_all:
        d_l, f_l = split_latency(float(latency))
        t_eval = margin + sp.eval_t[0]            # frame of the first compared prediction
        back = max(n, lag + n, (warm if warm is not None else t_eval) + 1)
        first_pol = max(0, t_eval - back)
        first_stored = max(0, first_pol - d_l - (1 if f_l else 0) - 1)

    integ = IntegratorController(gain, leak)
    n_st = T0 + E
    slopes = cmds = None
    # Per-frame RMS of the compared frames, taken block by block: the (E, m) residual series
    # themselves are never kept (fresh memory costs this class of machine seconds per GB).
    int_true = np.empty(E)
    int_wfs = np.empty(E)
    eof_wfs = np.empty(E)
    eof_true = np.empty(E)
    # (x, R (D x + n)) of each compared block, for the EOF branch when it runs after the
    # integrator's (the check trains its own filter, or the reference way)
    compared: list[tuple[np.ndarray, np.ndarray]] = []

    def advance(p: LoopPlant, ctl: Controller, k: int):
        x, noise = p.disturbance(k)
        blk = p.loop.run_disturbance(x, noise, ctl)
        return x, blk

    def store(t: int, blk: Any) -> None:
        nonlocal slopes, cmds, s0
        k = blk.commands.shape[0]
        if slopes is None:
            s0 = t
            slopes = np.empty((n_st - t, R.shape[1]), dtype=np.float32)
            cmds = np.empty((n_st - t, m), dtype=np.float32)
        slopes[t - s0:t - s0 + k] = blk.slopes
        cmds[t - s0:t - s0 + k] = blk.commands

    def med(a: np.ndarray) -> float:
        return float(np.median(rms_nm(a)))

    # The check's own products run on row chunks of work arrays (a product's rows do not
    # depend on how many rows one call holds: the same bits): the fresh memory they need
    # does not grow with the emulator's block.
    sub = _ROWS
    wk: dict[str, np.ndarray] = {}

    def rms_rows(out: np.ndarray, a: np.ndarray, minus: np.ndarray | None = None,
                 times: np.ndarray | None = None) -> None:
        # out[i] = rms(a_i − minus_i) or rms(a_i @ times), chunk by chunk
        for i in range(0, a.shape[0], sub):
            j = min(i + sub, a.shape[0])
            if times is not None:
                v = np.matmul(a[i:j], times, out=work_array(wk, "r", j - i, times.shape[1]))
            elif minus is not None:
                v = np.subtract(a[i:j], minus[i:j], out=work_array(wk, "r", j - i, a.shape[1]))
            else:
                v = a[i:j]
            out[i:j] = rms_nm(v)

    def integrator_block(t: int, k: int, y_out: np.ndarray | None = None
                         ) -> tuple[np.ndarray, np.ndarray | None, Any]:
        # Compared frames t … t + k − 1 (from T0) with the integrator: its two RMS series,
        # and (x, R (D x + n)) for the EOF branch, which sees the same turbulence and noise.
        x, noise = plant.disturbance(k)
        blk = plant.loop.run_disturbance(x, noise, integ)
        y = None
        if not reference:
            y = np.empty((k, m)) if y_out is None else y_out[:k]
            for i in range(0, k, sub):
                j = min(i + sub, k)
                s = np.matmul(x[i:j], loop.D.T, out=work_array(wk, "s", j - i, loop.D.shape[0]))
                s += noise[i:j]
                np.matmul(s, R.T, out=y[i:j])
        del noise
        rms_rows(int_true[t:t + k], x, minus=blk.applied)
        rms_rows(int_wfs[t:t + k], blk.slopes, times=R.T)
        return x, y, blk

    def eof_block(t: int, x: np.ndarray, y: np.ndarray) -> None:
        # The EOF branch on the same frames: run_disturbance's general path, the filter read
        # once per d frames (run_predictive) on one BLAS thread, in row chunks (the loop
        # continues across calls).
        k = y.shape[0]
        for i in range(0, k, sub):
            j = min(i + sub, k)
            with threadpool_limits(limits=1, user_api="blas"):
                blk = branch_loop.run_predictive(y[i:j], ctl)
            app = blk.applied
            # What the WFS sees, reconstructed: R (D (x − c_a) + n) = y − M c_a.
            y[i:j] -= np.matmul(app, loop.M.T, out=work_array(wk, "r", j - i, m))
            x[i:j] -= app
            del blk, app
        rms_rows(eof_wfs[t:t + k], y)
        rms_rows(eof_true[t:t + k], x)

    def eof_controller() -> PredictiveController:
        nonlocal filter_dtype
        if filter_dtype is None:
            filter_dtype = np.float64 if reference else np.float32
        filter_dtype = np.dtype(filter_dtype).type
        c = PredictiveController(model.filter_, n, mix=mix, gain=gain, dtype=filter_dtype)
        c.reset(m)
        c._tt_ready = True
        return c

    s0 = 0
    t_start, emulator = 0, None
    if restore is not None:
        if need_all:
            emulator = ("re-run from frame 0: the check reads every frame (it estimates the "
                        "latency or trains its own filter)")
        else:
            plant, t_start, emulator = restore(first_stored)
            if t_start < 0 or t_start > first_stored or t_start % block:
                raise TTError(f"internal: restored at frame {t_start}, not a block boundary "
                              f"at or before frame {first_stored}")
            if t_start:
                # the integrator continues from the restored loop's last command
                integ.prime(plant.controller.c_)
                integ._tt_ready = True
    with track(progress, T0 + 2 * E, "closed-loop check") as prog:
        if not need_all:
            # The filter and the latency are known: the POL is formed block by block as the
            # integrator runs (from the slopes and commands rounded to float32, as the log
            # stores them), and the EOF branch runs each compared block right after the
            # integrator's, so no block's slopes, commands or (x, R (D x + n)) are kept:
            # the same operations on the same values as forming them all first.
            latency_used = float(latency)
            rec = POLReconstructor(R, latency_used, dtype=np.float64)
            pol = np.empty((n_st - first_stored, m))   # row i: frame first_stored + i
            pol_rows = [n_st, n_st]                      # frames formed so far [first, stop)
            tail32 = np.empty((0, m), dtype=np.float32)  # the last commands fed, float32
            s32 = c32 = None

            def feed(t: int, blk: Any) -> None:
                # rows of frames >= first_stored, rounded to float32 as store() does
                nonlocal s32, c32, tail32
                a = max(0, first_stored - t)
                k = blk.commands.shape[0]
                if a >= k:
                    return
                if s32 is None:
                    s32 = np.empty((sub, R.shape[1]), dtype=np.float32)
                    c32 = np.empty((sub, m), dtype=np.float32)
                for i in range(a, k, sub):
                    j = min(i + sub, k)
                    s, c = s32[:j - i], c32[:j - i]
                    s[...] = blk.slopes[i:j]
                    c[...] = blk.commands[i:j]
                    fr, rows = rec.step(np.arange(t + i, t + j, dtype=np.int64), s, c)
                    if fr.size:
                        pol[fr[0] - first_stored:fr[-1] + 1 - first_stored] = rows
                        pol_rows[0] = min(pol_rows[0], int(fr[0]))
                        pol_rows[1] = int(fr[-1]) + 1
                    tail32 = np.concatenate([tail32, c])[-(margin + 1):].copy()

            t = t_start
            prog.update(t_start)
            while t < T0:
                k = min(block, T0 - t)
                if t + k <= first_stored:
                    # Nothing of these frames is read: advance the loop state only (same bits).
                    x, noise = plant.disturbance(k)
                    plant.loop.run_disturbance(x, noise, integ, outputs=False)
                else:
                    blk = advance(plant, integ, k)[1]
                    feed(t, blk)
                    del blk
                t += k
                prog.update(k)
            # EOF in the loop from the state at T0: same commands in flight, same POL history.
            branch_loop = plant.loop.copy()
            ctl = eof_controller()
            if pol_rows[1] != T0 or T0 - n < pol_rows[0]:
                raise TTError(f"internal: POL of frames {pol_rows} does not reach the filter's "
                              f"history before frame {T0}")
            ctl.prime(pol[T0 - n - first_stored:T0 - first_stored],
                      tail32[tail32.shape[0] - ctl.cmd_.shape[0]:])
            ybuf = np.empty((min(block, E), m))  # each block's R (D x + n), rewritten
            t = 0
            while t < E:
                k = min(block, E - t)
                x, y, blk = integrator_block(t, k, ybuf)
                feed(T0 + t, blk)
                del blk
                prog.update(k)
                eof_block(t, x, y)
                del x, y
                t += k
                prog.update(k)
            off = pol_rows[0]                     # POL row i is frame off + i
            P = pol[off - first_stored:]
            if pol_rows[1] != n_st:
                raise TTError(f"internal: POL of frames {pol_rows}, expected up to {n_st}")
        else:
            t = t_start
            prog.update(t_start)
            while t < T0:
                k = min(block, T0 - t)
                _, blk = advance(plant, integ, k)
                store(t, blk)
                t += k
                prog.update(k)
            # Both branches see the same future turbulence and noise from the same loop state.
            branch = plant.copy() if reference else None
            branch_loop = plant.loop.copy()
            t = 0
            while t < E:
                k = min(block, E - t)
                x, y, blk = integrator_block(t, k)
                if not reference:
                    compared.append((x, y))
                store(T0 + t, blk)
                t += k
                prog.update(k)

            # POL of the integrator run; the latency is estimated from the training part only.
            if latency is None:
                est = estimate_latency(slopes[:T0], cmds[:T0], R,
                                       interaction_matrix=loop.D)
                latency_used = est.latency
            else:
                latency_used = float(latency)
            pf, P = reconstruct(slopes, cmds, R, latency_used, dtype=np.float64,
                                frames=np.arange(s0, n_st, dtype=np.int64))
            off = int(pf[0])                          # POL row i is frame off + i
            if off - s0 > margin or pf.size != n_st - off:
                raise TTError(f"latency {latency_used:g} frames leaves no POL for the first "
                              f"{off - s0} frames; the check allows at most {_MAX_LATENCY:g}")
        r0 = margin - off                         # POL row of the split's frame 0
        a, b = sp.train_frames
        if model is None:
            model = EOF(n=n, alpha=alpha, lag=lag).fit(P[r0 + a:r0 + b])

        # Open-loop replay on the compared frames: prediction rows p0 … p1 − 1 whose targets
        # (lag rows later) are the frames [T0, T0 + E).
        p0, p1 = (r0 + t for t in sp.eval_t)
        if p0 - n + 1 < 0:
            raise TTError(f"internal: POL starts {-(p0 - n + 1)} rows after the filter history")
        pred = model.predict(P[p0 - n + 1:p1])
        if pred.shape[0] < E:
            raise TTError(f"internal: EOF.predict returned {pred.shape[0]} rows, expected {E}")
        pred = pred[:E]
        np.subtract(P[p0 + lag:p1 + lag], pred, out=pred)
        eof_rep = med(pred)
        del pred
        int_rep = med(Integrator(gain=gain, leak=leak, lag=lag, warmup=warm).residuals(P, p0, p1))
        hold_rep = med(Hold(lag=lag).residuals(P, p0, p1))

        if need_all:
            # EOF in the loop from the state at T0: same commands in flight, same POL history.
            ctl = eof_controller()
            ctl.prime(P[T0 - off - n:T0 - off], cmds[T0 - s0 - ctl.cmd_.shape[0]:T0 - s0])
            t = 0
            while t < E:
                k = min(block, E - t)
                if reference:
                    x, blk = advance(branch, ctl, k)
                    eof_wfs[t:t + k] = rms_nm(blk.slopes @ R.T)
                    x -= blk.applied
                    eof_true[t:t + k] = rms_nm(x)
                else:
                    x, y = compared.pop(0)
                    eof_block(t, x, y)
                    del x, y
                t += k
                prog.update(k)

    d, f = split_latency(latency_used)
    return ClosedLoopCheck(
        eof_closed_loop_nm=float(np.median(eof_wfs)), eof_replay_nm=eof_rep,
        integrator_closed_loop_nm=float(np.median(int_wfs)), integrator_replay_nm=int_rep,
        eof_closed_loop_true_nm=float(np.median(eof_true)),
        integrator_closed_loop_true_nm=float(np.median(int_true)), hold_replay_nm=hold_rep,
        latency_frames=float(latency_used), l=l, n=n,
        alpha=float(alpha), lag=lag, eval_frames=E,
        extra={"eof_rank": int(getattr(model, "rank_", -1)),
               "filter": ("handed over by the replay" if not own_model else
                          "trained by the check (the replay's filter was trained on compared "
                          "frames)" if in_sample else "trained by the check"),
               "latency_source": ("estimated from the check's integrator run"
                                  if latency is None else "the log's POL latency"),
               "loop_latency_frames": float(loop.latency),
               "pol_latency_split": [d, f], "first_compared_frame": T0,
               "loop_filter_dtype": np.dtype(filter_dtype).name}
        | ({"emulator": emulator} if emulator is not None else {}))
