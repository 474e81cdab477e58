"""Array files as telemetry: ``.npy``, ``.npz``, FITS cubes and HDF5 datasets.

A source is ``(frames, ny, nx)`` pupil maps or ``(frames, m)`` vectors of any real numeric dtype.
Big files are streamed: ``.npy`` through a memory map, FITS through astropy's memory map, HDF5
through h5py slicing, so memory stays at one block whatever the file size. ``.npz`` members are
read whole (zip members cannot be mapped).

Spec syntax: ``file.npy``, ``file.npz`` (its only array) or ``file.npz:name``, ``file.fits`` (the
first HDU with a 2-D or 3-D array) or ``file.fits:EXT`` (HDU index or name), ``file.h5`` (its only
dataset) or ``file.h5:/group/dataset``.
"""

from __future__ import annotations

import hashlib
import os
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError

NPY_SUFFIXES = (".npy",)
NPZ_SUFFIXES = (".npz",)
FITS_SUFFIXES = (".fits", ".fit", ".fts", ".fits.gz", ".fit.gz")
HDF5_SUFFIXES = (".h5", ".hdf5", ".hdf", ".he5")
ARRAY_SUFFIXES = NPY_SUFFIXES + NPZ_SUFFIXES + FITS_SUFFIXES + HDF5_SUFFIXES


def _suffix(path: str | os.PathLike[str]) -> str:
    name = os.path.basename(os.fspath(path)).lower()
    for s in sorted(ARRAY_SUFFIXES, key=len, reverse=True):
        if name.endswith(s):
            return s
    return Path(name).suffix


def split_spec(spec: str | os.PathLike[str]) -> tuple[Path, str | None]:
    """``"file.h5:/a/b"`` -> (Path("file.h5"), "/a/b"); a plain path -> (path, None)."""
    text = os.fspath(spec)
    if os.path.exists(text):
        return Path(text), None
    head, sep, tail = text.rpartition(":")
    if sep and head and _suffix(head) in ARRAY_SUFFIXES:
        return Path(head), tail or None
    return Path(text), None


def is_array_spec(spec: str | os.PathLike[str]) -> bool:
    """Whether ``spec`` names a file this module reads (by its suffix)."""
    path, _ = split_spec(spec)
    return _suffix(path) in ARRAY_SUFFIXES


def file_sha256(path: str | os.PathLike[str], chunk: int = 8 << 20) -> str:
    """SHA-256 of a file, read in pieces."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            while piece := fh.read(chunk):
                h.update(piece)
    except OSError as exc:
        raise TTError(f"cannot read {path}: {exc.strerror or exc}") from None
    return h.hexdigest()


@dataclass
class ArraySource:
    """An opened array file: shape ``(frames, ny, nx)`` (kind ``"image"``) or ``(frames, m)``
    (kind ``"vector"``), read in blocks by :meth:`blocks`."""

    path: Path
    member: str | None
    array: Any  # np.ndarray / np.memmap / h5py.Dataset / FITS data (sliceable)
    shape: tuple[int, ...]
    dtype: np.dtype
    attrs: dict[str, Any] = field(default_factory=dict)
    _closer: Any = None
    scale: tuple[float, float, int | None] | None = None
    """FITS ``(BSCALE, BZERO, BLANK)`` for integer cubes stored scaled (e.g. uint16 as int16 +
    32768): ``array`` holds the raw integers and :meth:`physical` applies the scaling."""

    @property
    def kind(self) -> str:
        return "image" if len(self.shape) == 3 else "vector"

    @property
    def n_frames(self) -> int:
        return int(self.shape[0])

    @property
    def frame_shape(self) -> tuple[int, ...]:
        return tuple(int(s) for s in self.shape[1:])

    @property
    def label(self) -> str:
        return f"{self.path}:{self.member}" if self.member else str(self.path)

    def physical(self, raw: np.ndarray) -> np.ndarray:
        """Raw values read from ``array`` as the values they stand for (FITS scaling applied;
        BLANK becomes NaN)."""
        if self.scale is None:
            return raw
        bscale, bzero, blank = self.scale
        out = raw.astype(np.float64)
        if blank is not None:
            out[raw == blank] = np.nan
        if bscale != 1.0:
            out *= bscale
        if bzero != 0.0:
            out += bzero
        return out

    def blocks(self, block: int = 4096) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(first frame, float32 block)``; TTError at the first frame holding NaN/inf."""
        for a in range(0, self.n_frames, block):
            try:
                raw = self.physical(np.asarray(self.array[a:a + block]))
            except (OSError, ValueError) as exc:
                raise TTError(f"cannot read frames {a}-{a + block - 1} of {self.label}: "
                              f"{exc}") from None
            with np.errstate(over="ignore", invalid="ignore"):  # overflow is reported below
                out = raw.astype(np.float32)  # cast (and byte-swap big-endian FITS) in one go
            bad = ~np.isfinite(out.reshape(out.shape[0], -1)).all(axis=1)
            if bad.any():
                j = int(np.flatnonzero(bad)[0])
                row = out[j]
                what = "NaN" if np.isnan(row).any() else "inf"
                if np.isfinite(raw[j]).all():  # finite in the file, too large for float32
                    what = "a value too large for float32"
                raise TTError(f"{self.label}: frame {a + j} contains {what}; replace it (e.g. "
                              "zeros outside the pupil) or cut the array before that frame")
            yield a, out

    def close(self) -> None:
        if self._closer is not None:
            self._closer()
            self._closer = None

    def __enter__(self) -> ArraySource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _check(src: ArraySource) -> ArraySource:
    if src.dtype.kind not in "iuf":
        src.close()
        raise TTError(f"{src.label} holds {src.dtype} values; give real numbers (float or int)")
    if len(src.shape) not in (2, 3):
        src.close()
        raise TTError(f"{src.label} has shape {tuple(src.shape)} (rank {len(src.shape)}); "
                      "expected (frames, ny, nx) pupil maps or (frames, m) vectors")
    if any(s < 1 for s in src.shape):
        src.close()
        raise TTError(f"{src.label} has shape {tuple(src.shape)}: no frames to ingest")
    return src


def open_array(spec: str | os.PathLike[str]) -> ArraySource:
    """Open an array file for streaming (see the module docstring for the spec syntax)."""
    path, member = split_spec(spec)
    if not path.exists():
        raise TTError(f"{path} does not exist")
    if path.is_dir():
        raise TTError(f"{path} is a folder; give an array file (.npy, .npz, .fits, .h5)")
    if not os.access(path, os.R_OK):
        raise TTError(f"cannot read {path}: permission denied")
    suffix = _suffix(path)
    if suffix in NPY_SUFFIXES:
        return _check(_open_npy(path, member))
    if suffix in NPZ_SUFFIXES:
        return _check(_open_npz(path, member))
    if suffix in FITS_SUFFIXES:
        return _check(_open_fits(path, member))
    if suffix in HDF5_SUFFIXES:
        return _check(_open_hdf5(path, member))
    raise TTError(f"{path}: unknown array format {suffix or '(no suffix)'}; use .npy, .npz, "
                  ".fits or .h5")


def _check_magic(path: Path, magic: bytes, what: str) -> None:
    # numpy reads a file of the wrong kind as a pickle and then talks about pickles; say what it is
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(magic))
    except OSError as exc:
        raise TTError(f"cannot read {path}: {exc.strerror or exc}") from None
    if head != magic:
        raise TTError(f"cannot read {path} as {what}: it does not start like one (not a {what} "
                      "file, or damaged)")


def _open_npy(path: Path, member: str | None) -> ArraySource:
    if member:
        raise TTError(f"{path}: a .npy file holds one array; drop ':{member}'")
    _check_magic(path, b"\x93NUMPY", ".npy")
    try:
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise TTError(f"cannot read {path} as .npy: {exc}") from None
    return ArraySource(path, None, arr, tuple(arr.shape), arr.dtype)


def _open_npz(path: Path, member: str | None) -> ArraySource:
    import zipfile

    _check_magic(path, b"PK", ".npz")
    try:
        npz = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise TTError(f"cannot read {path} as .npz: {exc}") from None
    names = list(npz.files)
    if member is None:
        if len(names) != 1:
            npz.close()
            raise TTError(f"{path} holds {len(names)} arrays ({', '.join(names) or 'none'}); "
                          f"name one as {path}:NAME")
        member = names[0]
    if member not in names:
        npz.close()
        raise TTError(f"{path} has no array {member!r} (it has: {', '.join(names)})")
    try:
        arr = npz[member]
    except (ValueError, OSError, zipfile.BadZipFile) as exc:
        npz.close()
        raise TTError(f"cannot read {member!r} from {path}: {exc}") from None
    npz.close()
    return ArraySource(path, member if len(names) > 1 else None, arr, tuple(arr.shape),
                       arr.dtype)


def _open_fits(path: Path, member: str | None) -> ArraySource:
    from astropy.io import fits

    # astropy warns (on stderr) about a truncated file and then fails on the data; catch both
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            # raw integers through the memory map (astropy will not map scaled data): the
            # BSCALE / BZERO / BLANK scaling is applied per block by ArraySource.physical
            hdul = fits.open(path, memmap=True, do_not_scale_image_data=True)
        except (OSError, ValueError, TypeError) as exc:
            raise TTError(f"cannot read {path} as FITS: {exc}") from None
        try:
            return _fits_source(path, member, hdul)
        except (OSError, ValueError, TypeError) as exc:  # (_fits_source closed the file)
            trunc = any("truncated" in str(w.message) for w in caught)
            raise TTError(f"cannot read {path} as FITS: "
                          f"{'the file is truncated' if trunc else exc}") from None


def _fits_source(path: Path, member: str | None, hdul: Any) -> ArraySource:
    try:
        if member is not None:
            key: Any = int(member) if member.lstrip("-").isdigit() else member
            try:
                hdu = hdul[key]
            except (KeyError, IndexError):
                raise TTError(f"{path} has no HDU {member!r} ({len(hdul)} HDUs)") from None
        else:
            hdu = next((h for h in hdul if getattr(h, "is_image", False)
                        and h.header.get("NAXIS", 0) in (2, 3)), None)
            if hdu is None:
                raise TTError(f"{path} has no 2-D or 3-D image HDU; give (frames, ny, nx) "
                              "maps or (frames, m) vectors")
        if not getattr(hdu, "is_image", False):
            raise TTError(f"HDU {member!r} of {path} is a table, not an image array")
        data = hdu.data
        if data is None:
            raise TTError(f"HDU {member!r} of {path} holds no data")
        header = dict(hdu.header)
    except BaseException:
        hdul.close()
        raise
    attrs = {k: header[k] for k in ("RATE_HZ", "BUNIT") if k in header}
    dtype = data.dtype.newbyteorder("=")
    scale = None
    bscale, bzero = float(header.get("BSCALE", 1.0)), float(header.get("BZERO", 0.0))
    blank = header.get("BLANK") if dtype.kind in "iu" else None
    if (bscale, bzero) != (1.0, 0.0) or blank is not None:
        scale = (bscale, bzero, None if blank is None else int(blank))
        # the unsigned-integer convention (BZERO = 2^(bits-1), BSCALE = 1) is an exact integer
        unsigned = (dtype.kind == "i" and bscale == 1.0 and blank is None
                    and bzero == 2.0 ** (8 * dtype.itemsize - 1))
        dtype = np.dtype(f"u{dtype.itemsize}") if unsigned else np.dtype(np.float64)
    return ArraySource(path, member, data, tuple(data.shape), dtype, attrs, hdul.close, scale)


def _open_hdf5(path: Path, member: str | None) -> ArraySource:
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise TTError(f"cannot read {path} as HDF5: {exc}") from None
    try:
        if member is None:
            found: list[str] = []
            f.visititems(lambda n, o: found.append(n) if isinstance(o, h5py.Dataset) else None)
            if len(found) != 1:
                raise TTError(f"{path} holds {len(found)} datasets "
                              f"({', '.join('/' + n for n in found[:10]) or 'none'}); name one "
                              f"as {path}:/PATH")
            member = "/" + found[0]
        obj = f.get(member)
        if not isinstance(obj, h5py.Dataset):
            raise TTError(f"{path} has no dataset {member!r}")
        attrs = {k: obj.attrs[k] for k in ("rate_hz", "units") if k in obj.attrs}
    except BaseException:
        f.close()
        raise
    return ArraySource(path, member, obj, tuple(obj.shape), obj.dtype, attrs, f.close)


def load_mask(spec: str | os.PathLike[str]) -> np.ndarray:
    """A pupil mask from an array file: 2-D, boolean or 0/1 values."""
    with open_mask_source(spec) as src:
        arr = src.physical(np.asarray(src.array[...]))
    if arr.ndim != 2:
        raise TTError(f"mask {spec} has shape {arr.shape}; give a 2-D (ny, nx) array")
    if arr.dtype != bool:
        if not np.isin(arr, (0, 1)).all():
            raise TTError(f"mask {spec} holds values other than 0 and 1; give a boolean array")
        arr = arr.astype(bool)
    if not arr.any():
        raise TTError(f"mask {spec} selects no pixel")
    return arr


def open_mask_source(spec: str | os.PathLike[str]) -> ArraySource:
    """Like :func:`open_array` without the rank check (masks are 2-D)."""
    path, member = split_spec(spec)
    if not path.exists():
        raise TTError(f"mask {path} does not exist")
    suffix = _suffix(path)
    opener = {**dict.fromkeys(NPY_SUFFIXES, _open_npy), **dict.fromkeys(NPZ_SUFFIXES, _open_npz),
              **dict.fromkeys(FITS_SUFFIXES, _open_fits),
              **dict.fromkeys(HDF5_SUFFIXES, _open_hdf5)}.get(suffix)
    if opener is None:
        raise TTError(f"mask {path}: unknown format {suffix or '(no suffix)'}; use .npy, .npz, "
                      ".fits or .h5")
    return opener(path, member)


def _to_nm(data: np.ndarray, scale: float, first: int, label: str, given: str) -> np.ndarray:
    """float32 frames times ``scale`` (in float64, one rounding); TTError if one overflows."""
    out = (data * np.float64(scale)).astype(np.float32)
    bad = ~np.isfinite(out.reshape(out.shape[0], -1)).all(axis=1)
    if bad.any():
        raise TTError(f"{label}: frame {first + int(np.flatnonzero(bad)[0])} in {given} is too "
                      "large for float32 once converted to nm; check --units")
    return out


def ingest_array(spec: str | os.PathLike[str], writer: Any, *, rate_hz: float | None,
                 units: str | None = None, mask: str | os.PathLike[str] | np.ndarray | None = None,
                 topic: str | None = None, progress: Any = None, block: int = 4096,
                 wavelength_nm: float | None = None) -> dict[str, str]:
    """Stream an array file into an open ``LogWriter``.

    Maps go to ``/wfs/phase`` (``foxglove.RawImage``), vectors to ``/pol/commands`` unless
    ``topic`` says otherwise. Frames are numbered from 0 with ``log_time = frame / rate``.
    The pupil mask (given, or the pixels that are non-zero in any frame) is attached as
    ``pupil_mask.npy``. Returns the ``telemetry_tools`` metadata record written.

    ``units`` (else the file's ``units`` / ``BUNIT``, else nm): a length or ``rad@λ`` (or rad with
    ``wavelength_nm``) is converted to nm here and the metadata records what it was
    (``units_converted_from``, ``units_scale_to_nm``); other units (counts, adu, V, or a unit
    the file names that tt does not know) are kept and label every output.
    """
    from telemetry_tools import __version__
    from telemetry_tools.log.schemas import schema_version
    from telemetry_tools.quantities import check_rate_hz, parse_rate_hz, parse_units

    src = open_array(spec)
    with src:
        if rate_hz is None:
            key = "rate_hz" if "rate_hz" in src.attrs else "RATE_HZ"
            if key not in src.attrs:
                raise TTError(f"{src.label} does not record its frame rate; give --rate HZ")
            # h5py and FITS headers may hold it as text ("1000"): parse, refuse anything else
            rate_hz = check_rate_hz(parse_rate_hz(src.attrs[key], f"{key} of {src.label}"),
                                    f"{key} of {src.label}", src.n_frames)
        else:
            rate_hz = check_rate_hz(rate_hz, "--rate", src.n_frames)
        if units is None:  # the file's own unit (a unit tt does not know stays a label)
            found = src.attrs.get("units", src.attrs.get("BUNIT"))
            if isinstance(found, bytes):
                found = found.decode("utf-8", "replace")
            unit = parse_units(str(found).strip() if found is not None and str(found).strip()
                               else "nm", wavelength_nm, strict=False)
        else:
            unit = parse_units(units, wavelength_nm)
        units = unit.label
        mask_arr = None
        if mask is not None and src.kind != "image":
            # vectors have no pupil grid to mask (a DM's pupil comes with its influence
            # functions); accepting the mask would leave it unused
            raise TTError(f"--mask applies to pupil maps; {src.label} holds (frames, "
                          f"{src.frame_shape[0]}) vectors, which have no pupil grid: drop --mask")
        if mask is not None:
            mask_arr = mask if isinstance(mask, np.ndarray) else load_mask(mask)
            if src.kind == "image" and mask_arr.shape != src.frame_shape:
                raise TTError(f"mask has shape {mask_arr.shape} but the maps are "
                              f"{src.frame_shape}; give a mask of the maps' shape")
        topic = topic or ("/wfs/phase" if src.kind == "image" else "/pol/commands")
        sha = file_sha256(src.path)
        fs = src.frame_shape
        meta = {
            "schema_version": schema_version(), "rate_hz": repr(rate_hz), "units": units,
            "wavelength_nm": "500.0" if unit.wavelength_nm is None else repr(unit.wavelength_nm),
            "diameter_m": "", "lag_frames": "",
            "n_pix": str(fs[0]) if src.kind == "image" and fs[0] == fs[1] else "",
            "obstruction": "", "source": "array", "scenario_toml": "", "seed": "",
            "source_file": src.path.name + (f":{src.member}" if src.member else ""),
            "source_sha256": sha,
            "created_by": f"telemetry_tools {__version__}", "frames": str(src.n_frames),
            "source_dtype": str(src.dtype), "source_shape": ",".join(map(str, src.shape)),
        }
        if unit.converted:
            meta["units_converted_from"] = f"{unit.given} ({unit.description})"
            meta["units_scale_to_nm"] = repr(unit.to_nm)
        writer.add_metadata("telemetry_tools", meta)
        if src.kind == "image":
            writer.add_image_channel(topic, fs[0], fs[1], units=units,
                                     frames_expected=src.n_frames)
        else:
            writer.add_vector_channel(topic, fs[0], units=units, frames_expected=src.n_frames)
        if mask_arr is not None:
            writer.add_array_attachment("pupil_mask.npy", mask_arr.astype(bool))
        nonzero = np.zeros(fs, bool) if src.kind == "image" and mask_arr is None else None
        dt = 1e9 / rate_hz
        scale = unit.to_nm if unit.converted else None
        for a, data in src.blocks(block):
            if scale is not None:
                data = _to_nm(data, scale, a, src.label, unit.given)
            frames = np.arange(a, a + data.shape[0], dtype=np.int64)
            writer.write(topic, frames, np.round(frames * dt).astype(np.int64), data)
            if nonzero is not None:
                nonzero |= (data != 0).any(axis=0)
            if progress is not None:
                progress.update(data.shape[0])
        if nonzero is not None:
            # no mask given: the pupil is where the maps are ever non-zero
            writer.add_array_attachment("pupil_mask.npy", nonzero if nonzero.any() else
                                        np.ones(fs, bool))
    return meta
