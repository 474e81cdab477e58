"""Bench scenario to log: runs the emulator and writes slopes, commands, truth and POL."""

from __future__ import annotations

import contextlib
import hashlib
import os
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.log.checkpoints import (
    CHECKPOINT_MEDIA_TYPE,
    checkpoint_name,
    encode_checkpoint,
)
from telemetry_tools.optics.turbulence import WAVELENGTH_NM
from telemetry_tools.progress import ProgressArg, track
from telemetry_tools.scenarios.bench import BenchScenario, load_bench_scenario
from telemetry_tools.sim.bench import Bench, BenchBlock, scenario_metadata


def ingest_bench(scenario_path: str | os.PathLike[str] | BenchScenario, writer: Any,
                 progress: ProgressArg = None, *, estimate_frames: int = 20_000) -> dict[str, str]:
    """Run a bench scenario and write its telemetry into an open ``LogWriter``.

    Parameters
    ----------
    scenario_path : path, TOML text or BenchScenario
        A ``type = "bench"`` scenario.
    writer : telemetry_tools.log.writer.LogWriter
        Open writer; not finished here (the caller owns it).
    progress : callable or Reporter, optional
        Told the frames simulated (see :mod:`telemetry_tools.progress`).
    estimate_frames : int
        Leading frames held back to estimate the latency before ``/pol/commands`` is written.

    Returns
    -------
    dict
        The ``telemetry_tools`` metadata record written (strings).
    """
    from telemetry_tools._version import __version__
    from telemetry_tools.control.latency import estimate_latency
    from telemetry_tools.control.pol import POLReconstructor

    sc = scenario_path if isinstance(scenario_path, BenchScenario) else \
        load_bench_scenario(scenario_path)
    bench = Bench(sc)
    m, ns, npx = bench.m, bench.n_slopes, sc.n_pix
    dt_ns = 1e9 / sc.rate
    IF = bench.influence_functions()
    meta = {
        "schema_version": "1", "rate_hz": repr(float(sc.rate)), "units": "nm",
        "wavelength_nm": repr(WAVELENGTH_NM), "diameter_m": repr(float(sc.diameter)),
        "lag_frames": str(max(1, int(round(sc.latency)))), "n_pix": str(npx),
        "obstruction": "0.0", "source": "bench", "scenario_toml": sc.toml_text,
        "seed": str(sc.seed), "source_file": sc.source_file,
        "source_sha256": hashlib.sha256(sc.toml_text.encode()).hexdigest(),
        "created_by": f"telemetry_tools {__version__}", "scenario_name": sc.name,
        "loop": "closed", "frames_simulated": str(sc.frames),
    }
    bmeta = scenario_metadata(sc, bench)
    writer.add_array_attachment("interaction_matrix.npy",
                                bench.interaction_matrix.astype(np.float32))
    writer.add_array_attachment("control_matrix.npy", bench.control_matrix.astype(np.float32))
    writer.add_array_attachment("influence_functions.npy", IF.astype(np.float32))
    writer.add_array_attachment("pupil_mask.npy", bench.dm.pupil_mask_)
    writer.add_array_attachment("actuator_mask.npy", bench.dm.actuator_mask_)
    writer.add_array_attachment("subaperture_mask.npy", bench.wfs.subaperture_mask_)
    writer.add_vector_channel("/wfs/slopes", ns, units="nm", frames_expected=sc.frames)
    writer.add_vector_channel("/dm/commands", m, units="nm", frames_expected=sc.frames)
    writer.add_vector_channel("/truth/dm_projection", m, units="nm", frames_expected=sc.frames)
    writer.add_vector_channel("/pol/commands", m, units="nm", frames_expected=sc.frames)
    if sc.truth_phase:
        writer.add_image_channel("/truth/phase", npx, npx, units="nm", frames_expected=sc.frames)
    # The recorded control matrix is float32 on disk: reconstruct POL with exactly that one.
    R32 = bench.control_matrix.astype(np.float32).astype(np.float64)
    D32 = bench.interaction_matrix.astype(np.float32).astype(np.float64)
    if sc.truth_phase:
        from telemetry_tools.optics.dm import MirrorSurfaces

        surfaces = MirrorSurfaces(IF, bench.dm.pupil_mask_, outside=0.0)

    bar = contextlib.ExitStack()
    prog = bar.enter_context(track(progress, sc.frames, "bench"))
    # The writer's calls run in one background thread, in the order made (the same calls on
    # the same arrays: the same bytes), while this thread simulates the next block: message
    # assembly and CRCs are single-threaded work that otherwise waits for the emulator.
    writes = _Writes(writer)
    bar.callback(writes.close, False)         # on an error: wait, but keep the first error
    held: list[BenchBlock] = []
    held_n = 0
    # The held frames' float32 slopes and commands are written straight into one buffer each
    # (the rows the estimate reads, in order), instead of per-block arrays concatenated into a
    # second copy for the estimate: fewer fresh bytes (on a VM, first touch is the cost).
    cap = min(max(estimate_frames, 1) - 1 + sc.block, sc.frames)   # most frames ever held
    hold_s = np.empty((cap, ns), dtype=np.float32)
    hold_c = np.empty((cap, m), dtype=np.float32)
    rec = None
    est = None
    pol_frames = 0
    try:
        done = 0
        while done < sc.frames:
            k = min(sc.block, sc.frames - done)
            with np.errstate(over="ignore", invalid="ignore"):
                # an unstable loop overflows: refused just below, with the frame it starts at
                b = bench.step(k)
                done += k
                keep = b.recorded
                every = bool(keep.all())
                fr = b.frames if every else b.frames[keep]
                t_ns = np.round(fr * dt_ns).astype(np.int64)
                if rec is None:
                    # the same float32 rounding as astype, into the held buffers
                    s32 = hold_s[held_n:held_n + fr.size]
                    c32 = hold_c[held_n:held_n + fr.size]
                    s32[...] = b.slopes if every else b.slopes[keep]
                    c32[...] = b.commands if every else b.commands[keep]
                else:
                    s32 = (b.slopes if every else b.slopes[keep]).astype(np.float32)
                    c32 = (b.commands if every else b.commands[keep]).astype(np.float32)
                truth = b.truth if every else b.truth[keep]
            _refuse_non_finite(sc, fr, s32, c32)
            if done < sc.frames:
                # The emulator's state before the next block: the closed-loop check of a
                # replay restores the latest one before the frames it reads instead of running
                # the emulator from frame 0 again. Every block boundary (the check steps in the
                # same blocks, so it lands on one): ~0.6 MB each for the default bench, a few %
                # of the log. Captured here (the next step changes it), encoded and written on
                # the writer's thread.
                writes.call(_add_checkpoint, writer, bench.state(), done,
                            int(round(done * dt_ns)), meta["source_sha256"], __version__)
            if fr.size:
                writes.write("/wfs/slopes", fr, t_ns, s32)
                writes.write("/dm/commands", fr, t_ns, c32)
                writes.write("/truth/dm_projection", fr, t_ns, truth.astype(np.float32))
                if sc.truth_phase:
                    writes.write("/truth/phase", fr, t_ns, surfaces(truth))
            blk = BenchBlock(fr, s32, c32, None, None)  # type: ignore[arg-type]
            if rec is None:
                held.append(blk)
                held_n += fr.size
                if held_n < estimate_frames and done < sc.frames:
                    prog.update(k)
                    continue
                hf = np.concatenate([h.frames for h in held])
                del b, truth                      # the block's float64 arrays: written, let go
                est = estimate_latency(hold_s[:held_n], hold_c[:held_n], R32, frames=hf,
                                       interaction_matrix=D32)
                rec = POLReconstructor(R32, est.latency)
                todo, held = held, []
            else:
                todo = [blk]
            for h in todo:
                pf, P = rec.step(h.frames, h.slopes, h.commands)
                if pf.size:
                    writes.write("/pol/commands", pf, np.round(pf * dt_ns).astype(np.int64), P)
                    pol_frames += pf.size
            prog.update(k)
        writes.close()                            # every write done (its error raised here)
    finally:
        bar.close()
    assert est is not None
    meta["pol_latency_frames"] = repr(est.latency)
    writer.add_metadata("telemetry_tools", meta)
    writer.add_metadata("bench", bmeta)
    writer.add_metadata("pol", {
        "latency_frames": repr(est.latency), "method": "commands",
        "latency_source": "estimated (pol.estimate_latency scan)",
        "latency_cost": repr(est.cost), "latency_contrast": repr(est.contrast()),
        "latency_frames_used": str(est.frames_used), "frames": str(pol_frames),
        "true_latency_frames": repr(sc.latency),
    })
    return meta


def _add_checkpoint(writer: Any, state: dict[str, np.ndarray], frame: int, log_time: int,
                    scenario_sha256: str, version: str) -> None:
    """One bench checkpoint as an attachment (``log.checkpoints.checkpoint_name(frame)``)."""
    data = encode_checkpoint(state, scenario_sha256=scenario_sha256, version=version)
    writer.add_attachment(checkpoint_name(frame), data, CHECKPOINT_MEDIA_TYPE, log_time=log_time)


def _refuse_non_finite(sc: BenchScenario, frames: np.ndarray, slopes: np.ndarray,
                       commands: np.ndarray) -> None:
    """TTError naming the first frame whose slopes or commands (as written, float32) are not
    finite: the loop diverged, and a log of inf/NaN must not be written."""
    bad = ~(np.isfinite(slopes).all(axis=1) & np.isfinite(commands).all(axis=1))
    if bad.any():
        first = int(frames[int(np.argmax(bad))])
        raise TTError(f"the bench loop diverged: slopes or commands are not finite (float32) "
                      f"from frame {first} on (control gain {sc.gain:g}, leak {sc.leak:g}, "
                      f"latency {sc.latency:g} frames is unstable); lower [control] gain "
                      "(0.2 is usual) or raise leak; nothing was written")


class _Writes:
    """``writer.write`` calls run in order on one background thread, at most ``depth`` behind.

    The arrays handed over are never touched again by the caller. The first error of a write
    is raised by the next :meth:`write` or by :meth:`close`, which waits for every write.
    """

    def __init__(self, writer: Any, depth: int = 8) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self._writer = writer
        self._pool: Any = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tt-bench-write")
        self._pending: list[Any] = []
        self._depth = depth

    def write(self, *args: Any) -> None:
        self.call(self._writer.write, *args)

    def call(self, fn: Any, *args: Any) -> None:
        """Run ``fn(*args)`` on the writer's thread, in order with the writes."""
        if self._pool is None:
            raise RuntimeError("the background writes are closed")
        self._pending.append(self._pool.submit(fn, *args))
        while len(self._pending) > self._depth or (self._pending and self._pending[0].done()):
            self._pending.pop(0).result()

    def close(self, raise_errors: bool = True) -> None:
        """Wait for every write (raising the first error unless told not to); idempotent."""
        if self._pool is None:
            return
        try:
            while self._pending:
                f = self._pending.pop(0)
                if raise_errors:
                    f.result()
                else:
                    f.exception()
        finally:
            for f in self._pending:
                f.cancel()
            self._pending.clear()
            self._pool.shutdown(wait=True)
            self._pool = None
