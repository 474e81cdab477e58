"""Safe output files: never overwrite without ``force``; write a temporary file, rename when complete."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from telemetry_tools.errors import TTError


def check_output(path: str | os.PathLike[str], force: bool) -> Path:
    """Return ``path`` as a Path, or raise TTError if it exists and ``force`` is false."""
    p = Path(path)
    if p.exists() and not force:
        raise TTError(f"{p} already exists; pass --force to overwrite it or choose another output")
    if p.exists() and p.is_dir():
        raise TTError(f"{p} is a directory; give a file name for the output")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.exists():
        raise TTError(f"folder {parent} does not exist; create it or choose another output")
    return p


def _publish(tmp: str, final: Path) -> None:
    """Give ``tmp`` the mode a plainly created file would have, then rename it onto ``final``.

    ``mkstemp`` creates files readable by the owner only; a log in a shared data folder must be
    readable by colleagues as the umask allows.
    """
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(tmp, 0o666 & ~mask)
    os.replace(tmp, final)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str], force: bool = False) -> Iterator[BinaryIO]:
    """Open a temporary file beside ``path`` for binary writing; rename it onto ``path`` on success.

    If the body raises (or the process is killed) the final name is untouched: a previous file
    stays intact and no partial file appears under the final name.
    """
    p = check_output(path, force)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".part", dir=p.parent or ".")
    try:
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        _publish(tmp, p)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], force: bool = False,
                suffix: str = "") -> Iterator[Path]:
    """Like :func:`atomic_output` for libraries that want a path (rerun's ``save``, pandas)."""
    p = check_output(path, force)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=f".part{suffix}", dir=p.parent or ".")
    os.close(fd)
    try:
        yield Path(tmp)
        _publish(tmp, p)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
