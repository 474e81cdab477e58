"""``ingest``: a source (scenario, AOT FITS, array file) into an MCAP log."""

from __future__ import annotations

from typing import Any

from telemetry_tools.api._inputs import PathLike


def ingest(source: PathLike | None = None, out: PathLike = "telemetry.mcap", *,
           force: bool = False, compression: str = "zstd", rate: float | None = None,
           units: str | None = None, wavelength_nm: float | None = None,
           mask: PathLike | None = None, topic: str | None = None,
           progress: Any = None, note: Any = None) -> dict[str, Any]:
    """Turn a source into an MCAP log: a scenario TOML (frozen flow or bench), an ESO AOT FITS
    file or an array file (``rate``, ``units``, ``wavelength_nm``, ``mask``, ``topic`` for
    arrays only). ``source=None`` simulates the shipped default scenario. Returns the report
    ``tt ingest --json`` prints (output, bytes, frames per channel, source, rate). Never
    overwrites ``out`` unless ``force``; the log appears only when complete. ``note``: a
    callable ``f(line)`` for what an importer assumed (AOT files)."""
    from telemetry_tools.importers.dispatch import ingest_source

    return ingest_source(source, out, force=force, compression=compression, rate=rate,
                         units=units, wavelength_nm=wavelength_nm, mask=mask, topic=topic,
                         progress=progress, note=note)
