"""Large files that do not fill the page cache: write-behind outputs and drop-behind reads.

- :class:`WriteBehind`: every 32 MiB a flusher thread puts what was written on disk and drops it
  from the page cache, so the cache does not grow by the file's size; a failed flush is raised in
  the writer (:class:`FlushError`). ``fileio.atomic_output(write_behind=True)`` uses it for logs.
- :class:`DropBehindReads`: large reads that leave a cached file cached and drop what they had to
  take from the disk (the log reader's chunks and attachments).

Why: on some VMs every fresh page-cache page costs as much as fresh memory (a 544 MB log:
6.9-7.3 s of system time written buffered, 0.35 s written behind, measured on the project's
2-core VM). The bytes written and read are exactly the same either way.
"""

from __future__ import annotations

import contextlib
import errno
import os
import sys
import threading
from collections import deque
from collections.abc import Iterable
from typing import Any, BinaryIO

# -- write-behind ---------------------------------------------------------------------------------

WRITE_BEHIND_WINDOW = 32 << 20
#: the calls write-behind needs (Linux and most Unixes; not macOS or Windows: plain writes there)
WRITE_BEHIND_AVAILABLE = hasattr(os, "fdatasync") and hasattr(os, "posix_fadvise")


_SYNC_FILE_RANGE_ALL = 1 | 2 | 4  # WAIT_BEFORE | WRITE | WAIT_AFTER
_sync_file_range_fn: Any = None


def sync_range(fd: int, offset: int, n: int) -> None:
    """Put bytes ``offset .. offset + n`` of ``fd`` on disk and wait for them: Linux
    ``sync_file_range`` (no journal commit or disk-cache flush: the fsync before publishing does
    those once), else ``os.fdatasync``. OSError when the disk reports a failure."""
    global _sync_file_range_fn
    if _sync_file_range_fn is None:
        _sync_file_range_fn = False
        if sys.platform.startswith("linux"):
            import ctypes

            try:
                fn = ctypes.CDLL(None, use_errno=True).sync_file_range
                fn.argtypes = [ctypes.c_int, ctypes.c_int64, ctypes.c_int64, ctypes.c_uint]
                fn.restype = ctypes.c_int
                _sync_file_range_fn = fn
            except (OSError, AttributeError):
                pass
    if _sync_file_range_fn:
        if _sync_file_range_fn(fd, offset, n, _SYNC_FILE_RANGE_ALL) == 0:
            return
        import ctypes

        e = ctypes.get_errno()
        if e not in (errno.ENOSYS, errno.EINVAL, errno.ESPIPE, errno.EOPNOTSUPP):
            raise OSError(e, os.strerror(e))
        # (a file system without it)
    os.fdatasync(fd)


class FlushError(OSError):
    """Putting written bytes on disk failed (raised in the writer, from the flusher thread's
    error): the output is incomplete and is not published."""


class WriteBehind:
    """A binary file that is written behind: every ``window`` bytes, what was written is handed
    to a flusher thread, which puts it on disk (:func:`sync_range`) and drops it from the page
    cache (``POSIX_FADV_DONTNEED``).

    Why: the page cache would otherwise grow by the whole file, and on some VMs every fresh
    page-cache page costs as much as fresh memory (a 544 MB file: 6.9-7.3 s of system time
    buffered, 0.35 s written behind with ``fdatasync``, measured on the project's 2-core VM). On a machine where
    pages are cheap nothing is lost: the output is fsynced before it is published anyway, and the
    flusher overlaps that disk work with the producer's.

    The producer never waits for a flush unless ``max_lag`` windows are already waiting (the
    disk is slower than the producer: memory stays bounded). A failed flush is raised as
    :class:`FlushError` by the next :meth:`write`, :meth:`flush` or :meth:`drain`: never a
    silently short file. The bytes written are exactly those given (only their caching changes).

    Parameters
    ----------
    fh : binary file
        An open, buffered or raw, file on a file system (not closed here).
    window : int, optional
        Bytes per flush (default :data:`WRITE_BEHIND_WINDOW`, 32 MiB).
    max_lag : int
        Windows handed to the flusher and not yet flushed before :meth:`write` waits.
    sync : callable, optional
        ``sync(fd)`` that puts the file's data on disk, instead of :func:`sync_range` of each
        window (tests inject failures here).
    """

    def __init__(self, fh: BinaryIO, window: int | None = None, max_lag: int = 2,
                 sync: Any = None) -> None:
        window = WRITE_BEHIND_WINDOW if window is None else window
        if window < 1 or max_lag < 1:
            raise ValueError("window and max_lag must be >= 1")
        self._fh = fh
        self._fd = fh.fileno()
        self._window = int(window)
        self._max_lag = int(max_lag)
        self._sync = sync
        try:
            self._page = max(1, os.sysconf("SC_PAGE_SIZE"))
        except (OSError, ValueError, AttributeError):
            self._page = 4096
        self._window = max(self._window, self._page)
        self._pos = fh.tell()
        self._handed = self._pos  # bytes before this offset were handed to the flusher
        self._ranges: deque[tuple[int, int]] = deque()
        self._cond = threading.Condition()
        self._error: FlushError | None = None
        self._stopping = False
        self._busy = False
        self.flushed = 0  #: bytes flushed and dropped so far
        self._thread = threading.Thread(target=self._run, name="tt-write-behind", daemon=True)
        self._thread.start()

    # the file interface the writers use
    def write(self, data: bytes | bytearray | memoryview) -> int:
        """Write ``data`` (all of it); hand a window to the flusher when one is complete."""
        self._raise_error()
        n = self._fh.write(data)
        n = len(data) if n is None else n
        self._pos += n
        if self._pos - self._handed >= self._window:
            self._hand()
        return n

    def flush(self) -> None:
        """Flush the file object's buffer (the flusher's errors are raised here too)."""
        self._raise_error()
        self._fh.flush()

    def fileno(self) -> int:
        return self._fd

    def tell(self) -> int:
        return self._pos

    def writable(self) -> bool:
        return True

    def _raise_error(self) -> None:
        if self._error is not None:
            raise self._error

    def _hand(self) -> None:
        self._fh.flush()  # the flusher syncs what the kernel has: the whole range must be there
        with self._cond:
            while (len(self._ranges) + self._busy >= self._max_lag and self._error is None):
                self._cond.wait()
            self._raise_error()
            # whole pages only (a page cut by the range's end would never be dropped): the
            # rest goes with the next window
            end = self._pos - self._pos % self._page
            self._ranges.append((self._handed, end - self._handed))
            self._cond.notify_all()
        self._handed = end

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._ranges and not self._stopping:
                    self._cond.wait()
                if not self._ranges:
                    return
                off, n = self._ranges.popleft()
                self._busy = True
            try:
                if self._sync is None:
                    sync_range(self._fd, off, n)
                else:
                    self._sync(self._fd)
                # only clean pages are dropped: after the sync the whole range is clean
                os.posix_fadvise(self._fd, off, n, os.POSIX_FADV_DONTNEED)
                err = None
            except OSError as exc:
                err = FlushError(exc.errno, f"{exc.strerror or exc} (putting bytes {off}-"
                                 f"{off + n} on disk)")
            with self._cond:
                self._busy = False
                if err is not None:
                    self._error = err
                    self._ranges.clear()
                    self._stopping = True
                else:
                    self.flushed += n
                self._cond.notify_all()
                if err is not None:
                    return

    def drain(self) -> None:
        """Flush the buffer, wait until every handed window is flushed, stop the flusher; raise
        :class:`FlushError` if a flush failed. (The rest of the file is left to the caller's
        final fsync.)"""
        self._fh.flush()
        self.stop()
        self._raise_error()

    def stop(self) -> None:
        """Stop the flusher after the windows already handed (no error raised): always called
        before the file is closed, so the thread never syncs a descriptor reused by another
        file."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        self._thread.join()


# -- drop-behind reads ----------------------------------------------------------------------------

#: reads of at least this many bytes go through :class:`DropBehindReads` (chunks, attachments);
#: smaller ones (records of the summary, metadata) are left to the file object's buffer
DROP_BEHIND_MIN_READ = 256 << 10
_DROP_BATCH = 8 << 20
_CAN_PROBE = (sys.platform.startswith("linux") and hasattr(os, "preadv")
              and hasattr(os, "RWF_NOWAIT") and hasattr(os, "posix_fadvise"))


class DropBehindReads:
    """Large reads of one file that do not fill the page cache with a file that was not in it.

    Each read first asks for cached bytes only (``preadv(RWF_NOWAIT)``): bytes found cached (a
    log read again, or written without write-behind) are left cached for the next run. Bytes
    that have to come from the disk are dropped behind the reader (``POSIX_FADV_DONTNEED``,
    every 8 MB or at a jump), so the cache's pages are reused instead of fresh ones taken (on the
    project's VM an uncached 544 MB file read 1.87 s buffered, 0.18-0.32 s dropped behind). The
    kernel's readahead is off for the file (``POSIX_FADV_RANDOM``: with 8 MB readahead, reading
    one channel of a log cached 1.6x the bytes it read); instead, from the first read that came
    from the disk on, the reader asks for exactly the uncached ranges it reads next
    (:meth:`prefetch`, ``POSIX_FADV_WILLNEED``; those are dropped behind too). Where the probe
    is unavailable, plain reads.

    Only the page cache changes: the bytes returned are the file's.
    """

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._probe = _CAN_PROBE
        if self._probe:
            # before the first probe, which would start an 8 MB readahead on an uncached file
            # (on a cached one readahead does nothing anyway)
            with contextlib.suppress(OSError):
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_RANDOM)
        self.cold = False  #: a read has come from the disk (prefetching is on from then on)
        self._fetched: set[int] = set()  # offsets of ranges prefetched: drop them once read
        self._lo = self._hi = -1  # the range read from the disk and not yet dropped
        self.dropped = 0  #: bytes dropped from the cache so far

    def _cached(self, offset: int, n: int) -> bytearray | None:
        """The ``n`` bytes at ``offset`` if all are in the page cache (None otherwise)."""
        buf = bytearray(n)
        try:
            got = os.preadv(self._fd, [buf], offset, os.RWF_NOWAIT)
        except BlockingIOError:
            return None
        except OSError:  # no RWF_NOWAIT on this kernel or file system: plain reads from now on
            self._probe = False
            return None
        return buf if got == n else None

    def pread(self, offset: int, n: int) -> bytes | bytearray:
        """``n`` bytes at ``offset`` (fewer at the end of the file)."""
        fetched = offset in self._fetched
        if fetched:
            self._fetched.discard(offset)
        elif self._probe:
            buf = self._cached(offset, n)
            if buf is not None:
                return buf  # it was cached: leave it so
        if not self._probe:
            return os.pread(self._fd, n, offset)
        self.cold = True
        data = os.pread(self._fd, n, offset)
        if offset != self._hi or self._hi - self._lo >= _DROP_BATCH:
            self._drop()
            self._lo = offset
        self._hi = offset + len(data)
        return data

    def prefetch(self, ranges: Iterable[tuple[int, int]]) -> None:
        """Start reading the ``(offset, length)`` ranges that will be read next, where they are
        not cached (only once a read has come from the disk)."""
        if not self.cold:
            return
        for off, n in ranges:
            # (a length of 0 would mean "to the end of the file"); a cached first page: the
            # range is probably cached, and the read will tell
            if n <= 0 or off in self._fetched or self._cached(off, min(n, 4096)) is not None:
                continue
            with contextlib.suppress(OSError):
                os.posix_fadvise(self._fd, off, n, os.POSIX_FADV_WILLNEED)
            self._fetched.add(off)

    def _drop(self) -> None:
        if self._hi > self._lo >= 0:
            with contextlib.suppress(OSError):
                os.posix_fadvise(self._fd, self._lo, self._hi - self._lo,
                                 os.POSIX_FADV_DONTNEED)
                self.dropped += self._hi - self._lo
        self._lo = self._hi = -1

    def close(self) -> None:
        """Drop what is left to drop (the file descriptor is the caller's to close)."""
        self._drop()
        self._fetched.clear()
