"""A small fault harness: real ``tt`` processes, stopped by signals or starved of disk space.

- :func:`run_tt` runs ``python -m telemetry_tools ARGS`` and returns an :class:`Outcome`;
  ``fsize=N`` caps every file the child writes at N bytes (``RLIMIT_FSIZE``; SIGXFSZ ignored, so
  the write that crosses the limit fails with EFBIG instead of killing the process: a full disk
  for one process, where mounting a small file system is impossible).
- :func:`signal_at` sends a signal ``delay`` seconds after the child's own handlers are in place
  (read from ``/proc/PID/status``), or after its start with ``ready=False``.
- :func:`small_tmpfs` mounts a small tmpfs (a really full disk, ENOSPC) where that is allowed
  (root on Linux), else yields None.
- :func:`partials` lists the temporary files (``*.part*``) left in a folder.
"""

from __future__ import annotations

import contextlib
import os
import resource
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

ENV = dict(os.environ, RERUN_ANALYTICS="off")


@dataclass
class Outcome:
    """What a ``tt`` process did: exit code (negative: killed by that signal), its streams."""

    returncode: int
    stdout: str
    stderr: str
    seconds: float
    ready: bool = True  # the signal came after tt's handlers were in place

    @property
    def lines(self) -> list[str]:
        return self.stderr.strip().splitlines()


def tt_command(*args: object) -> list[str]:
    return [sys.executable, "-m", "telemetry_tools", *map(str, args)]


def _limit_file_size(limit: int):
    def preexec() -> None:  # runs in the child between fork and exec
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # inherited across exec: EFBIG, not death
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return preexec


def _popen(args: Sequence[object], cwd: Path, env: dict[str, str] | None,
           fsize: int | None) -> subprocess.Popen:
    return subprocess.Popen(tt_command(*args), cwd=cwd, env=env or ENV, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            preexec_fn=_limit_file_size(fsize) if fsize else None)


def run_tt(*args: object, cwd: Path, env: dict[str, str] | None = None,
           fsize: int | None = None, timeout: float = 300) -> Outcome:
    """Run ``tt ARGS`` to the end."""
    t0 = time.monotonic()
    p = _popen(args, cwd, env, fsize)
    out, err = p.communicate(timeout=timeout)
    return Outcome(p.returncode, out, err, time.monotonic() - t0)


def handlers_installed(pid: int, sig: int = signal.SIGTERM) -> bool:
    """Whether process ``pid`` catches ``sig`` (its ``SigCgt`` mask in ``/proc/PID/status``)."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("SigCgt:"):
                    return bool(int(line.split()[1], 16) >> (sig - 1) & 1)
    except (OSError, ValueError):
        pass
    return False


def wait_for_handlers(p: subprocess.Popen, timeout: float = 2.0) -> tuple[float, bool]:
    """Wait until ``tt`` in ``p`` has installed its SIGTERM handler (the start of its ``main``),
    at most ``timeout`` s; return the seconds waited and whether it had. (Code without the
    handler never has: the timeout lets the signal still land in the middle of its work.)
    Without ``/proc`` wait a fixed 0.5 s."""
    t0 = time.monotonic()
    if not os.path.exists(f"/proc/{p.pid}/status"):
        time.sleep(0.5)
        return 0.5, True
    while time.monotonic() - t0 < timeout and p.poll() is None:
        if handlers_installed(p.pid):
            return time.monotonic() - t0, True
        time.sleep(0.001)
    return time.monotonic() - t0, False


def wait_for_library(p: subprocess.Popen, name: str, timeout: float = 30.0) -> bool:
    """Wait until the process has mapped a shared library whose path contains ``name`` (say
    numpy's ``_multiarray_umath``: it is importing numpy); False if it never did."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout and p.poll() is None:
        try:
            with open(f"/proc/{p.pid}/maps", encoding="utf-8", errors="replace") as fh:
                if name in fh.read():
                    return True
        except OSError:
            return False
        time.sleep(0.0005)
    return False


def signal_at(args: Sequence[object], cwd: Path, sig: int, delay: float, *,
              ready: bool = True, after_library: str | None = None, env: dict[str, str] | None = None,
              timeout: float = 300) -> Outcome:
    """Run ``tt ARGS`` and send ``sig`` ``delay`` s after its handlers are in place (``ready``),
    after it has mapped the library ``after_library``, or after its start; the outcome once it
    has exited."""
    t0 = time.monotonic()
    p = _popen(args, cwd, env, None)
    installed = False
    try:
        if after_library is not None:
            installed = wait_for_library(p, after_library)
        elif ready:
            installed = wait_for_handlers(p)[1]
        time.sleep(delay)
        if p.poll() is None:
            p.send_signal(sig)
        out, err = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return Outcome(p.returncode, out, err, time.monotonic() - t0, installed)


def time_to_ready_and_end(args: Sequence[object], cwd: Path,
                          env: dict[str, str] | None = None) -> tuple[float, Outcome]:
    """Run ``tt ARGS`` to the end; the seconds from handlers in place to exit, and the outcome."""
    t0 = time.monotonic()
    p = _popen(args, cwd, env, None)
    waited = wait_for_handlers(p)[0]
    out, err = p.communicate(timeout=300)
    return time.monotonic() - t0 - waited, Outcome(p.returncode, out, err,
                                                    time.monotonic() - t0)


def partials(folder: Path) -> list[str]:
    """Temporary files (``.NAME.XXXX.part[.suffix]``, backups ``.old``) left in ``folder``."""
    return sorted(p.name for p in Path(folder).iterdir()
                  if ".part" in p.name or p.name.endswith(".old"))


@contextlib.contextmanager
def small_tmpfs(size: str, read_only: bool = False) -> Iterator[Path | None]:
    """A freshly mounted tmpfs of ``size`` (e.g. ``"256k"``), or None where mounting is not
    allowed (not root, no CAP_SYS_ADMIN, not Linux). Unmounted afterwards."""
    if not sys.platform.startswith("linux") or os.geteuid() != 0:
        yield None
        return
    d = Path(tempfile.mkdtemp(prefix="tt-tmpfs-"))
    opts = f"size={size}" + (",ro" if read_only else "")
    try:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(d)],
                           capture_output=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        r = None
    if r is None or r.returncode != 0:
        d.rmdir()
        yield None
        return
    try:
        yield d
    finally:
        if subprocess.run(["umount", str(d)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(d)], capture_output=True)
        with contextlib.suppress(OSError):
            d.rmdir()
