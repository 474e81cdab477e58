"""Log to ESO AOT FITS through aotpy (one SCAO loop)."""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.io.aot_common import (
    _ATM_LAYERS,
    _ATM_SERIES,
    COMMANDS,
    SLOPES,
    _subaperture_map,
    ns_to_seconds,
)
from telemetry_tools.io.aot_read import _one_line, _shape
from telemetry_tools.progress import ProgressArg


def _unix_times(meta: dict[str, str], key: str) -> bool:
    return meta.get(key) == "unix"


def system_from_log(reader: Any, progress: ProgressArg = None) -> tuple[Any, dict[str, Any]]:
    """Build an ``aotpy.AOSystem`` (one SCAO control loop) from a log with slopes and commands.

    Returns the system and a small report (frames, shapes). Raises TTError when the log lacks
    the streams, the rate, or has matrices whose shapes do not fit the streams.
    """
    import datetime

    import aotpy

    from telemetry_tools._version import __version__
    from telemetry_tools.progress import track

    name = Path(reader.path).name
    missing = [t for t in (SLOPES, COMMANDS) if t not in reader.channels]
    if missing:
        raise TTError(f"{name} has no {' and no '.join(missing)} channel; tt export writes "
                      "closed-loop telemetry (WFS slopes and DM commands), e.g. a bench run or "
                      "an ingested AOT file")
    meta = reader.metadata
    top = meta.get("telemetry_tools", {})
    am = meta.get("aot", {})
    bench = meta.get("bench", {})
    rate = reader.rate_hz
    if not rate or not rate > 0:
        raise TTError(f"{name} records no frame rate (metadata rate_hz); cannot write AOT")
    si, ci = reader.channels[SLOPES], reader.channels[COMMANDS]
    ns, m = si.m, ci.m
    d = int(am.get("wfs_dimensions", "2"))
    if ns % d:
        raise TTError(f"{SLOPES} of {name} has {ns} values per frame, not {d} per subaperture")
    sv = ns // d
    with track(progress, si.count + ci.count, f"read {name}") as bar:
        s = reader.read(SLOPES)
        bar.update(len(s))
        c = reader.read(COMMANDS)
        bar.update(len(c))
    if len(s) == 0 or len(c) == 0:
        raise TTError(f"{name} has no frames on {SLOPES if len(s) == 0 else COMMANDS}")

    def attachment(att: str, shape: tuple[int, ...] | None, what: str) -> np.ndarray | None:
        if att not in reader.attachment_names:
            return None
        a = reader.array_attachment(att)
        if shape is not None and a.shape != shape:
            raise TTError(f"{att} in {name} has shape {_shape(a)} but the streams need "
                          f"{_shape(np.empty(shape, dtype=bool))} ({what})")
        return a

    cm = attachment("control_matrix.npy", (m, ns), "actuators x slopes")
    im = attachment("interaction_matrix.npy", (ns, m), "slopes x actuators")
    ifs = attachment("influence_functions.npy", None, "")
    if ifs is not None and (ifs.ndim != 3 or ifs.shape[0] != m):
        raise TTError(f"influence_functions.npy in {name} has shape {_shape(ifs)}; expected "
                      f"({m}, height, width)")

    def time_axis(uid: str, block: Any, unix: bool) -> Any:
        # aotpy's Time wants lists: with arrays its writer fails on ``if time.timestamps``
        kw: dict[str, Any] = {"frame_numbers": block.frames.tolist()}
        if unix:
            kw["timestamps"] = ns_to_seconds(block.times_ns).tolist()
        return aotpy.Time(uid, **kw)

    cmd_unix = _unix_times(top, "time_origin")
    slope_unix = _unix_times(am, "slope_time_origin") if am else cmd_unix
    loop_time = time_axis(am.get("time_uid", "tt loop time"), c, cmd_unix)
    same = np.array_equal(s.frames, c.frames) and (
        not cmd_unix or np.array_equal(s.times_ns, c.times_ns)) and slope_unix == cmd_unix
    slope_time = loop_time if same else time_axis("tt wfs time", s, slope_unix)

    system = aotpy.AOSystem(ao_mode=am.get("ao_mode") or "SCAO",
                            name=am.get("system_name") or top.get("scenario_name") or None)
    if cmd_unix:
        system.date_beginning = datetime.datetime.fromtimestamp(
            float(ns_to_seconds(c.times_ns[:1])[0]), datetime.timezone.utc)
        system.date_end = datetime.datetime.fromtimestamp(
            float(ns_to_seconds(c.times_ns[-1:])[0]), datetime.timezone.utc)
    tel = aotpy.MainTelescope(am.get("telescope_uid", "tt telescope"))
    diam = top.get("diameter_m") or bench.get("diameter_m")
    if diam:
        tel.enclosing_diameter = float(diam)
        obs = top.get("obstruction")
        if obs and float(obs) > 0:
            tel.obstruction_diameter = float(obs) * float(diam)
    if "pupil_mask.npy" in reader.attachment_names:
        tel.pupil_mask = aotpy.Image("tt pupil mask",
                                     reader.array_attachment("pupil_mask.npy").astype(np.int16))
    system.main_telescope = tel
    src_cls = {"ScienceStar": aotpy.ScienceStar}.get(am.get("source_type", ""),
                                                     aotpy.NaturalGuideStar)
    src = src_cls(am.get("source_uid") or "tt guide star")
    system.sources = [src]
    slope_units = si.units or None
    wfs_kw: dict[str, Any] = {}
    smap = None
    if "subaperture_index.npy" in reader.attachment_names:
        smap = reader.array_attachment("subaperture_index.npy").astype(np.int32)
    elif "subaperture_mask.npy" in reader.attachment_names:
        smap = _subaperture_map(reader.array_attachment("subaperture_mask.npy"), sv)
    if smap is not None and int((smap != -1).sum()) == sv:
        wfs_kw["subaperture_mask"] = aotpy.Image("tt subaperture mask", smap)
    if am.get("wfs_wavelength_m"):
        wfs_kw["wavelength"] = float(am["wfs_wavelength_m"])
    meas = aotpy.Image("tt wfs measurements", s.data.reshape(len(s), d, sv), unit=slope_units,
                       time=None if same else slope_time)
    if d == 2 and am.get("wfs_type", "ShackHartmann") == "ShackHartmann":
        wfs = aotpy.ShackHartmann(am.get("wfs_uid") or "tt wfs", source=src,
                                  n_valid_subapertures=sv, measurements=meas, **wfs_kw)
    else:
        wfs = aotpy.Pyramid(am.get("wfs_uid") or "tt wfs", source=src, dimensions=d,
                            n_sides=4, n_valid_subapertures=sv, measurements=meas, **wfs_kw)
    system.wavefront_sensors = [wfs]
    dm = aotpy.DeformableMirror(am.get("corrector_uid") or "tt dm", telescope=tel,
                                n_valid_actuators=m)
    if ifs is not None:
        dm.influence_function = aotpy.Image("tt influence functions", ifs)
    system.wavefront_correctors = [dm]

    delay = am.get("loop_delay_frames") or bench.get("latency_frames") or top.get("lag_frames")
    loop = aotpy.ControlLoop(
        am.get("loop_uid") or "tt loop", input_sensor=wfs, commanded_corrector=dm,
        time=loop_time, framerate=float(rate),
        delay=float(delay) if delay else None,
        closed=top.get("loop", "closed") != "open",
        commands=aotpy.Image("tt dm commands", c.data, unit=ci.units or None))
    if cm is not None:
        loop.control_matrix = aotpy.Image("tt control matrix", cm.reshape(m, d, sv))
    if im is not None:
        loop.interaction_matrix = aotpy.Image(
            "tt interaction matrix", np.ascontiguousarray(
                np.transpose(im.reshape(d, sv, m), (1, 0, 2))))
    for key, img in (("time_filter_num", "tt time filter num"),
                     ("time_filter_den", "tt time filter den")):
        if am.get(key):
            setattr(loop, key, aotpy.Image(img, np.asarray(json.loads(am[key]), np.float64)))
    system.loops = [loop]
    atm = _atmosphere_from_meta(meta)
    if atm is not None:
        system.atmosphere_params = [atm]
    system.metadata = [
        aotpy.Metadatum("TTSRC", name[:60], "telemetry_tools log exported"),
        aotpy.Metadatum("TTVERS", __version__, "telemetry_tools version"),
    ]
    if top.get("source_sha256"):
        system.metadata.append(aotpy.Metadatum("TTSHA256", top["source_sha256"][:64]))
    report = {"frames": {SLOPES: len(s), COMMANDS: len(c)}, "n_slopes": ns, "n_actuators": m,
              "rate_hz": float(rate), "delay_frames": float(delay) if delay else None,
              "matrices": [k for k, v in (("control_matrix", cm), ("interaction_matrix", im),
                                          ("influence_functions", ifs)) if v is not None]}
    return system, report


def _atmosphere_from_meta(meta: dict[str, dict[str, str]]) -> Any:
    import aotpy

    a = meta.get("atmosphere")
    if a:
        atm = aotpy.AtmosphericParameters(a.get("uid") or "tt atmosphere")
        if a.get("wavelength_m"):
            atm.wavelength = float(a["wavelength_m"])
        for key, attr in _ATM_SERIES:
            if a.get(key):
                setattr(atm, attr, [float(x) for x in json.loads(a[key])])
        for key, attr in _ATM_LAYERS:
            if a.get(key):
                setattr(atm, attr, aotpy.Image(f"tt {attr}",
                                               np.asarray(json.loads(a[key]), np.float64)))
        return atm
    bench = meta.get("bench", {})
    if bench.get("r0_m"):
        # the emulator's turbulence: one row (time instant), one column per layer
        atm = aotpy.AtmosphericParameters("tt atmosphere", wavelength=500e-9,
                                          r0=[float(bench["r0_m"])])
        layers = [dict(kv.split("=", 1) for kv in ly.split(","))
                  for ly in bench.get("layers", "").split(";") if ly]
        with contextlib.suppress(ValueError, KeyError):
            if layers:
                atm.layers_wind_speed = aotpy.Image(
                    "tt layers wind speed", np.array([[float(ly["speed"]) for ly in layers]]))
                atm.layers_wind_direction = aotpy.Image(
                    "tt layers wind direction",
                    np.array([[float(ly["direction"]) for ly in layers]]))
                atm.layers_l0 = aotpy.Image(
                    "tt layers l0", np.array([[float(ly["L0"]) for ly in layers]]))
        return atm
    return None


def export_aot(log_path: str | os.PathLike[str], out: str | os.PathLike[str],
               force: bool = False, progress: ProgressArg = None) -> dict[str, Any]:
    """Write the closed-loop streams of a log as an AOT FITS file (atomically).

    Refuses to overwrite ``out`` without ``force``; the file appears only when complete.
    """
    from telemetry_tools.fileio import atomic_path, check_output
    from telemetry_tools.log.reader import LogReader

    src = Path(log_path)
    if not src.is_file():
        raise TTError(f"{src} does not exist" if not src.exists() else f"{src} is not a file")
    outp = check_output(out, force, inputs=(src,))
    with LogReader(src) as reader:
        system, report = system_from_log(reader, progress=progress)
    with atomic_path(outp, force, suffix=".fits") as tmp:
        try:
            system.write_to_file(tmp, file_type="fits", overwrite=True)
        except ValueError as exc:
            raise TTError(f"aotpy refused the system built from {src.name}: "
                          f"{_one_line(exc)}") from None
    report["output"] = str(outp)
    report["bytes"] = outp.stat().st_size
    return report
