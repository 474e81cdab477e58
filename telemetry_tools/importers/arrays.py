"""Array files (npy, npz, FITS cube, HDF5) to log."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.io.arrays import _to_nm, file_sha256, load_mask, open_array
from telemetry_tools.progress import ProgressArg, updater


def ingest_array(spec: str | os.PathLike[str], writer: Any, *, rate_hz: float | None,
                 units: str | None = None, mask: str | os.PathLike[str] | np.ndarray | None = None,
                 topic: str | None = None, progress: ProgressArg = None, block: int = 4096,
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
    from telemetry_tools._version import __version__
    from telemetry_tools.log.schemas import schema_version
    from telemetry_tools.quantities import check_rate_hz, parse_rate_hz, parse_units

    tick = updater(progress)  # the frames written (the caller's bar knows the total)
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
            tick(data.shape[0])
        if nonzero is not None:
            # no mask given: the pupil is where the maps are ever non-zero
            writer.add_array_attachment("pupil_mask.npy", nonzero if nonzero.any() else
                                        np.ones(fs, bool))
    return meta
