"""``tt ingest``: turn a scenario, a bench run, an AOT file or an array file into an MCAP log."""

from __future__ import annotations

import argparse
import json
import sys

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


def run(args: argparse.Namespace) -> int:
    from telemetry_tools.api import ingest

    report = ingest(args.source, args.output, force=args.force, compression=args.compression,
                    rate=args.rate, units=args.units, wavelength_nm=args.wavelength,
                    mask=args.mask, topic=args.topic, progress=progress_bar(args),
                    note=None if args.quiet else (
                        lambda line: print(f"tt ingest: note: {line}", file=sys.stderr)))
    if args.json:
        print(json.dumps(report))
    else:
        chans = ", ".join(f"{n:,} frames of {t}" for t, n in report["frames"].items())
        print(f"wrote {report['output']}: {chans}; {report['bytes'] / 1e6:.1f} MB "
              f"({args.compression}) in {report['seconds']:.1f} s", file=sys.stdout)
    return 0
