"""``tt ingest``: turn a scenario, a bench run, an AOT file or an array file into an MCAP log."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from telemetry_tools.cli import HelpFormatter, add_common, progress_bar


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "ingest", help="simulate or import telemetry into an MCAP log",
        description="Write an MCAP telemetry log. SOURCE is a scenario TOML (simulated frozen "
        "flow, or type = \"bench\" for the closed-loop bench emulator), an ESO AOT FITS file, or "
        "an array file: .npy, .npz[:NAME], FITS cube[:HDU], HDF5 FILE.h5:/DATASET, shaped "
        "(frames, ny, nx) pupil maps (OPD) or (frames, m) vectors. Without SOURCE the default "
        "scenario shipped with the package (D/r0 = 100, one 10 m/s layer, 24 px, 1 kHz, lag 2, "
        "70 000 frames) is simulated. The log appears under OUT only when complete.",
        formatter_class=HelpFormatter)
    p.add_argument("source", nargs="?", default=None,
                   help="scenario .toml, AOT .fits or array file (default: the shipped default "
                   "scenario)")
    p.add_argument("-o", "--output", default="telemetry.mcap", help="MCAP log to write")
    p.add_argument("--rate", type=float, default=None,
                   help="array files: frame rate in Hz (frames per second)")
    p.add_argument("--units", default=None,
                   help="array files: units of the values (default: the file's, else nm of "
                   "OPD). nm, um (µm), mm, m and rad@WAVELENGTH (e.g. rad@1650nm) are converted "
                   "to nm; counts, adu and V are kept and label every output")
    p.add_argument("--wavelength", type=float, default=None, metavar="NM",
                   help="array files: wavelength in nm of values given in rad (--units rad)")
    p.add_argument("--mask", default=None,
                   help="array files: pupil mask (ny, nx) as .npy/.npz/.fits/.h5:PATH (default: "
                   "the pixels that are non-zero in some frame)")
    p.add_argument("--topic", default=None,
                   help="array files: channel to write (default /wfs/phase for maps, "
                   "/pol/commands for vectors)")
    p.add_argument("--compression", choices=["zstd", "lz4", "none"], default="zstd",
                   help="chunk compression")
    add_common(p, json_flag=True, force=True)
    p.set_defaults(run=run)


def _source_kind(source: Path) -> str:
    from telemetry_tools.errors import TTError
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


def _scenario_type(path: Path) -> str:
    from telemetry_tools.scenarios.loading import scenario_type

    return scenario_type(path)


def _ingest_scenario(path: Path, writer: Any, quiet: bool, out: Path,
                     compression: str) -> dict[str, str]:
    """Simulate a frozen-flow scenario into ``writer``; returns the metadata written."""
    import hashlib

    import numpy as np

    from telemetry_tools._version import __version__
    from telemetry_tools.log.schemas import schema_version
    from telemetry_tools.optics import pupil
    from telemetry_tools.progress import Progress
    from telemetry_tools.scenarios.frozen_flow import (
        block_frames,
        check_disk,
        load_scenario,
        scenario_metadata,
    )
    from telemetry_tools.sim import frozen_flow as sim_frozen_flow

    text = path.read_text(encoding="utf-8")
    sc = load_scenario(path)  # (refuses a scenario that cannot fit in memory)
    check_disk(sc, out.parent if str(out.parent) else ".", compression)
    meta = {str(k): str(v) for k, v in scenario_metadata(sc).items()}
    n_pix, rate, frames = int(sc.n_pix), float(sc.rate), int(sc.frames)
    meta.setdefault("schema_version", schema_version())
    meta.setdefault("units", "nm")
    meta.update({
        "source": "simulate", "scenario_toml": text, "seed": str(sc.seed),
        "source_file": path.name,
        "source_sha256": hashlib.sha256(text.encode("utf-8")).hexdigest(),
        "created_by": f"telemetry_tools {__version__}",
    })
    writer.add_metadata("telemetry_tools", meta)
    writer.add_image_channel("/wfs/phase", n_pix, n_pix, units=meta["units"],
                             frames_expected=frames)
    writer.add_array_attachment("pupil_mask.npy", pupil.circular_mask(n_pix, sc.obstruction))
    dt = 1e9 / rate
    done = 0
    with Progress(frames, f"simulate {path.name}", quiet=quiet) as bar:
        for block in sim_frozen_flow.simulate(sc, block=block_frames(n_pix)):
            k = block.shape[0]
            fr = np.arange(done, done + k, dtype=np.int64)
            writer.write("/wfs/phase", fr, np.round(fr * dt).astype(np.int64), block)
            done += k
            bar.update(k)
    return meta


def run(args: argparse.Namespace) -> int:
    from telemetry_tools.errors import TTError
    from telemetry_tools.fileio import check_output
    from telemetry_tools.log.writer import write_log
    from telemetry_tools.progress import Progress
    from telemetry_tools.quantities import check_rate_hz, parse_units

    t0 = time.perf_counter()
    if args.rate is not None:
        check_rate_hz(args.rate, "--rate")
    if args.units is not None:  # before any work (--wavelength alone: the file's unit is rad)
        parse_units(args.units, args.wavelength)
    out = check_output(args.output, args.force)  # fail before the work, not after it
    if args.source is None:
        from telemetry_tools.scenarios.frozen_flow import (
            default_scenario_path,
        )

        source = Path(default_scenario_path())
        kind = "scenario"
    else:
        source = Path(args.source)
        kind = _source_kind(source)
    array_opts = [o for o in ("rate", "units", "wavelength", "mask", "topic")
                  if getattr(args, o) is not None]
    if kind != "array" and array_opts:
        raise TTError(f"--{array_opts[0]} applies to array files only; a {kind} source records "
                      "its own")
    check_output(out, args.force, inputs=(source,))  # (the default scenario is an input too)

    with write_log(out, args.force, compression=args.compression) as writer:
        if kind == "scenario":
            stype = _scenario_type(source)
            if stype == "bench":
                from telemetry_tools.importers import bench

                meta = bench.ingest_bench(source, writer, progress_bar(args))
            else:
                meta = _ingest_scenario(source, writer, args.quiet, out, args.compression)
        elif kind == "aot":
            from telemetry_tools.importers.aot import ingest_aot

            note = None if args.quiet else (
                lambda line: print(f"tt ingest: note: {line}", file=sys.stderr))
            meta = ingest_aot(source, writer, progress_bar(args), note=note)
        else:
            from telemetry_tools.importers.arrays import ingest_array
            from telemetry_tools.io.arrays import open_array

            with open_array(source) as src:
                total = src.n_frames
            with Progress(total, f"import {source.name}", quiet=args.quiet) as bar:
                meta = ingest_array(source, writer, rate_hz=args.rate, units=args.units,
                                    mask=args.mask, topic=args.topic, progress=bar,
                                    wavelength_nm=args.wavelength)
        counts = writer.frames_written
    size = out.stat().st_size
    seconds = time.perf_counter() - t0
    report = {
        "output": str(out), "bytes": size, "compression": args.compression,
        "seconds": round(seconds, 3), "source": (meta or {}).get("source", kind),
        "source_file": (meta or {}).get("source_file", str(source)),
        "frames": counts, "rate_hz": (meta or {}).get("rate_hz", ""),
    }
    if args.json:
        print(json.dumps(report))
    else:
        chans = ", ".join(f"{n:,} frames of {t}" for t, n in counts.items())
        print(f"wrote {out}: {chans}; {size / 1e6:.1f} MB ({args.compression}) in "
              f"{seconds:.1f} s", file=sys.stdout)
    return 0
