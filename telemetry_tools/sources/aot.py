"""ESO AO telemetry (AOT FITS) in and out of our MCAP log, through ``aotpy``.

An AOT file describes a whole AO system; we use one control loop of it (the one that commands the
corrector with the most actuators when there are several):

======================================  ==========================================================
AOT (aotpy)                             log
======================================  ==========================================================
``WavefrontSensor.measurements``        ``/wfs/slopes`` (``(t, d, s_v)`` flattened d-major: all x
  ``(t, d, s_v)`` or ``(t, d*s_v)``     then all y, as the bench emulator writes them)
``Loop.commands`` ``(t, a_v)``          ``/dm/commands``
``ControlLoop.control_matrix``          attachment ``control_matrix.npy`` ``(a_v, d*s_v)``
``ControlLoop.interaction_matrix``      attachment ``interaction_matrix.npy`` ``(d*s_v, a_v)``
  (``(s_v, d, a_v)`` in AOT)
``DeformableMirror.influence_function`` attachment ``influence_functions.npy`` ``(a_v, h, w)``
``WavefrontSensor.subaperture_mask``    attachments ``subaperture_mask.npy`` (bool) and, when the
                                        valid sub-apertures are not numbered row-major,
                                        ``subaperture_index.npy`` (the AOT map, -1 = invalid)
``Telescope.pupil_mask``                attachment ``pupil_mask.npy``
``Time.frame_numbers`` / ``timestamps`` message frame counters / log times (Unix ns)
``Loop.framerate``, ``Loop.delay``      metadata ``rate_hz``, ``lag_frames`` (rounded) and
                                        ``aot.loop_delay_frames`` (exact)
``AtmosphericParameters``               metadata record ``atmosphere`` (r0, L0, seeing, tau0,
                                        theta0, layer heights / weights / wind, JSON lists)
R s(t) + c on the mirror (POL)          ``/pol/commands`` (for ``tt replay``) when the control
                                        matrix is there; metadata record ``pol``
======================================  ==========================================================

Values are copied, never rescaled, and their units travel with them (AOT asks for commands in m;
the bench emulator writes nm), so a file read and written back holds the same float32 bits.

aotpy pitfalls handled here: ``Time`` wants Python lists (an array makes its writer fail on
``if timestamps``), frame numbers come back as float64 (converted exactly, integrality checked),
and a named image HDU that nothing references makes its reader crash (``HDUList can only append
an HDU``): such HDUs are left out of a temporary copy that aotpy reads instead. External image
files are looked up beside the AOT file, never through aotpy's interactive file dialog.
"""

from __future__ import annotations

import contextlib
import gzip
import json
import math
import os
import re
import sys
import tempfile
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.sources.arrays import file_sha256

#: The primary-header keyword every AOT file carries (the standard's version).
AOT_KEYWORD = "AOT-VERS"
SLOPES, COMMANDS = "/wfs/slopes", "/dm/commands"
_BLOCK = 4096
_MAX_FRAME = (1 << 32) - 1            # MCAP message sequence is uint32
_NS = 1_000_000_000
_INTREF = re.compile(r"\s*INTREF<(.+)>\s*")


# ---------------------------------------------------------------------------- detection


def _open_maybe_gzip(path: Path):
    with open(path, "rb") as fh:
        magic = fh.read(2)
    return gzip.open(path, "rb") if magic == b"\x1f\x8b" else open(path, "rb")


def is_aot(path: str | os.PathLike[str]) -> bool:
    """True if ``path`` is a FITS file whose primary header has the AOT version keyword.

    Reads the primary header only (raw 80-character cards, no astropy), so a plain FITS cube
    is told apart in microseconds and goes to the array importer.
    """
    p = Path(path)
    try:
        with _open_maybe_gzip(p) as fh:
            first = True
            while True:
                block = fh.read(2880)
                if len(block) < 2880:
                    return False
                for i in range(0, 2880, 80):
                    card = block[i:i + 80]
                    key = card[:8].decode("ascii", "replace").rstrip()
                    if first and i == 0 and key != "SIMPLE":
                        return False
                    if key == AOT_KEYWORD and card[8:10] == b"= ":
                        return True
                    if key == "END":
                        return False
                first = False
    except (OSError, EOFError):
        return False


# ---------------------------------------------------------------------------- reading


@dataclass
class AOTLoop:
    """The streams and calibrations of one AOT control loop, checked for consistency.

    ``slopes`` ``(T_s, n_s)`` and ``commands`` ``(T_c, m)`` may be big-endian views of the FITS
    data; everything else is native. ``*_times_ns`` are Unix ns, or None when the file has no
    time stamps (then ``frame * 1e9 / rate``).
    """

    path: Path
    loop_uid: str
    wfs_uid: str
    corrector_uid: str
    slopes: np.ndarray
    commands: np.ndarray
    slope_frames: np.ndarray
    command_frames: np.ndarray
    slope_times_ns: np.ndarray | None
    command_times_ns: np.ndarray | None
    rate_hz: float
    rate_source: str
    delay_frames: float | None
    dimensions: int
    n_subapertures: int
    slope_units: str
    command_units: str
    closed: bool | None
    arrays: dict[str, np.ndarray] = field(default_factory=dict)  # attachments to write
    atmosphere: dict[str, str] = field(default_factory=dict)
    system: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def n_slopes(self) -> int:
        return int(self.slopes.shape[1])

    @property
    def n_actuators(self) -> int:
        return int(self.commands.shape[1])


def _unreferenced_images(path: Path) -> list[str]:
    """Names of image HDUs that no AOT table cell references (aotpy's reader crashes on them)."""
    from astropy.io import fits

    names: list[str] = []
    refs: set[str] = set()
    with fits.open(path, memmap=True) as hdul:
        for hdu in hdul[1:]:
            if hdu.is_image:
                if hdu.name:
                    names.append(hdu.name.upper())
            elif isinstance(hdu, fits.BinTableHDU):
                for col in hdu.columns:
                    if not col.format.endswith("A") or hdu.data is None:
                        continue
                    for v in hdu.data[col.name]:
                        m = _INTREF.fullmatch(str(v))
                        if m:
                            refs.add(m.group(1).upper())
    seen: set[str] = set()
    out = []
    for n in names:
        if n not in refs and n not in seen:
            out.append(n)
        seen.add(n)
    return out


@contextlib.contextmanager
def _readable_copy(path: Path, drop: list[str]) -> Iterator[Path]:
    """``path`` itself, or a temporary copy without the image HDUs named in ``drop``."""
    if not drop:
        yield path
        return
    from astropy.io import fits

    fd, tmp = tempfile.mkstemp(prefix=".tt-aot-", suffix=".fits")
    os.close(fd)
    try:
        with fits.open(path, memmap=True) as hdul:
            keep = [h for i, h in enumerate(hdul)
                    if i == 0 or not (h.is_image and h.name.upper() in drop)]
            fits.HDUList(keep).writeto(tmp, overwrite=True)
        yield Path(tmp)  # aotpy maps the copy's data; unlinking it later is safe on POSIX
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def _read_system(path: Path) -> tuple[Any, list[str]]:
    """``aotpy.AOSystem`` of ``path`` and the reader's warnings; TTError on unreadable files."""
    notes: list[str] = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            system = _aotpy_read(path, path)
        except _StrayImages:
            # aotpy crashes on a named image HDU that nothing references; scanning for them
            # costs a pass over every table, so it is done only when the reader has failed
            try:
                drop = _unreferenced_images(path)
            except OSError as exc:
                raise TTError(f"cannot read {path.name} as FITS: {exc}") from None
            if not drop:
                raise TTError(f"aotpy cannot read {path.name}: an image HDU it cannot "
                              "place") from None
            notes.append(f"left out {len(drop)} image HDU(s) that nothing references: "
                         f"{', '.join(drop[:5])}")
            with _readable_copy(path, drop) as readable:
                system = _aotpy_read(readable, path)
    for w in caught:
        if issubclass(w.category, UserWarning):
            notes.append(_one_line(w.message))
    return system, notes


class _StrayImages(Exception):
    pass


def _aotpy_read(readable: Path, path: Path) -> Any:
    import aotpy

    try:
        return aotpy.AOSystem.read_from_file(readable, file_type="fits", externals="enforce",
                                             externals_directory=str(path.parent))
    except ValueError as exc:
        if "can only append an HDU" in str(exc):
            raise _StrayImages() from None
        raise TTError(f"aotpy cannot read {path.name}: {_one_line(exc)}") from None
    except (KeyError, TypeError, OSError, IndexError) as exc:
        raise TTError(f"aotpy cannot read {path.name}: {_one_line(exc)}") from None
    except Exception as exc:
        # aotpy's verification error lives in a private module: match it by name
        if type(exc).__name__ == "AOTVerificationException":
            raise TTError(f"{path.name} is not a valid AOT file: {_one_line(exc)}") from None
        raise


def _one_line(obj: object) -> str:
    return " ".join(str(obj).split())


def _frames_from(values: Any, T: int, where: str) -> np.ndarray:
    """aotpy's float64 frame numbers as exact int64 (whole, finite, increasing, < 2**32)."""
    f = np.asarray(values, dtype=np.float64)
    if f.shape != (T,):
        raise TTError(f"{where} has {f.size} frame numbers for {T} frames")
    if not np.all(np.isfinite(f)):
        raise TTError(f"{where} has missing (null) frame numbers")
    if np.any(f != np.floor(f)):
        bad = int(np.flatnonzero(f != np.floor(f))[0])
        raise TTError(f"{where} has a fractional frame number {f[bad]!r} at row {bad}; frame "
                      "numbers must be whole counts")
    if f.size and (f.min() < 0 or f.max() > _MAX_FRAME):
        raise TTError(f"{where} has frame numbers outside 0..2**32-1")
    out = f.astype(np.int64)
    if T > 1 and np.any(np.diff(out) <= 0):
        bad = int(np.flatnonzero(np.diff(out) <= 0)[0])
        raise TTError(f"{where}: frame numbers must increase, but row {bad + 1} has "
                      f"{out[bad + 1]} after {out[bad]}")
    return out


def seconds_to_ns(ts: np.ndarray) -> np.ndarray:
    """Unix seconds (float64) to int64 ns, rounded to the nearest ns without losing digits."""
    ts = np.asarray(ts, dtype=np.float64)
    sec = np.floor(ts)
    frac = ts - sec                     # exact: both are close in magnitude
    return sec.astype(np.int64) * _NS + np.round(frac * 1e9).astype(np.int64)


def ns_to_seconds(ns: np.ndarray) -> np.ndarray:
    """Inverse of :func:`seconds_to_ns`: gives back the very float64 for present-day Unix times
    (their float64 step, ~240 ns, is far above the 0.5 ns rounding)."""
    ns = np.asarray(ns, dtype=np.int64)
    return (ns // _NS).astype(np.float64) + (ns % _NS) / 1e9


def _times_from(values: Any, T: int, where: str) -> np.ndarray:
    ts = np.asarray(values, dtype=np.float64)
    if ts.shape != (T,):
        raise TTError(f"{where} has {ts.size} time stamps for {T} frames")
    if not np.all(np.isfinite(ts)) or (ts.size and ts.min() < 0):
        raise TTError(f"{where} has missing or negative time stamps")
    if T > 1 and np.any(np.diff(ts) < 0):
        raise TTError(f"{where}: time stamps go backwards")
    return seconds_to_ns(ts)


def _time_of(image: Any, loop: Any) -> Any:
    t = getattr(image, "time", None)
    return t if t is not None else loop.time


def _stream_time(time: Any, T: int, where: str
                 ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(frames or None, Unix ns or None) of one stream from its aotpy Time."""
    if time is None:
        return None, None
    fn, ts = list(time.frame_numbers or []), list(time.timestamps or [])
    frames = _frames_from(fn, T, f"{where} (Time {time.uid!r})") if fn else None
    times = _times_from(ts, T, f"{where} (Time {time.uid!r})") if ts else None
    return frames, times


def _frames_from_times(times: np.ndarray, rate: float, where: str) -> np.ndarray:
    """Frame counters from time stamps on a ``rate`` grid (so dropped frames show as gaps)."""
    x = (times - times[0]).astype(np.float64) * (rate / 1e9)
    k = np.round(x)
    off = np.abs(x - k)
    if off.size and off.max() > 0.25:
        raise TTError(f"{where} has no frame numbers and its time stamps are off the "
                      f"{rate:g} Hz frame grid by up to {off.max():.2f} frames")
    f = k.astype(np.int64)
    if f.size > 1 and np.any(np.diff(f) <= 0):
        raise TTError(f"{where} has no frame numbers and two time stamps fall on one frame")
    return f


def _shape(a: Any) -> str:
    return "x".join(str(s) for s in np.shape(a))


def _image_data(img: Any) -> np.ndarray | None:
    return None if img is None or img.data is None else np.asarray(img.data)


def _native(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("="))


def _pick_loop(system: Any, name: str) -> tuple[Any, list[str]]:
    import aotpy

    loops = [lp for lp in system.loops if isinstance(lp, aotpy.ControlLoop)]
    if not loops:
        raise TTError(f"{name} has no control loop (an AOT CONTROL loop from a wavefront sensor "
                      "to a corrector, with measurements and commands); nothing to ingest")
    usable = [lp for lp in loops if lp.commands is not None and lp.input_sensor is not None
              and lp.input_sensor.measurements is not None]
    if not usable:
        lp = loops[0]
        what = "commands" if lp.commands is None else "WFS measurements"
        raise TTError(f"control loop {lp.uid!r} of {name} has no {what}; tt needs both the "
                      "WFS measurements and the loop commands")

    def size(lp: Any) -> tuple[int, int]:
        dm = isinstance(lp.commanded_corrector, aotpy.DeformableMirror)
        return int(dm), int(np.shape(lp.commands.data)[-1])

    best = max(usable, key=size)
    others = [lp.uid for lp in usable if lp is not best]
    return best, others


def read_aot(path: str | os.PathLike[str]) -> AOTLoop:
    """Read one control loop of an AOT file and check that its parts fit together.

    Raises TTError (one line) for a file aotpy cannot read, without a usable control loop, or
    whose shapes, frame numbers or time stamps disagree.
    """
    import aotpy

    p = Path(path)
    name = p.name
    system, notes = _read_system(p)
    loop, others = _pick_loop(system, name)
    if others:
        notes.append(f"used loop {loop.uid!r}; also in the file: {', '.join(others)}")
    wfs = loop.input_sensor
    cor = loop.commanded_corrector

    meas = _image_data(wfs.measurements)
    cmds = _image_data(loop.commands)
    if meas is None or cmds is None:
        raise TTError(f"the {'measurements' if meas is None else 'commands'} image of loop "
                      f"{loop.uid!r} in {name} holds no data")
    if meas.ndim not in (2, 3) or meas.shape[0] < 1:
        raise TTError(f"measurements of WFS {wfs.uid!r} in {name} have shape {_shape(meas)}; "
                      "expected (frames, d, subapertures) or (frames, values)")
    if cmds.ndim != 2 or cmds.shape[0] < 1:
        raise TTError(f"commands of loop {loop.uid!r} in {name} have shape {_shape(cmds)}; "
                      "expected (frames, actuators)")
    d = int(wfs.dimensions) if wfs.dimensions is not None else (meas.shape[1] if meas.ndim == 3
                                                                else 2)
    sv = wfs.n_valid_subapertures
    if meas.ndim == 3:
        if meas.shape[1] != d or (sv is not None and meas.shape[2] != int(sv)):
            raise TTError(f"measurements of WFS {wfs.uid!r} in {name} have shape {_shape(meas)} "
                          f"but the WFS declares {d} dimensions x {sv} valid subapertures")
        sv = meas.shape[2]
    else:
        if sv is None:
            if meas.shape[1] % d:
                raise TTError(f"measurements of WFS {wfs.uid!r} in {name} have "
                              f"{meas.shape[1]} values per frame, not a multiple of {d}")
            sv = meas.shape[1] // d
        elif meas.shape[1] != d * int(sv):
            raise TTError(f"measurements of WFS {wfs.uid!r} in {name} have {meas.shape[1]} "
                          f"values per frame but the WFS declares {d} x {sv}")
    sv = int(sv)
    ns = d * sv
    slopes = meas.reshape(meas.shape[0], ns)
    m = cmds.shape[1]
    if cor is not None and cor.n_valid_actuators is not None and int(cor.n_valid_actuators) != m:
        raise TTError(f"commands of loop {loop.uid!r} in {name} have {m} values per frame but "
                      f"corrector {cor.uid!r} declares {int(cor.n_valid_actuators)} valid "
                      "actuators")

    # -- frame rate, frame numbers and time stamps
    rate = loop.framerate
    rate_source = "Loop.framerate"
    if rate is not None and not (math.isfinite(float(rate)) and float(rate) > 0):
        raise TTError(f"loop {loop.uid!r} in {name} has frame rate {rate!r}; it must be > 0")
    ts_time, tc_time = _time_of(wfs.measurements, loop), _time_of(loop.commands, loop)
    Ts, Tc = slopes.shape[0], cmds.shape[0]
    if ts_time is tc_time and ts_time is not None and Ts != Tc:
        raise TTError(f"measurements of WFS {wfs.uid!r} have {Ts} frames but the commands of "
                      f"loop {loop.uid!r} have {Tc}, on the same time axis {ts_time.uid!r}")
    if ts_time is None and tc_time is None and Ts != Tc:
        raise TTError(f"measurements of WFS {wfs.uid!r} have {Ts} frames but the commands of "
                      f"loop {loop.uid!r} have {Tc}, and no time axis says how they align")
    sf, st = _stream_time(ts_time, Ts, f"measurements of {wfs.uid!r} in {name}")
    cf, ct = _stream_time(tc_time, Tc, f"commands of {loop.uid!r} in {name}")
    if rate is None:
        for f, t in ((cf, ct), (sf, st)):
            if f is not None and t is not None and f.size > 1 and t[-1] > t[0]:
                rate = (f[-1] - f[0]) / ((t[-1] - t[0]) / 1e9)
                rate_source = "frame numbers / time stamps"
                break
        else:
            raise TTError(f"loop {loop.uid!r} in {name} has no frame rate (Loop.framerate) and "
                          "no frame numbers with time stamps to measure it")
    rate = float(rate)
    if sf is None:
        sf = _frames_from_times(st, rate, f"measurements of {wfs.uid!r}") if st is not None \
            else np.arange(Ts, dtype=np.int64)
    if cf is None:
        cf = _frames_from_times(ct, rate, f"commands of {loop.uid!r}") if ct is not None \
            else np.arange(Tc, dtype=np.int64)
    for f, t, what in ((sf, st, "measurements"), (cf, ct, "commands")):
        if t is not None and f.size > 1:
            dt = np.diff(t) / 1e9
            expect = np.diff(f) / rate
            bad = np.flatnonzero(np.abs(dt - expect) > 0.5 / rate)
            if bad.size:
                notes.append(f"{what}: {bad.size} time step(s) disagree with the frame numbers "
                             f"at {rate:g} Hz (first after frame {int(f[bad[0]])})")

    # -- calibrations
    arrays: dict[str, np.ndarray] = {}
    cm = _image_data(loop.control_matrix)
    if cm is not None:
        if cm.shape not in ((m, d, sv), (m, ns)):
            raise TTError(f"control matrix of loop {loop.uid!r} in {name} has shape "
                          f"{_shape(cm)}; with {m} actuators and {d} x {sv} measurements it must "
                          f"be {m}x{d}x{sv}")
        arrays["control_matrix.npy"] = _native(cm.reshape(m, ns))
    im = _image_data(loop.interaction_matrix)
    if im is not None:
        if im.shape == (sv, d, m):
            im2 = np.transpose(im, (1, 0, 2)).reshape(ns, m)
        elif im.shape == (ns, m):
            im2 = im
        else:
            raise TTError(f"interaction matrix of loop {loop.uid!r} in {name} has shape "
                          f"{_shape(im)}; with {d} x {sv} measurements and {m} actuators it must "
                          f"be {sv}x{d}x{m}")
        arrays["interaction_matrix.npy"] = _native(im2)
    if isinstance(cor, aotpy.DeformableMirror):
        ifs = _image_data(cor.influence_function)
        if ifs is not None:
            if ifs.ndim != 3 or ifs.shape[0] != m:
                raise TTError(f"influence functions of {cor.uid!r} in {name} have shape "
                              f"{_shape(ifs)}; expected ({m}, height, width)")
            arrays["influence_functions.npy"] = _native(ifs)
    sub = _image_data(wfs.subaperture_mask)
    if sub is not None and sub.ndim == 2:
        valid = sub != -1
        if int(valid.sum()) != sv:
            raise TTError(f"subaperture mask of WFS {wfs.uid!r} in {name} has "
                          f"{int(valid.sum())} valid cells but the measurements have {sv} "
                          "subapertures")
        arrays["subaperture_mask.npy"] = valid
        if not np.array_equal(sub[valid], np.arange(sv)):
            arrays["subaperture_index.npy"] = _native(sub.astype(np.int32))
    tel = system.main_telescope
    pupil = _image_data(getattr(tel, "pupil_mask", None))
    if pupil is None and cor is not None:
        pupil = _image_data(cor.pupil_mask)
    if pupil is not None and pupil.ndim == 2:
        arrays["pupil_mask.npy"] = pupil != 0

    sysmeta = {"system_name": system.name or "", "ao_mode": system.ao_mode or "",
               "loop_uid": loop.uid, "wfs_uid": wfs.uid, "wfs_type": type(wfs).__name__,
               "corrector_uid": cor.uid if cor is not None else "",
               "corrector_type": type(cor).__name__ if cor is not None else "",
               "source_uid": wfs.source.uid if wfs.source is not None else "",
               "source_type": type(wfs.source).__name__ if wfs.source is not None else ""}
    if system.date_beginning is not None:
        sysmeta["date_beginning"] = system.date_beginning.isoformat()
    if system.date_end is not None:
        sysmeta["date_end"] = system.date_end.isoformat()
    if tel is not None:
        for key, attr in (("diameter_m", "enclosing_diameter"),
                          ("obstruction_diameter_m", "obstruction_diameter")):
            v = getattr(tel, attr, None)
            if v is not None and math.isfinite(float(v)):
                sysmeta[key] = repr(float(v))
    if wfs.wavelength is not None:
        sysmeta["wfs_wavelength_m"] = repr(float(wfs.wavelength))
    num = _image_data(loop.time_filter_num)
    if num is not None and num.size:
        sysmeta["time_filter_num"] = json.dumps(np.asarray(num, np.float64).tolist())
    den = _image_data(loop.time_filter_den)
    if den is not None and den.size:
        sysmeta["time_filter_den"] = json.dumps(np.asarray(den, np.float64).tolist())

    delay = loop.delay
    delay = float(delay) if delay is not None and math.isfinite(float(delay)) else None
    return AOTLoop(
        path=p, loop_uid=loop.uid, wfs_uid=wfs.uid, corrector_uid=sysmeta["corrector_uid"],
        slopes=slopes, commands=cmds, slope_frames=sf, command_frames=cf,
        slope_times_ns=st, command_times_ns=ct, rate_hz=rate, rate_source=rate_source,
        delay_frames=delay, dimensions=d, n_subapertures=sv,
        slope_units=wfs.measurements.unit or "",
        command_units=loop.commands.unit or "m",   # AOT's unit for commands
        closed=loop.closed, arrays=arrays, atmosphere=_atmosphere(system), system=sysmeta,
        notes=notes)


def _floats(v: Any) -> list[float]:
    return [float(x) if x is not None else float("nan") for x in (v or [])]


#: Metadata key ↔ aotpy AtmosphericParameters attribute, read and exported alike (so the round
#: trip cannot drift): per-time series (lists) and per-layer arrays (images).
_ATM_SERIES = (("r0_m", "r0"), ("seeing_arcsec", "seeing"), ("tau0_s", "tau0"),
               ("theta0_rad", "theta0"))
_ATM_LAYERS = (("layer_weights", "layers_relative_weight"), ("layer_heights_m", "layers_height"),
               ("L0_m", "layers_l0"), ("wind_speed_ms", "layers_wind_speed"),
               ("wind_direction_deg", "layers_wind_direction"))


def _atmosphere(system: Any) -> dict[str, str]:
    """The first AtmosphericParameters as strings (JSON lists; SI units as in AOT)."""
    if not system.atmosphere_params:
        return {}
    a = system.atmosphere_params[0]
    out: dict[str, str] = {"uid": a.uid}
    if len(system.atmosphere_params) > 1:
        out["others"] = json.dumps([x.uid for x in system.atmosphere_params[1:]])
    if a.wavelength is not None and math.isfinite(float(a.wavelength)):
        out["wavelength_m"] = repr(float(a.wavelength))
    for key, attr in _ATM_SERIES:
        vals = _floats(getattr(a, attr))
        if vals:
            out[key] = json.dumps(vals)
    for key, attr in _ATM_LAYERS:
        d = _image_data(getattr(a, attr))
        if d is not None:
            out[key] = json.dumps(np.asarray(d, np.float64).tolist())
    if a.time is not None and a.time.timestamps:
        out["timestamps_s"] = json.dumps(_floats(a.time.timestamps))
    return out


# ---------------------------------------------------------------------------- ingest


def ingest_aot(path: str | os.PathLike[str], writer: Any, quiet: bool = True) -> dict[str, str]:
    """Write one AOT control loop into an open ``LogWriter``; returns the metadata written.

    Channels ``/wfs/slopes`` and ``/dm/commands`` (``tt.FrameVector``), the matrices and masks
    as attachments, and metadata records ``telemetry_tools``, ``aot`` and (when the file has
    them) ``atmosphere``. Dropped frames (gaps in the frame numbers, or in the time stamps when
    there are no frame numbers) stay gaps in the log, which ``tt info`` lists.
    """
    from concurrent.futures import ThreadPoolExecutor

    p = Path(path)
    with ThreadPoolExecutor(max_workers=1) as pool:
        # hashlib releases the GIL: the file is hashed while aotpy reads it and the log is written
        sha = pool.submit(file_sha256, p)
        aot = read_aot(p)
        meta = _ingest_streams(p, aot, writer, quiet)
        meta["source_sha256"] = sha.result()
    writer.add_metadata("telemetry_tools", meta)
    writer.add_metadata("aot", _aot_record(aot))
    if aot.atmosphere:
        writer.add_metadata("atmosphere", aot.atmosphere)
    if aot.notes and not quiet:
        more = f" (+{len(aot.notes) - 1} more, see the log's aot metadata)" \
            if len(aot.notes) > 1 else ""
        print(f"tt ingest: note: {p.name}: {aot.notes[0]}{more}", file=sys.stderr)
    return meta


def _ingest_streams(p: Path, aot: AOTLoop, writer: Any, quiet: bool) -> dict[str, str]:
    """Attachments, channels and frames of ``aot`` into ``writer``; the top metadata record."""
    from telemetry_tools import __version__
    from telemetry_tools.log.schemas import schema_version
    from telemetry_tools.progress import Progress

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
    with Progress(total, f"import {p.name}", quiet=quiet) as bar:
        for topic, data, frames, times in (
                (SLOPES, aot.slopes, aot.slope_frames, aot.slope_times_ns),
                (COMMANDS, aot.commands, aot.command_frames, aot.command_times_ns)):
            if times is None:
                times = np.round(frames * dt).astype(np.int64)
            for i in range(0, data.shape[0], _BLOCK):
                j = min(i + _BLOCK, data.shape[0])
                writer.write(topic, frames[i:j], times[i:j], data[i:j])
                bar.update(j - i)
    pol = _write_pol(aot, writer, quiet)
    if pol is not None:
        meta["pol_latency_frames"] = pol["latency_frames"]
    return meta


def _write_pol(aot: AOTLoop, writer: Any, quiet: bool) -> dict[str, str] | None:
    """``/pol/commands`` (what ``tt replay`` trains on) when the file has what POL needs.

    POL(t) = R s(t) + the command on the mirror during exposure t (possibly fractional latency),
    with the loop delay the file records; the latency is also estimated from the data
    (:func:`telemetry_tools.control.pol.estimate_latency`), reported, and used when the file
    records none. Needs the control matrix and slopes and commands on the same frames;
    otherwise a note says why there is no POL channel.
    """
    from telemetry_tools.control import pol as polmod
    from telemetry_tools.progress import Progress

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
        est = polmod.estimate_latency(aot.slopes, aot.commands, R64, frames=frames,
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
    rec = polmod.POLReconstructor(R64, latency)
    dt = 1e9 / aot.rate_hz
    times = aot.command_times_ns
    T = frames.size
    writer.add_vector_channel("/pol/commands", aot.n_actuators, units=aot.command_units,
                              frames_expected=T)
    done = 0
    with Progress(T, "pseudo-open loop", quiet=quiet) as bar:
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


# ---------------------------------------------------------------------------- export


def _subaperture_map(mask: np.ndarray, sv: int) -> np.ndarray | None:
    mask = np.asarray(mask, bool)
    if mask.ndim != 2 or int(mask.sum()) != sv:
        return None
    out = np.full(mask.shape, -1, dtype=np.int32)
    out[mask] = np.arange(sv, dtype=np.int32)
    return out


def _unix_times(meta: dict[str, str], key: str) -> bool:
    return meta.get(key) == "unix"


def system_from_log(reader: Any, quiet: bool = True) -> tuple[Any, dict[str, Any]]:
    """Build an ``aotpy.AOSystem`` (one SCAO control loop) from a log with slopes and commands.

    Returns the system and a small report (frames, shapes). Raises TTError when the log lacks
    the streams, the rate, or has matrices whose shapes do not fit the streams.
    """
    import datetime

    import aotpy

    from telemetry_tools import __version__
    from telemetry_tools.progress import Progress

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
    with Progress(si.count + ci.count, f"read {name}", quiet=quiet) as bar:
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
               force: bool = False, quiet: bool = True) -> dict[str, Any]:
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
        system, report = system_from_log(reader, quiet=quiet)
    with atomic_path(outp, force, suffix=".fits") as tmp:
        try:
            system.write_to_file(tmp, file_type="fits", overwrite=True)
        except ValueError as exc:
            raise TTError(f"aotpy refused the system built from {src.name}: "
                          f"{_one_line(exc)}") from None
    report["output"] = str(outp)
    report["bytes"] = outp.stat().st_size
    return report


__all__ = ["AOTLoop", "export_aot", "file_sha256", "ingest_aot", "is_aot", "ns_to_seconds",
           "read_aot", "seconds_to_ns", "system_from_log"]
