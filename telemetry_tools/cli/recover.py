"""``tt recover``: copy every intact chunk of a damaged log into a new log, say what was lost."""

from __future__ import annotations

import argparse
import json
import sys

from telemetry_tools.cli import HelpFormatter, add_common, progress_bar


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "recover", help="rescue the intact chunks of a damaged MCAP log",
        description="Walk a damaged (truncated, corrupted) log from its start, keep every chunk "
        "that decompresses and passes its CRC, with the schemas, channels, metadata and "
        "attachments, and write them into a new, complete log. Prints what was lost: chunks, "
        "byte ranges and missing frame ranges per channel.",
        formatter_class=HelpFormatter)
    p.add_argument("log", help="damaged MCAP log")
    p.add_argument("-o", "--output", default=None,
                   help="new log (default: LOG with .recovered.mcap)")
    p.add_argument("--compression", choices=["zstd", "lz4", "none"], default=None,
                   help="chunk compression of the new log (default: the source's)")
    add_common(p, json_flag=True, force=True)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from telemetry_tools.errors import TTError
    from telemetry_tools.fileio import atomic_output, check_output
    from telemetry_tools.log.recover import recover

    src = Path(args.log)
    if not src.is_file():
        raise TTError(f"{src} does not exist" if not src.exists() else f"{src} is not a file")
    out = Path(args.output) if args.output else src.with_name(src.stem + ".recovered.mcap")
    check_output(out, args.force, inputs=(src,))
    with atomic_output(out, args.force, write_behind=True) as fh:
        report = recover(src, fh, compression=args.compression, progress=progress_bar(args))
    if args.json:
        d = report.to_dict()
        d["output"] = str(out)
        print(json.dumps(d))
    else:
        print(f"wrote {out}")
        for line in report.lines():
            print(f"  {line}", file=sys.stdout)
    return 0
