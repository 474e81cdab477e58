"""Safe output files: the rules every command follows, in one place.

- Never overwrite an output without ``force``, and never write onto an input (the same file,
  through a symbolic or a hard link too), ``force`` or not.
- Write a hidden temporary file (``.NAME.XXXX.part``) beside the output and publish it under the
  final name only when complete. Without ``force`` the publication never replaces a file, even one
  that appeared while the run was writing (``renameat2(RENAME_NOREPLACE)``, else a hard link).
- Several outputs of one run (a grid's CSV, Parquet, PNG and recording) are published together
  or not at all (:func:`output_set`).
- A full disk, a read-only or forbidden folder is a :class:`~telemetry_tools.errors.TTError`
  naming the output; the temporary file is removed.
- SIGTERM unwinds like Ctrl-C (:class:`Terminated` is a ``KeyboardInterrupt``), so the same clean-up
  runs; signals that arrive while outputs are being published or cleaned up wait until it is done.
- Large outputs (logs) can be written behind (:class:`~telemetry_tools.pagecache.WriteBehind`):
  the page cache does not grow by the file's size; a failed flush fails the output.
"""

from __future__ import annotations

import contextlib
import errno
import os
import secrets
import signal
import sys
import tempfile
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, cast

import telemetry_tools.pagecache as pagecache
from telemetry_tools.errors import TTError

PathArg = str | os.PathLike[str]


# -- signals --------------------------------------------------------------------------------------

class Terminated(KeyboardInterrupt):
    """SIGTERM (sent by ``timeout``, batch schedulers, systemd), raised like Ctrl-C so that every
    ``except BaseException`` / ``finally`` clean-up runs. The command line exits 143."""


_DEFER = 0
_PENDING: list[int] = []
_DONE: list[int] = []  # the exit code once the command has finished: a late signal only exits
_RECEIVED: list[int] = []  # every signal handled so far (see signal_received)
_HELD: list[bool] = []  # hold_signals() was called (undone when signals_as_exceptions ends)


def _raise_for(signum: int) -> None:
    if signum == signal.SIGTERM:
        raise Terminated("terminated (SIGTERM)")
    raise KeyboardInterrupt


def _on_signal(signum: int, frame: Any) -> None:
    if _DONE:  # the work is over and its outputs published: exit now, with the command's code
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(_DONE[0])
    _RECEIVED.append(signum)
    if _DEFER:
        _PENDING.append(signum)
        return
    _raise_for(signum)


@contextlib.contextmanager
def deferred_signals() -> Iterator[None]:
    """Hold SIGINT / SIGTERM (as handled by :func:`signals_as_exceptions`) until the block ends.

    For the few steps that must not be cut in half: publishing outputs, removing temporaries.
    The signal is raised when the block ends. (A Python-level flag rather than
    ``pthread_sigmask``: with other threads running the kernel hands the signal to one of them and
    the main thread still runs the handler.)
    """
    global _DEFER
    _DEFER += 1
    try:
        yield
    finally:
        _DEFER -= 1
        if not _DEFER and _PENDING:
            signum = _PENDING[0]
            _PENDING.clear()
            _raise_for(signum)


def signal_received() -> int | None:
    """The first SIGINT / SIGTERM handled in this :func:`signals_as_exceptions` block, if any.

    An interrupt does not always surface as ``KeyboardInterrupt``: one that lands while a C
    extension imports a module (numpy importing ``datetime``) comes out as an ImportError, and
    code that turns ``Exception`` into a TTError rewords it again. Whatever the exception, after
    a signal the command line reports the signal.
    """
    return _RECEIVED[0] if _RECEIVED else None


def hold_signals() -> None:
    """From now until :func:`signals_as_exceptions` ends, SIGINT / SIGTERM are recorded
    (:func:`signal_received`) but never raised: the command is reporting how it ended (every
    clean-up has run), and a second signal must not cut that report short and escape as an
    uncaught ``KeyboardInterrupt`` (which makes Python die of SIGINT after the message)."""
    global _DEFER
    _DEFER += 1
    _HELD.append(True)


def command_finished(code: int) -> None:
    """Mark the command as done with exit code ``code``: until :func:`signals_as_exceptions`
    ends, SIGINT / SIGTERM exit at once with that code instead of raising."""
    _DONE[:] = [int(code)]


@contextlib.contextmanager
def signals_as_exceptions(restore: bool = True) -> Iterator[None]:
    """While the block runs, SIGINT raises ``KeyboardInterrupt`` and SIGTERM :class:`Terminated`.

    Signals the process was started ignoring (``nohup``, background jobs) stay ignored. With
    ``restore`` the previous handlers come back at the end. Without (the program's entry point,
    which exits next) both signals are ignored from then on: the interpreter's shutdown (a
    second or so after a grid, measured under load) would otherwise meet them with the default
    action and end a finished, published run with "killed by SIGTERM". Outside the main thread
    this does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {}
    for s in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(s) is not signal.SIG_IGN:
            old[s] = signal.signal(s, _on_signal)
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler if restore else signal.SIG_IGN)
        global _DEFER
        _DEFER -= len(_HELD)
        _HELD.clear()
        _PENDING.clear()
        _DONE.clear()
        _RECEIVED.clear()


# -- inputs ---------------------------------------------------------------------------------------

_INPUTS: list[Path] = []


@contextlib.contextmanager
def protect_inputs(paths: Iterable[PathArg | None]) -> Iterator[None]:
    """While the block runs, no output may be the same file as any of ``paths`` (``tt``'s
    command line registers every command's inputs here)."""
    added = [Path(p) for p in paths if p is not None and os.fspath(p) != ""]
    _INPUTS.extend(added)
    try:
        yield
    finally:
        for p in added:
            _INPUTS.remove(p)


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):  # either one missing (or unreadable): not the same file
        return False


def check_not_input(path: PathArg, inputs: Iterable[PathArg] = ()) -> None:
    """Raise TTError if ``path`` is the same file as one of ``inputs`` or of the registered
    inputs (:func:`protect_inputs`), links included."""
    p = Path(path)
    for inp in (*(Path(i) for i in inputs), *_INPUTS):
        if _same_file(p, inp):
            how = ("" if os.path.abspath(p) == os.path.abspath(inp)
                   else " (the same file through a link)")
            raise TTError(f"output {p} is the input {inp}{how}; choose another output name "
                          "(--force never replaces an input)")


# -- checks and errors ----------------------------------------------------------------------------

def check_output(path: PathArg, force: bool, inputs: Iterable[PathArg] = ()) -> Path:
    """Return ``path`` as a Path, or raise TTError if it cannot be written as an output.

    Refused: an input (``inputs`` or :func:`protect_inputs`, links included), a folder, an
    existing file without ``force``, a missing folder or one that is a file, a folder this user
    cannot write to.
    """
    p = Path(path)
    check_not_input(p, inputs)
    if p.is_dir():
        raise TTError(f"{p} is a directory; give a file name for the output")
    if os.path.lexists(p) and not force:
        raise TTError(f"{p} already exists; pass --force to overwrite it or choose another output")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        blocker = next((q for q in (parent, *parent.parents) if q.is_file()), None)
        if blocker is not None:
            raise TTError(f"{blocker} is a file, not a folder; choose another output")
        raise TTError(f"folder {parent} does not exist; create it or choose another output")
    if not os.access(parent, os.W_OK | os.X_OK):
        why = ("is on a read-only file system" if _read_only(parent)
               else "is not writable by this user")
        raise TTError(f"folder {parent} {why}; choose another output")
    return p


def _read_only(folder: Path) -> bool:
    try:
        return bool(os.statvfs(folder).f_flag & os.ST_RDONLY)
    except (OSError, AttributeError):
        return False


_HINTS = {
    errno.ENOSPC: "the disk is full: free some space or write elsewhere",
    getattr(errno, "EDQUOT", -1): "the disk quota is used up: free some space or write elsewhere",
    errno.EFBIG: "the file outgrew the size limit of this file system or process (ulimit -f)",
    errno.EROFS: "the file system is read-only: choose another output folder",
    errno.EACCES: "choose a folder you can write to",
    errno.EPERM: "choose a folder you can write to",
}
# Errors that can only be about what is being written, wherever in the body they come from (an
# error reading an input inside the body, say EIO or EACCES, is not reworded as an output error).
_WRITE_ERRNOS = {errno.ENOSPC, getattr(errno, "EDQUOT", -1), errno.EFBIG, errno.EROFS}


def _output_error(exc: OSError, final: Path) -> TTError:
    reason = os.strerror(exc.errno) if exc.errno else (str(exc).splitlines() or [""])[0]
    hint = _HINTS.get(exc.errno or 0)
    return TTError(f"cannot write {final}: {reason}" + (f"; {hint}" if hint else "")
                   + "; nothing was written under that name")


# -- publishing -----------------------------------------------------------------------------------

_AT_FDCWD = -100
_RENAME_NOREPLACE = 1
_renameat2_fn: Any = None


def rename_noreplace_renameat2(src: PathArg, dst: PathArg) -> bool:
    """``renameat2(src, dst, RENAME_NOREPLACE)`` (Linux, glibc >= 2.28): True when done, False
    where the call or the flag is unavailable; FileExistsError if ``dst`` exists."""
    global _renameat2_fn
    if not sys.platform.startswith("linux"):
        return False
    if _renameat2_fn is None:
        import ctypes

        try:
            fn = ctypes.CDLL(None, use_errno=True).renameat2
        except (OSError, AttributeError):
            _renameat2_fn = False
            return False
        fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                       ctypes.c_uint]
        fn.restype = ctypes.c_int
        _renameat2_fn = fn
    if _renameat2_fn is False:
        return False
    import ctypes

    if _renameat2_fn(_AT_FDCWD, os.fsencode(src), _AT_FDCWD, os.fsencode(dst),
                     _RENAME_NOREPLACE) == 0:
        return True
    e = ctypes.get_errno()
    if e in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False  # e.g. a file system without the flag: use a hard link
    raise OSError(e, os.strerror(e), os.fspath(dst))  # EEXIST gives FileExistsError


def rename_noreplace_link(src: PathArg, dst: PathArg) -> bool:
    """A hard link ``dst`` -> ``src``, then remove ``src``: True when done, False where the file
    system has no hard links; FileExistsError if ``dst`` exists."""
    try:
        os.link(src, dst)
    except FileExistsError:
        raise
    except OSError as exc:
        if exc.errno in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK,
                         errno.ENOSYS, errno.EXDEV):
            return False
        raise
    os.unlink(src)
    return True


def rename_noreplace_exclusive(src: PathArg, dst: PathArg) -> bool:
    """Reserve ``dst`` with ``O_CREAT | O_EXCL`` (FileExistsError if it exists), then replace the
    reservation: for file systems with neither ``renameat2`` nor hard links. (The final name shows
    an empty file for the moment between the two calls.)"""
    fd = os.open(dst, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    os.close(fd)
    os.replace(src, dst)
    return True


NOREPLACE_METHODS = [rename_noreplace_renameat2, rename_noreplace_link,
                     rename_noreplace_exclusive]


def rename_noreplace(src: PathArg, dst: PathArg) -> None:
    """Move ``src`` onto ``dst`` only if ``dst`` does not exist; else FileExistsError.

    Atomic with respect to another process creating ``dst``: there is no gap between a check and
    the rename.
    """
    for method in NOREPLACE_METHODS:
        if method(src, dst):
            return
    raise OSError(errno.ENOTSUP, "no way to publish without replacing", os.fspath(dst))


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _publish(tmp: str, final: Path, force: bool) -> None:
    """Give ``tmp`` the mode a plainly created file would have, then move it onto ``final``:
    replacing with ``force``, never replacing without.

    ``mkstemp`` creates files readable by the owner only; a log in a shared data folder must be
    readable by colleagues as the umask allows.
    """
    os.chmod(tmp, _umask_mode())
    check_not_input(final)  # a link to an input may have been made while the run was writing
    if force:
        os.replace(tmp, final)
        return
    try:
        rename_noreplace(tmp, final)
    except FileExistsError:
        raise TTError(f"{final} appeared while this run was writing it; it was left as it is "
                      "and this run's output discarded; pass --force to replace it or choose "
                      "another output") from None


@dataclass
class _Staged:
    tmp: str
    final: Path
    force: bool


_SET: list[_Staged] | None = None


@contextlib.contextmanager
def output_set() -> Iterator[None]:
    """Outputs completed inside the block (:func:`atomic_output`, :func:`atomic_path`) are
    published together when the block ends without error, or none of them is.

    A failure while publishing (a file that appeared meanwhile without ``force``, an I/O error)
    takes back the ones already published: new files are removed, replaced ones restored.
    Nested sets join the outermost.
    """
    global _SET
    if _SET is not None:
        yield
        return
    staged: list[_Staged] = []
    _SET = staged
    try:
        try:
            yield
        finally:
            _SET = None
        with deferred_signals():
            _publish_all(staged)
    except BaseException:
        with deferred_signals():
            for s in staged:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(s.tmp)
        raise


def _backup_name(final: Path) -> Path:
    return final.with_name(f".{final.name}.{secrets.token_hex(4)}.old")


def _publish_all(staged: list[_Staged]) -> None:
    done: list[tuple[Path, Path | None, tuple[int, int]]] = []
    backup: Path | None = None
    try:
        for s in staged:
            backup = None
            if s.force and os.path.lexists(s.final):
                backup = _backup_name(s.final)
                try:
                    os.link(s.final, backup, follow_symlinks=False)
                except OSError:  # no hard links here: the old file cannot be given back
                    backup = None
            try:
                _publish(s.tmp, s.final, s.force)
            except OSError as exc:
                raise _output_error(exc, s.final) from None
            st = os.stat(s.final, follow_symlinks=False)
            done.append((s.final, backup, (st.st_dev, st.st_ino)))
            backup = None
    except BaseException:
        if backup is not None:
            with contextlib.suppress(OSError):
                os.unlink(backup)
        for final, old, ident in reversed(done):
            with contextlib.suppress(OSError):
                if old is not None:
                    os.replace(old, final)
                else:
                    st = os.stat(final, follow_symlinks=False)
                    if (st.st_dev, st.st_ino) == ident:  # still ours
                        os.unlink(final)
        raise
    for _, old, _ident in done:
        if old is not None:
            with contextlib.suppress(OSError):
                os.unlink(old)


@contextlib.contextmanager
def _staged(p: Path, suffix: str, force: bool) -> Iterator[str]:
    """A temporary file beside ``p``; published (or handed to the open :func:`output_set`) when
    the body completes, removed otherwise; OSErrors about it become one-line TTErrors."""
    tmp: str | None = None
    try:
        with deferred_signals():  # a signal now must not leave a temporary no one removes
            try:
                fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=f".part{suffix}",
                                           dir=p.parent if str(p.parent) else ".")
            except OSError as exc:
                raise _output_error(exc, p) from None
            os.close(fd)
        try:
            yield tmp
            _fsync(tmp)  # errors a network or quota file system reports only now
        except OSError as exc:
            if exc.errno in _WRITE_ERRNOS or isinstance(exc, pagecache.FlushError):
                raise _output_error(exc, p) from None
            raise
        if _SET is not None:
            _SET.append(_Staged(tmp, p, force))
            return
        with deferred_signals():
            try:
                _publish(tmp, p, force)
            except OSError as exc:
                raise _output_error(exc, p) from None
    except BaseException:
        if tmp is not None:  # (a staged file is handed to the set only after the last raise)
            with deferred_signals():
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(tmp)
        raise


def _fsync(path: str) -> None:
    """The final fsync before publishing; its failure (EIO from the disk too) is a failure to
    write the output (:class:`~telemetry_tools.pagecache.FlushError`)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError as exc:
        raise pagecache.FlushError(exc.errno, exc.strerror or str(exc)) from None
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_output(path: PathArg, force: bool = False, inputs: Iterable[PathArg] = (), *,
                  write_behind: bool = False) -> Iterator[BinaryIO]:
    """Open a temporary file beside ``path`` for binary writing; publish it as ``path`` when the
    body completes (see the module's rules).

    If the body raises (or the process is interrupted or terminated) the final name is
    untouched: a previous file stays intact and no partial file appears under the final name.
    With ``write_behind`` (where ``pagecache.WRITE_BEHIND_AVAILABLE``) the file is a
    :class:`~telemetry_tools.pagecache.WriteBehind`: for outputs of hundreds of MB written once (logs).
    """
    p = check_output(path, force, inputs)
    with _staged(p, "", force) as tmp, open(tmp, "wb") as fh:
        if not (write_behind and pagecache.WRITE_BEHIND_AVAILABLE):
            yield fh
            fh.flush()
            return
        wb = pagecache.WriteBehind(fh)
        try:
            yield cast(BinaryIO, wb)
            wb.drain()
        finally:
            wb.stop()


@contextlib.contextmanager
def atomic_path(path: PathArg, force: bool = False, suffix: str = "",
                inputs: Iterable[PathArg] = ()) -> Iterator[Path]:
    """Like :func:`atomic_output` for libraries that want a path (rerun's ``save``, pandas)."""
    p = check_output(path, force, inputs)
    with _staged(p, suffix, force) as tmp:
        yield Path(tmp)
