"""``tt export``: write a log's closed-loop streams back as an ESO AOT FITS file (with aotpy)."""

from __future__ import annotations

import argparse
import json
import time

from telemetry_tools.cli import HelpFormatter, add_common, progress_bar


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export", help="write a closed-loop log as an ESO AOT FITS file",
        description="Write the WFS slopes (/wfs/slopes) and DM commands (/dm/commands) of a log, "
        "with its frame numbers, time stamps (when the log has Unix times, e.g. from an AOT "
        "file), frame rate, loop delay, control / interaction matrices, influence functions, "
        "masks and atmospheric parameters, as one SCAO control loop in the ESO AO telemetry "
        "standard (AOT FITS, written by aotpy). Values and units are copied as they are. The "
        "file appears under OUT only when complete.",
        formatter_class=HelpFormatter)
    p.add_argument("log", help="MCAP log with /wfs/slopes and /dm/commands")
    p.add_argument("-o", "--output", required=True, help="AOT FITS file to write")
    add_common(p, json_flag=True, force=True)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from telemetry_tools.io.aot_write import export_aot

    t0 = time.perf_counter()
    report = export_aot(args.log, args.output, force=args.force, progress=progress_bar(args))
    report["seconds"] = round(time.perf_counter() - t0, 3)
    if args.json:
        print(json.dumps(report))
    else:
        frames = ", ".join(f"{n:,} frames of {t}" for t, n in report["frames"].items())
        extra = f"; {', '.join(report['matrices'])}" if report["matrices"] else ""
        print(f"wrote {report['output']}: {frames} ({report['n_slopes']} slopes, "
              f"{report['n_actuators']} actuators at {report['rate_hz']:g} Hz{extra}); "
              f"{report['bytes'] / 1e6:.1f} MB in {report['seconds']:.1f} s")
    return 0
