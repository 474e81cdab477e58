"""ESO AOT FITS reading through aotpy, with the workarounds real files need."""

from __future__ import annotations

import contextlib
import gzip
import json
import math
import os
import re
import tempfile
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.io.aot_common import (
    _ATM_LAYERS,
    _ATM_SERIES,
    AOT_KEYWORD,
    _floats,
    seconds_to_ns,
)

_BLOCK = 4096


_MAX_FRAME = (1 << 32) - 1            # MCAP message sequence is uint32


_INTREF = re.compile(r"\s*INTREF<(.+)>\s*")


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
