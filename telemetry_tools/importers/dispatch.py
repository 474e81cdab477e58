"""One entry for every source: tell what a path is, and turn it into an MCAP log."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from telemetry_tools.errors import TTError

ARRAY_OPTIONS = ("rate", "units", "wavelength_nm", "mask", "topic")


def source_kind(source: Path) -> str:
    """``scenario``, ``aot`` or ``array``; a one-line error for anything else."""
    from telemetry_tools.io.arrays import FITS_SUFFIXES, is_array_spec, split_spec

    path, _member = split_spec(source)
    name = path.name.lower()
    if name.endswith(".toml"):
        if path.is_dir():
            raise TTError(f"{path} is a directory, not a scenario file; give a scenario .toml")
        if not path.exists():
            raise TTError(f"scenario {path} does not exist")
        return "scenario"
    if any(name.endswith(s) for s in FITS_SUFFIXES) and _member is None and path.exists():
        from telemetry_tools.io.aot_read import is_aot

        if is_aot(path):
            return "aot"
        return "array"
    if is_array_spec(source):
        return "array"
    if path.is_dir():
        raise TTError(f"{path} is a folder; give a scenario .toml, an AOT .fits or an array file")
    raise TTError(f"cannot tell what {source} is: give a scenario .toml, an AOT .fits or an "
                  "array file (.npy, .npz, .fits, .h5)")


def ingest_source(source: str | os.PathLike[str] | None, out: str | os.PathLike[str], *,
                  force: bool = False, compression: str = "zstd", rate: float | None = None,
                  units: str | None = None, wavelength_nm: float | None = None,
                  mask: str | os.PathLike[str] | None = None, topic: str | None = None,
                  progress: Any = None,
                  note: Any = None) -> dict[str, Any]:
    """Write the log ``out`` from ``source`` (None: the shipped default scenario); returns the
    report ``tt ingest --json`` prints. ``out`` is never overwritten unless ``force``, and
    appears only when complete. ``progress``: None, a callable ``f(k)`` or a Reporter;
    ``note``: a callable for lines an importer has to say (AOT: what it assumed)."""
    from telemetry_tools.fileio import check_output
    from telemetry_tools.log.writer import write_log
    from telemetry_tools.quantities import check_rate_hz, parse_units

    t0 = time.perf_counter()
    if compression not in ("zstd", "lz4", "none"):
        raise TTError(f"compression must be zstd, lz4 or none (got {compression!r})",
                      params=("compression",))
    if rate is not None:
        try:
            check_rate_hz(rate, "rate")
        except TTError as exc:
            raise TTError(str(exc), params=("rate",)) from None
    if units is not None:  # before any work (wavelength alone: the file's unit is rad)
        parse_units(units, wavelength_nm)
    out = check_output(out, force)  # fail before the work, not after it
    if source is None:
        from telemetry_tools.scenarios.frozen_flow import default_scenario_path

        src = Path(default_scenario_path())
        kind = "scenario"
    else:
        src = Path(source)
        kind = source_kind(src)
    given = {"rate": rate, "units": units, "wavelength_nm": wavelength_nm, "mask": mask,
             "topic": topic}
    array_opts = [o for o in ARRAY_OPTIONS if given[o] is not None]
    if kind != "array" and array_opts:
        raise TTError(f"{array_opts[0]} applies to array files only; a {kind} source records "
                      "its own", params=(array_opts[0],))
    check_output(out, force, inputs=(src,))  # (the default scenario is an input too)

    with write_log(out, force, compression=compression) as writer:
        if kind == "scenario":
            from telemetry_tools.scenarios.loading import scenario_type

            if scenario_type(src) == "bench":
                from telemetry_tools.importers import bench

                meta = bench.ingest_bench(src, writer, progress)
            else:
                from telemetry_tools.importers.scenario import ingest_scenario

                meta = ingest_scenario(src, writer, progress, out, compression)
        elif kind == "aot":
            from telemetry_tools.importers.aot import ingest_aot

            meta = ingest_aot(src, writer, progress, note=note)
        else:
            from telemetry_tools.importers.arrays import ingest_array
            from telemetry_tools.io.arrays import open_array
            from telemetry_tools.progress import track

            with open_array(src) as arr:
                total = arr.n_frames
            with track(progress, total, f"import {src.name}") as bar:
                meta = ingest_array(src, writer, rate_hz=rate, units=units, mask=mask,
                                    topic=topic, progress=bar.update,
                                    wavelength_nm=wavelength_nm)
        counts = writer.frames_written
    size = out.stat().st_size
    seconds = time.perf_counter() - t0
    return {
        "output": str(out), "bytes": size, "compression": compression,
        "seconds": round(seconds, 3), "source": (meta or {}).get("source", kind),
        "source_file": (meta or {}).get("source_file", str(src)),
        "frames": counts, "rate_hz": (meta or {}).get("rate_hz", ""),
    }
