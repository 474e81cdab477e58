"""The ``tt`` command line: parse, call the library, print.

Each command lives in its own module with ``add_parser(subparsers)`` and ``run(args) -> int``.
Command modules import heavy libraries inside ``run`` so that ``tt --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from telemetry_tools import __version__
from telemetry_tools.errors import TTError

COMMANDS = ["ingest", "info", "recover", "replay", "grid", "anneal", "export", "sweep", "tune"]


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with one sub-parser per command module that exists."""
    parser = argparse.ArgumentParser(
        prog="tt",
        description="telemetry_tools: replay AO telemetry through predictive (EOF) filters "
        "and find the hyper-parameters that suit it.",
    )
    parser.add_argument("--version", action="version", version=f"tt {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"telemetry_tools.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"telemetry_tools.cli.{name}":
                continue
            raise
        module.add_parser(sub)
    return parser


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Show defaults, except where the help already says it or there is none to show."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default is None or action.default is False or "default" in text:
            return text
        return super()._get_help_string(action)


def add_common(p: argparse.ArgumentParser, json_flag: bool = True, force: bool = False) -> None:
    """Options every command shares."""
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar on stderr")
    if json_flag:
        p.add_argument("--json", action="store_true",
                       help="print one JSON object on stdout instead of a table")
    if force:
        p.add_argument("--force", action="store_true", help="overwrite existing outputs")


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``tt``; returns the exit code (0 ok, 1 user error, 2 usage)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    try:
        return int(args.run(args) or 0)
    except TTError as exc:
        print(f"tt {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"tt {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
