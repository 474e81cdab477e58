"""Log I/O that leaves the page cache as it found it: the writer puts the log on disk and drops it
from the cache as it goes (write-behind), the reader drops what it read from the disk behind it.

The bytes are the same either way; only the cache changes, which is what is measured here (with
``mincore`` on a mapping of the file, which does not read it)."""

from __future__ import annotations

import errno
import hashlib
import mmap
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from telemetry_tools import pagecache
from telemetry_tools.cli import main
from telemetry_tools.log.errors import DamagedLog
from telemetry_tools.log.reader import LogReader
from telemetry_tools.log.writer import write_log
from telemetry_tools.pagecache import FlushError, WriteBehind

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="page-cache residency is measured with Linux mincore")

SENTINEL = b"a previous log that must survive\n"


def resident(path: Path) -> float:
    """Fraction of the file's pages in the page cache (mincore of a read-only mapping: it
    touches no page)."""
    import ctypes

    size = path.stat().st_size
    libc = ctypes.CDLL(None, use_errno=True)
    libc.mincore.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p]
    page = mmap.PAGESIZE
    pages = (size + page - 1) // page
    vec = np.zeros(pages, np.uint8)
    with open(path, "rb") as f, mmap.mmap(f.fileno(), size, prot=mmap.PROT_READ) as mm:
        addr = np.frombuffer(mm, np.uint8).ctypes.data
        assert libc.mincore(ctypes.c_void_p(addr), size, vec.ctypes.data) == 0
    return float((vec & 1).mean())


def drop_cache(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fdatasync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


@pytest.fixture
def droppable(tmp_path):
    """Skip where the file system keeps pages whatever is asked (tmpfs keeps every page)."""
    p = tmp_path / "probe.bin"
    p.write_bytes(os.urandom(1 << 20))
    drop_cache(p)
    if resident(p) > 0.05:
        pytest.skip("this file system keeps its pages in memory (tmpfs?)")
    p.unlink()


def small_toml(frames: int = 1500, seed: int = 3, n_pix: int = 20) -> str:
    return (f'name = "small"\nn_pix = {n_pix}\nframes = {frames}\nseed = {seed}\nlag = 2\n'
            "\n[[layers]]\nr0 = 0.1\nspeed = 10.0\n")


def tt(capsys, *args: object) -> tuple[int, str, str]:
    capsys.readouterr()
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# -- writing ----------------------------------------------------------------------------------

def test_a_log_written_behind_has_the_same_bytes_and_leaves_the_cache_empty(
        tmp_path, capsys, monkeypatch, droppable):
    (tmp_path / "s.toml").write_text(small_toml())
    monkeypatch.setattr(pagecache, "WRITE_BEHIND_WINDOW", 64 << 10)  # many windows in a small log
    code, _, err = tt(capsys, "ingest", tmp_path / "s.toml", "-o", tmp_path / "behind.mcap", "-q")
    assert code == 0, err
    cached = resident(tmp_path / "behind.mcap")  # before anything reads it
    monkeypatch.setattr(pagecache, "WRITE_BEHIND_AVAILABLE", False)  # plain writes, as before
    code, _, err = tt(capsys, "ingest", tmp_path / "s.toml", "-o", tmp_path / "plain.mcap", "-q")
    assert code == 0, err
    size = (tmp_path / "plain.mcap").stat().st_size
    assert size > 20 * (64 << 10)
    assert sha256(tmp_path / "behind.mcap") == sha256(tmp_path / "plain.mcap")
    # all but the last windows (left to the final fsync) were dropped
    assert cached < 4 * (64 << 10) / size, cached


def test_write_behind_flushes_every_window_with_a_bounded_lag(tmp_path):
    rng = np.random.default_rng(5)
    window, lag = 1 << 16, 1
    seen = []

    def slow_sync(fd):  # a disk slower than the producer: the producer must wait
        os.fdatasync(fd)
        seen.append(os.fstat(fd).st_size - wb.flushed)  # written, not yet flushed
        time.sleep(0.01)

    expect = bytearray()
    with open(tmp_path / "x.bin", "wb") as fh:
        wb = WriteBehind(fh, window=window, max_lag=lag, sync=slow_sync)
        biggest = 0
        for _ in range(300):
            piece = rng.integers(0, 256, int(rng.integers(1, 3 * window // 2)), np.uint8).tobytes()
            biggest = max(biggest, len(piece))
            wb.write(piece)
            expect += piece
        wb.drain()
        handed = wb.flushed
    assert (tmp_path / "x.bin").read_bytes() == bytes(expect)
    # only the last window is left unflushed (and the rest of the page it ends in)
    assert len(expect) - handed < window + biggest + mmap.PAGESIZE
    assert len(seen) >= len(expect) // (window + biggest) - 1
    # at most `lag` windows queued, one being flushed, one being written
    assert max(seen) <= (lag + 2) * (window + biggest), (max(seen), window + biggest)


def test_a_failed_flush_is_raised_by_the_writer(tmp_path):
    calls = []

    def failing_sync(fd):
        calls.append(fd)
        os.fdatasync(fd)  # a real sync of a real file, then the failure a dying disk reports
        if len(calls) == 2:
            raise OSError(errno.EIO, os.strerror(errno.EIO))

    with open(tmp_path / "x.bin", "wb") as fh:
        wb = WriteBehind(fh, window=4096, sync=failing_sync)
        with pytest.raises(FlushError, match="Input/output error") as info:
            for _ in range(1000):
                wb.write(b"z" * 1000)
                time.sleep(0.0005)
        assert info.value.errno == errno.EIO
        with pytest.raises(FlushError):  # and again: no later call pretends all is well
            wb.drain()
        wb.stop()
    assert len(calls) == 2  # the flusher stopped at the failure
    assert not any(t.name == "tt-write-behind" for t in threading.enumerate())


@pytest.mark.parametrize("force", [False, True])
def test_a_failed_flush_fails_the_ingest_in_one_line_and_publishes_nothing(
        tmp_path, capsys, monkeypatch, force):
    (tmp_path / "s.toml").write_text(small_toml())
    out = tmp_path / "s.mcap"
    if force:
        out.write_bytes(SENTINEL)
    monkeypatch.setattr(pagecache, "WRITE_BEHIND_WINDOW", 64 << 10)
    real, calls = pagecache.sync_range, []

    def failing(fd, offset, n):  # the real sync, then the failure a dying disk reports
        calls.append(fd)
        real(fd, offset, n)
        if len(calls) >= 3:
            raise OSError(errno.EIO, os.strerror(errno.EIO))

    monkeypatch.setattr(pagecache, "sync_range", failing)
    code, _, err = tt(capsys, "ingest", tmp_path / "s.toml", "-o", out, "-q",
                      *(["--force"] if force else []))
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0] == (f"tt ingest: error: cannot write {out}: Input/output error; nothing was "
                        "written under that name")
    assert len(calls) >= 3
    if force:
        assert out.read_bytes() == SENTINEL
    else:
        assert not out.exists()
    # no temporary file left behind
    assert sorted(p.name for p in tmp_path.iterdir()) == (["s.mcap", "s.toml"] if force
                                                           else ["s.toml"])


def test_a_failed_final_fsync_is_one_line_too(tmp_path, capsys, monkeypatch):
    """The last window is put on disk by the fsync before publishing; the disk failing there is
    the same error (it was a traceback)."""
    (tmp_path / "s.toml").write_text(small_toml(frames=300))
    out = tmp_path / "s.mcap"
    out.write_bytes(SENTINEL)

    def failing(fd):
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    monkeypatch.setattr(os, "fsync", failing)
    code, _, err = tt(capsys, "ingest", tmp_path / "s.toml", "-o", out, "-q", "--force")
    assert code == 1 and err.strip() == (f"tt ingest: error: cannot write {out}: Input/output "
                                         "error; nothing was written under that name"), err
    assert out.read_bytes() == SENTINEL
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.mcap", "s.toml"]


def test_force_and_rename_rules_are_those_of_plain_writes(tmp_path, monkeypatch):
    monkeypatch.setattr(pagecache, "WRITE_BEHIND_WINDOW", 4096)
    out = tmp_path / "x.mcap"
    out.write_bytes(SENTINEL)
    with pytest.raises(Exception, match="already exists; pass --force"):
        with write_log(out):
            pass
    with pytest.raises(RuntimeError):
        with write_log(out, force=True) as w:
            w.add_vector_channel("/v", 1000)
            w.write("/v", np.arange(200), np.arange(200) * 1000, np.ones((200, 1000)))
            raise RuntimeError("killed half-way")
    assert out.read_bytes() == SENTINEL
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.mcap"]


# -- reading ----------------------------------------------------------------------------------

def _log(tmp_path: Path, frames: int = 3000, m: int = 1000) -> tuple[Path, np.ndarray]:
    """A ~12 MB log of 1 MiB uncompressed chunks (each read is one large read)."""
    data = np.random.default_rng(1).standard_normal((frames, m)).astype(np.float32)
    path = tmp_path / "r.mcap"
    with write_log(path, compression="none") as w:
        w.add_vector_channel("/v", m)
        w.write("/v", np.arange(frames), np.arange(frames) * 1_000_000, data)
    return path, data


def test_reading_an_uncached_log_leaves_it_uncached_and_a_cached_one_cached(tmp_path,
                                                                              droppable):
    path, data = _log(tmp_path)
    drop_cache(path)
    with LogReader(path) as r:
        got = r.read("/v")
    assert np.array_equal(got.data, data) and np.array_equal(got.frames, np.arange(len(data)))
    assert resident(path) < 0.1, resident(path)
    path.read_bytes()  # a log the user has in the cache stays there
    assert resident(path) > 0.99
    with LogReader(path) as r:
        assert np.array_equal(r.read("/v", 1000, 1500).data, data[1000:1500])
        assert np.array_equal(r.read("/v").data, data)
    assert resident(path) > 0.99


def test_verify_of_an_uncached_log_leaves_it_uncached_and_finds_damage(tmp_path, droppable):
    path, data = _log(tmp_path)
    drop_cache(path)
    with LogReader(path) as r:
        report = r.verify()
    assert report["chunks"] > 8 and report["data_crc"]
    assert resident(path) < 0.1, resident(path)
    raw = bytearray(path.read_bytes())
    with LogReader(path) as r:
        ci = r.chunk_indexes[len(r.chunk_indexes) // 2]
    raw[ci.chunk_start_offset + ci.chunk_length // 2] ^= 0x10  # one bit inside a chunk's data
    path.write_bytes(bytes(raw))
    drop_cache(path)
    with LogReader(path) as r, pytest.raises(DamagedLog, match="CRC"):
        r.read("/v")
    with LogReader(path) as r, pytest.raises(DamagedLog):
        r.verify()
