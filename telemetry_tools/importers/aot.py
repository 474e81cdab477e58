"""ESO AOT FITS to log: slopes, commands, matrices, atmosphere and the POL channel."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.io.aot_common import COMMANDS, SLOPES
from telemetry_tools.io.aot_read import _BLOCK, AOTLoop, _one_line, read_aot
from telemetry_tools.io.arrays import file_sha256
from telemetry_tools.progress import ProgressArg


def ingest_aot(path: str | os.PathLike[str], writer: Any, progress: ProgressArg = None,
               note: Callable[[str], None] | None = None) -> dict[str, str]:
    """Write one AOT control loop into an open ``LogWriter``; returns the metadata written.

    Channels ``/wfs/slopes`` and ``/dm/commands`` (``tt.FrameVector``), the matrices and masks
    as attachments, and metadata records ``telemetry_tools``, ``aot`` and (when the file has
    them) ``atmosphere``. Dropped frames (gaps in the frame numbers, or in the time stamps when
    there are no frame numbers) stay gaps in the log, which ``tt info`` lists. ``progress``
    is told the frames done (:mod:`telemetry_tools.progress`); ``note`` receives a one-line
    summary of what the reader assumed about the file, when it assumed anything.
    """
    from concurrent.futures import ThreadPoolExecutor

    p = Path(path)
    with ThreadPoolExecutor(max_workers=1) as pool:
        # hashlib releases the GIL: the file is hashed while aotpy reads it and the log is written
        sha = pool.submit(file_sha256, p)
        aot = read_aot(p)
        meta = _ingest_streams(p, aot, writer, progress)
        meta["source_sha256"] = sha.result()
    writer.add_metadata("telemetry_tools", meta)
    writer.add_metadata("aot", _aot_record(aot))
    if aot.atmosphere:
        writer.add_metadata("atmosphere", aot.atmosphere)
    if aot.notes and note is not None:
        more = f" (+{len(aot.notes) - 1} more, see the log's aot metadata)" \
            if len(aot.notes) > 1 else ""
        note(f"{p.name}: {aot.notes[0]}{more}")
    return meta


def _ingest_streams(p: Path, aot: AOTLoop, writer: Any, progress: ProgressArg) -> dict[str, str]:
    """Attachments, channels and frames of ``aot`` into ``writer``; the top metadata record."""
    from telemetry_tools._version import __version__
    from telemetry_tools.log.schemas import schema_version
    from telemetry_tools.progress import track

    rate = aot.rate_hz
    meta = {
        "schema_version": schema_version(), "rate_hz": repr(rate), "units": aot.command_units,
        "source": "aot", "source_file": p.name, "source_sha256": "",
        "created_by": f"telemetry_tools {__version__}", "loop": {True: "closed",
                                                                  False: "open"}.get(
            aot.closed, "unknown"),
        "time_origin": "unix" if aot.command_times_ns is not None else "first frame",
    }
    if aot.delay_frames is not None:
        meta["lag_frames"] = str(max(1, int(round(aot.delay_frames))))
    if "diameter_m" in aot.system:
        meta["diameter_m"] = aot.system["diameter_m"]
        if "obstruction_diameter_m" in aot.system:
            meta["obstruction"] = repr(float(aot.system["obstruction_diameter_m"])
                                       / float(aot.system["diameter_m"]))
    if "wavelength_m" in aot.atmosphere:
        meta["wavelength_nm"] = repr(float(aot.atmosphere["wavelength_m"]) * 1e9)
    if "pupil_mask.npy" in aot.arrays:
        meta["n_pix"] = str(aot.arrays["pupil_mask.npy"].shape[0])
    for name, arr in aot.arrays.items():
        writer.add_array_attachment(name, arr)
    writer.add_vector_channel(SLOPES, aot.n_slopes, units=aot.slope_units,
                              frames_expected=int(aot.slopes.shape[0]))
    writer.add_vector_channel(COMMANDS, aot.n_actuators, units=aot.command_units,
                              frames_expected=int(aot.commands.shape[0]))
    dt = 1e9 / rate
    total = aot.slopes.shape[0] + aot.commands.shape[0]
    with track(progress, total, f"import {p.name}") as bar:
        for topic, data, frames, times in (
                (SLOPES, aot.slopes, aot.slope_frames, aot.slope_times_ns),
                (COMMANDS, aot.commands, aot.command_frames, aot.command_times_ns)):
            if times is None:
                times = np.round(frames * dt).astype(np.int64)
            for i in range(0, data.shape[0], _BLOCK):
                j = min(i + _BLOCK, data.shape[0])
                writer.write(topic, frames[i:j], times[i:j], data[i:j])
                bar.update(j - i)
    pol = _write_pol(aot, writer, progress)
    if pol is not None:
        meta["pol_latency_frames"] = pol["latency_frames"]
    return meta


def _write_pol(aot: AOTLoop, writer: Any, progress: ProgressArg) -> dict[str, str] | None:
    """``/pol/commands`` (what ``tt replay`` trains on) when the file has what POL needs.

    POL(t) = R s(t) + the command on the mirror during exposure t (possibly fractional latency),
    with the loop delay the file records; the latency is also estimated from the data
    (:func:`telemetry_tools.control.latency.estimate_latency`), reported, and used when the file
    records none. Needs the control matrix and slopes and commands on the same frames;
    otherwise a note says why there is no POL channel.
    """
    from telemetry_tools.control.latency import estimate_latency
    from telemetry_tools.control.pol import POLReconstructor
    from telemetry_tools.progress import track

    R = aot.arrays.get("control_matrix.npy")
    why = None
    if R is None:
        why = "the file has no control matrix"
    elif not np.array_equal(aot.slope_frames, aot.command_frames):
        why = "measurements and commands are on different frames"
    elif aot.closed is False:
        why = "the loop was open (the commands did not act on the measurements)"
    if why is not None:
        aot.notes.append(f"no /pol/commands: {why}")
        return None
    R64 = np.asarray(R, dtype=np.float64)
    frames = aot.command_frames
    # The delay the file records is what the observatory measured or configured: POL uses it.
    # The scan runs as a check (and is the fallback when the file records no delay).
    recorded = aot.delay_frames if aot.delay_frames is not None and aot.delay_frames >= 1 \
        else None
    est, scan_error = None, ""
    try:
        # a check needs fewer frames than an estimate that POL will rely on
        # with the file's interaction matrix the scan need not pseudo-invert R (an SVD)
        est = estimate_latency(aot.slopes, aot.commands, R64, frames=frames,
                                      interaction_matrix=aot.arrays.get("interaction_matrix.npy"),
                                      max_frames=5_000 if recorded is not None else 20_000)
    except TTError as exc:
        scan_error = _one_line(exc)
    if recorded is not None:
        latency, source = recorded, "recorded (AOT Loop.delay)"
    elif est is not None:
        latency, source = est.latency, "estimated (POL increment variance scan)"
    else:
        aot.notes.append(f"no /pol/commands: the file records no loop delay >= 1 frame and the "
                         f"latency scan failed ({scan_error})")
        return None
    extra: dict[str, str] = {}
    if est is not None:
        extra = {"estimated_latency_frames": repr(est.latency), "latency_cost": repr(est.cost),
                 "latency_contrast": repr(est.contrast()),
                 "latency_frames_used": str(est.frames_used)}
        if recorded is not None and abs(est.latency - recorded) > 0.5:
            aot.notes.append(f"the latency scan finds {est.latency:.2f} frames, the file records "
                             f"a loop delay of {recorded:g}; POL uses the recorded one")
    else:
        extra = {"latency_scan_error": scan_error}
    rec = POLReconstructor(R64, latency)
    dt = 1e9 / aot.rate_hz
    times = aot.command_times_ns
    T = frames.size
    writer.add_vector_channel("/pol/commands", aot.n_actuators, units=aot.command_units,
                              frames_expected=T)
    done = 0
    with track(progress, T, "pseudo-open loop") as bar:
        for i in range(0, T, 8192):
            j = min(i + 8192, T)
            pf, P = rec.step(frames[i:j], aot.slopes[i:j], aot.commands[i:j])
            if pf.size:
                pt = times[i:j][np.isin(frames[i:j], pf)] if times is not None else \
                    np.round(pf * dt).astype(np.int64)
                writer.write("/pol/commands", pf, pt, P)
                done += pf.size
            bar.update(j - i)
    record = {"latency_frames": repr(float(latency)), "method": "commands",
              "latency_source": source, "frames": str(done), **extra}
    if aot.delay_frames is not None:
        record["recorded_delay_frames"] = repr(aot.delay_frames)
    writer.add_metadata("pol", record)
    return record


def _aot_record(aot: AOTLoop) -> dict[str, str]:
    """The ``aot`` metadata record: what identifies the loop in the file, and how it was read."""
    aot_meta = dict(aot.system)
    aot_meta.update({
        "rate_source": aot.rate_source, "wfs_dimensions": str(aot.dimensions),
        "n_subapertures": str(aot.n_subapertures), "n_slopes": str(aot.n_slopes),
        "n_actuators": str(aot.n_actuators), "slope_units": aot.slope_units,
        "command_units": aot.command_units, "slope_dtype": aot.slopes.dtype.str,
        "command_dtype": aot.commands.dtype.str,
        "slope_time_origin": "unix" if aot.slope_times_ns is not None else "first frame",
        "notes": json.dumps(aot.notes[:20]),
    })
    if aot.delay_frames is not None:
        aot_meta["loop_delay_frames"] = repr(aot.delay_frames)
    return aot_meta


