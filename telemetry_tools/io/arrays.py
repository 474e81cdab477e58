"""Array files: npy, npz, FITS cubes and HDF5 datasets, checked and described."""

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
