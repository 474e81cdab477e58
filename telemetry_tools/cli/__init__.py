"""The ``tt`` command line: parse, call the library, print.

Each command lives in its own module with ``add_parser(subparsers)`` and ``run(args) -> int``.
Command modules import heavy libraries inside ``run`` so that ``tt --help`` stays fast.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
from typing import Any

from telemetry_tools._version import __version__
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
        importlib.import_module(f"telemetry_tools.cli.{name}").add_parser(sub)
    return parser


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Show defaults, except where the help already says it or there is none to show."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default is None or action.default is False or "default" in text:
            return text
        return super()._get_help_string(action)


def progress_bar(args: argparse.Namespace) -> Any:
    """The progress bar of a command (tqdm on stderr; nothing with --quiet or off a terminal,
    unless TT_PROGRESS=1), to pass as ``progress=`` to the library."""
    from telemetry_tools.progress import Bar

    return Bar(quiet=bool(getattr(args, "quiet", False)))


def add_common(p: argparse.ArgumentParser, json_flag: bool = True, force: bool = False) -> None:
    """Options every command shares."""
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar on stderr")
    if json_flag:
        p.add_argument("--json", action="store_true",
                       help="print one JSON object on stdout instead of a table")
    if force:
        p.add_argument("--force", action="store_true", help="overwrite existing outputs")


def add_ci_options(p: argparse.ArgumentParser) -> None:
    """The confidence intervals on medians (circular block bootstrap over evaluation frames)."""
    p.add_argument("--ci-draws", type=int, default=1000, metavar="N",
                   help="bootstrap resamples for the 95 %% confidence interval of every median "
                   "(block length from each series' autocorrelation); 0 for none")
    p.add_argument("--ci-seed", type=int, default=0, metavar="SEED",
                   help="seed of the bootstrap resamples (recorded in the output)")


# Arguments that name files a command reads: no output may be one of them (links included).
INPUT_ARGS = ("log", "source", "grid", "mask")


def input_paths(args: argparse.Namespace) -> list[str]:
    """The files ``args`` names as inputs (``FILE:MEMBER`` specs give ``FILE`` too)."""
    out: list[str] = []
    for name in INPUT_ARGS:
        value = getattr(args, name, None)
        if isinstance(value, str) and value:
            out.append(value)
            head, sep, _member = value.rpartition(":")  # FILE.h5:/DATASET, FILE.npz:NAME
            if sep and head:
                out.append(head)
    return out


# Python argument names (api.py) -> the flags of each command, where they differ from
# ``--name-with-dashes``; an empty flag keeps the name as it is (a positional argument).
FLAGS: dict[str, dict[str, str]] = {
    "*": {"eval_frames": "--eval", "out": "--output", "prefix": "--output", "source": "SOURCE",
          "telemetry": "LOG", "wavelength_nm": "--wavelength"},
    "ingest": {"wavelength_nm": "--wavelength"},
}


def flag_for(name: str, command: str) -> str:
    """The flag of ``command`` that sets the library argument ``name``."""
    table = {**FLAGS["*"], **FLAGS.get(command, {})}
    return table.get(name, "--" + name.replace("_", "-"))


def render_error(exc: TTError, command: str) -> str:
    """The message of a library error with its argument names (``exc.params``) as flags.

    Only whole words outside quotes are replaced: a quoted value the user gave stays as given.
    """
    import re

    text = str(exc)
    names = getattr(exc, "params", ())
    if not names:
        return text
    pattern = re.compile(r"(?<![\w\-.])(" + "|".join(re.escape(n) for n in names)
                         + r")(?![\w\-(])")
    parts = re.split(r"('[^']*')", text)
    for i in range(0, len(parts), 2):  # even parts lie outside quotes
        parts[i] = pattern.sub(lambda m: flag_for(m.group(1), command), parts[i])
    return "".join(parts)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``tt``; returns the exit code (0 ok, 1 user error, 2 usage, 130 Ctrl-C,
    143 SIGTERM). ``argv`` None: the program itself (``sys.argv``), which exits next."""
    from telemetry_tools import fileio

    # Signals first, before the parser imports the command modules (numpy, ...): Ctrl-C or
    # SIGTERM at any moment gives one line, and the outputs' clean-up runs.
    code: int | None = None
    try:
        with fileio.signals_as_exceptions(restore=argv is not None):
            code = _main(argv)
            fileio.command_finished(code)
    except (KeyboardInterrupt, fileio.Terminated) as exc:
        # A signal that surfaces while the handlers are set up or taken down, outside _main's
        # report: escaping here, Python would die of SIGINT (exit -2) after tt's one line (seen
        # in CI). The command's own code when it had one, else the signal's line and code.
        if code is not None:
            return code
        return _report("?", exc)
    return code


def _main(argv: list[str] | None) -> int:
    from telemetry_tools import fileio

    command = "?"
    try:  # (all of it: a signal on any line gives the one-line message)
        raw = sys.argv[1:] if argv is None else argv
        first = next((a for a in raw if not a.startswith("-")), "")
        command = first if first in COMMANDS else "?"  # for messages before the parser is built
        if command in ("ingest", "replay"):
            _idle_blas_threads_sleep()
            _no_numpy_huge_pages()
        if command == "replay":
            _keep_freed_memory()
        parser = build_parser()
        args = parser.parse_args(argv)
        command = getattr(args, "command", None) or "?"
        if not getattr(args, "command", None):
            parser.print_help()
            return 2
        with fileio.protect_inputs(input_paths(args)):
            code = int(args.run(args) or 0)
        fileio.command_finished(code)  # done: a signal from here on exits with this code
        return code
    except SystemExit:  # argparse: usage errors (2), --help, --version
        raise
    except BaseException as exc:
        # Every clean-up has run on the way here; a second signal (or one raised again late)
        # must not cut the report short: it would escape main as an uncaught KeyboardInterrupt
        # and Python would die of SIGINT after printing the message (exit -2, not 130).
        fileio.hold_signals()
        return _report(command, exc)


def _idle_blas_threads_sleep() -> None:
    """Before numpy loads (OpenBLAS reads it only then): its idle threads sleep at once.

    By default an OpenBLAS thread spins for 2^28 cycles (~0.1 s) after each call, holding a
    core; the bench ingest's writer thread (MCAP assembly, CRCs, compression) needs that core
    between the emulator's products (measured on 2 cores: 13.4 -> 10.4 s user time, the same
    log bytes). Its BLAS calls are large, so waking the threads costs nothing that shows. In
    ``tt replay`` the spinning thread held a core between the training's products and through
    the focal stage's own threads (bench log, ``--closed-loop off``, under load 4: 17.1-26.5 s
    user without, 13.9-14.5 s with; the same JSON). A value the user set is kept; other BLAS
    libraries ignore the variable.
    """
    if "numpy" not in sys.modules:
        os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")


def _no_numpy_huge_pages() -> None:
    """Before numpy loads: its large arrays are not marked for transparent huge pages.

    numpy calls ``madvise`` on every array above 4 MB for huge pages. Where the kernel grants
    huge pages only on request (``transparent_hugepage/enabled = madvise``, common), every first
    touch of such an array faults and zeroes 2 MB at once; on the 2-core VM that is what made
    fresh memory cost 5-13 s per GB. Measured there, ``tt replay`` of the bench log, 3 runs
    each, alternating: 14.7-15.3 s wall, 7.7-8.5 s sys, 526-544 MB of huge-page faults with
    them; 9.3-10.4 s wall, 0.9-1.1 s sys, none without; the same JSON. The commands' arrays
    are streamed and rewritten, not walked at random, so small pages cost them nothing that
    showed. A value the user set (``NUMPY_MADVISE_HUGEPAGE``) is kept; a library caller's
    process is left alone.
    """
    if "numpy" not in sys.modules:
        os.environ.setdefault("NUMPY_MADVISE_HUGEPAGE", "0")


def _keep_freed_memory() -> None:
    """glibc: large blocks from the heap, not ``mmap``, and freed memory kept for reuse.

    Each array above 32 MB is otherwise mapped fresh and unmapped when freed, so the next one
    faults new pages in (the kernel zeroes them: 5-13 s per GB on the 2-core VM) although the
    process freed as much a moment before. A replay frees and allocates (E, m), N × N and
    chunk arrays stage after stage; kept, they are rewritten instead (bench log,
    ``--closed-loop off``, measured under load: 2.3-4.3 s sys without, 1.1-1.5 s with; the same
    peak RSS and JSON). The process' memory then does not shrink before it exits, which a
    command does not need (a library caller's process is left alone). Other C libraries: no-op.
    """
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # no mallopt: not glibc
        return
    mallopt(-4, 0)  # M_MMAP_MAX: no block is mapped on its own
    mallopt(-1, 2**31 - 1)  # M_TRIM_THRESHOLD: freed memory stays with the process
    mallopt(-2, 64 << 20)  # M_TOP_PAD: the heap grows 64 MB at a time (fewer brk calls)
    # M_ARENA_MAX: the closed-loop check's thread (and the focal pool's) allocate from the same
    # heap, so they reuse what the training freed; a thread's own arena maps blocks above its
    # 64 MB heaps fresh and gives its pages back.
    mallopt(-8, 1)


def _report(command: str, exc: BaseException) -> int:
    """One line on stderr for ``exc`` and the exit code; re-raise what is a bug."""
    import signal

    from telemetry_tools import fileio

    # After a signal, report the signal whatever it surfaced as (see fileio.signal_received).
    sig = fileio.signal_received()
    if isinstance(exc, fileio.Terminated) or (sig == signal.SIGTERM):
        print(f"tt {command}: terminated (SIGTERM); no partial output was kept",
              file=sys.stderr)
        return 143
    if isinstance(exc, KeyboardInterrupt) or sig is not None:
        print(f"tt {command}: interrupted; no partial output was kept", file=sys.stderr)
        return 130
    if isinstance(exc, TTError):
        print(f"tt {command}: error: {render_error(exc, command)}", file=sys.stderr)
        return 1
    if isinstance(exc, BrokenPipeError):  # `tt info LOG | head`: the reader left; say no more
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    if isinstance(exc, OSError):  # the system refused something (an I/O error, ...): one line
        where = f"{exc.filename}: " if exc.filename else ""
        reason = (os.strerror(exc.errno) if exc.errno
                  else (str(exc).splitlines() or [type(exc).__name__])[0])
        print(f"tt {command}: error: {where}{reason}", file=sys.stderr)
        return 1
    raise exc


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
