"""Benchmark log I/O with and without the page-cache policy: write-behind and drop-behind reads.

    python benchmarks/bench_io.py [--frames 70000] [--repeat 2] [--pause 5] [--dir DIR]

Writes a log shaped like the bench log (four float32 vector channels of 632, 448, 448 and 448
values a frame, uncompressed so that only I/O differs, ~553 MB at 70 000 frames) in ``DIR`` (a
disk, not tmpfs; default: the system's temporary folder), then in one run:

1. ``write_log`` with plain buffered writes (today's baseline before write-behind) against
   write-behind (every 32 MiB put on disk and dropped from the page cache by a flusher thread),
   each followed by the final fsync that publishing does; the two files' SHA-256 must match;
2. reading every frame of two channels (a replay reads ``/pol/commands`` and its truth) from the
   uncached file: plain reads (the reader without its page-cache policy) against drop-behind
   reads, and drop-behind on the cached file (must cost what plain reads of a cached file do);
3. a window read (13 000 frames of 70 000 through ``count=``): the share of the file's bytes read.

Each row gives the best and worst wall and system seconds of this process over the rounds (the
worst is where fresh pages were paid) and the MB of the file left in the page cache afterwards
(``mincore``); the ratio is of the best times. On the project's 2-core VM fresh page-cache pages cost 5-13 s/GB
on first touch; on a machine where they are cheap both ways take about the same time. Rounds
alternate the order, with a pause between steps so that freed pages are not simply reused.
"""

from __future__ import annotations

import argparse
import ctypes
import mmap
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _timing import file_sha256

from telemetry_tools import pagecache
from telemetry_tools.log.reader import LogReader
from telemetry_tools.log.writer import write_log

CHANNELS = {"/wfs/slopes": 632, "/dm/commands": 448, "/truth/dm_projection": 448,
            "/pol/commands": 448}
READ = ("/pol/commands", "/truth/dm_projection")
BLOCK = 4096


def resident_mb(path: Path) -> float:
    """MB of ``path`` in the page cache (mincore of a read-only mapping touches no page)."""
    size = path.stat().st_size
    libc = ctypes.CDLL(None, use_errno=True)
    libc.mincore.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p]
    vec = np.zeros((size + mmap.PAGESIZE - 1) // mmap.PAGESIZE, np.uint8)
    with open(path, "rb") as f, mmap.mmap(f.fileno(), size, prot=mmap.PROT_READ) as mm:
        libc.mincore(ctypes.c_void_p(np.frombuffer(mm, np.uint8).ctypes.data), size,
                     vec.ctypes.data)
    return float((vec & 1).sum()) * mmap.PAGESIZE / 1e6


def drop(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fdatasync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def measure(fn) -> tuple[float, float]:
    """(wall s, system s of the process, all threads) of ``fn()``."""
    s0 = resource.getrusage(resource.RUSAGE_SELF).ru_stime
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_stime - s0


def write(path: Path, frames: int, behind: bool) -> None:
    rng = np.random.default_rng(0)
    blocks = {t: rng.standard_normal((BLOCK, m)).astype(np.float32) for t, m in CHANNELS.items()}
    with write_log(path, force=True, compression="none", write_behind=behind) as w:
        for t, m in CHANNELS.items():
            w.add_vector_channel(t, m)
        for a in range(0, frames, BLOCK):
            k = min(BLOCK, frames - a)
            f = np.arange(a, a + k)
            for t in CHANNELS:
                w.write(t, f, f * 1_000_000, blocks[t][:k])


def read(path: Path, policy: bool, count: int | None = None) -> int:
    old = pagecache._CAN_PROBE
    pagecache._CAN_PROBE = policy and old  # off: the reader's plain reads, as before the policy
    try:
        with LogReader(path) as r:
            for t in READ:
                for _ in r.iter_blocks(t, count=count):
                    pass
            return r.bytes_read
    finally:
        pagecache._CAN_PROBE = old


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=70000)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--pause", type=float, default=5.0,
                    help="seconds between steps (freed pages go back to the host meanwhile)")
    ap.add_argument("--dir", default=None, help="folder on a disk (default: the temp folder)")
    args = ap.parse_args()
    if not (sys.platform.startswith("linux") and pagecache.WRITE_BEHIND_AVAILABLE):
        sys.exit("bench_io: needs Linux (fdatasync, posix_fadvise, mincore)")
    rows: dict[str, list[tuple[float, float, float, float]]] = {}
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        plain, behind = Path(tmp) / "plain.mcap", Path(tmp) / "behind.mcap"

        def step(label: str, fn, path: Path) -> None:
            time.sleep(args.pause)
            out: list[int] = []
            wall, sys_s = measure(lambda: out.append(fn()))
            mb = (out[0] if out[0] else path.stat().st_size) / 1e6
            rows.setdefault(label, []).append((wall, sys_s, resident_mb(path), mb))

        for r in range(args.repeat):
            order = [(plain, False), (behind, True)]
            for path, wb in order if r % 2 == 0 else order[::-1]:
                path.unlink(missing_ok=True)
                step("write, behind" if wb else "write, plain",
                     lambda p=path, b=wb: write(p, args.frames, b), path)
            drop(plain)
            for policy in ((False, True) if r % 2 == 0 else (True, False)):
                step("read 2 channels, uncached, drop-behind" if policy
                     else "read 2 channels, uncached, plain",
                     lambda p=policy: read(plain, p), plain)
                drop(plain)
            plain.read_bytes()  # into the cache
            step("read 2 channels, cached, drop-behind", lambda: read(plain, True), plain)
            drop(plain)
        size = plain.stat().st_size
        same = file_sha256(plain) == file_sha256(behind)
        drop(plain)
        window = read(plain, True, count=13000)
    print(f"# log of {args.frames} frames, 4 channels, {size / 1e6:.0f} MB uncompressed; "
          f"{args.repeat} rounds, best and worst (every round: wall/sys s); shared 2-core machine")
    print(f"{'step':40s} {'MB':>6s} {'wall s':>7s} {'worst':>6s} {'sys s':>6s} {'worst':>6s} "
          f"{'cached MB':>9s}  rounds")
    base = {"write": "write, plain",
            "read 2 channels, uncached": "read 2 channels, uncached, plain"}
    for label, vals in rows.items():
        w, s = min(v[0] for v in vals), min(v[1] for v in vals)
        ww, ws = max(v[0] for v in vals), max(v[1] for v in vals)
        ref = next((b for k, b in base.items() if label.startswith(k)), None)
        ratio = (f"  plain/this {min(v[0] for v in rows[ref]) / w:.2f}"
                 if ref is not None and ref != label and ref in rows else "")
        each = " ".join(f"{v[0]:.2f}/{v[1]:.2f}" for v in vals)
        print(f"{label:40s} {vals[-1][3]:6.0f} {w:7.2f} {ww:6.2f} {s:6.2f} {ws:6.2f} "
              f"{vals[-1][2]:9.0f}  {each}{ratio}")
    print(f"# same bytes with and without write-behind (SHA-256): {'yes' if same else 'NO'}")
    print(f"# window read (first 13 000 of {args.frames} frames of the 2 channels): "
          f"{window / 1e6:.0f} MB, {100 * window / size:.1f} % of the file's bytes")


if __name__ == "__main__":
    main()
