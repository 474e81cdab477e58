"""MCAP telemetry log speed: write / read MB/s per compression against np.save / np.load of the
same frames, seeking a 100-frame range, and ``tt ingest`` of the default scenario end to end.

Frames are simulated once (float32 OPD maps, zeros outside the pupil) and held in memory; every
writer writes them to a file in one temporary folder (page cache, no fsync, the same for np.save).
MB/s counts raw frame bytes (frames x ny x nx x 4) per second, so the rows compare directly.
Reads are of the file just written (warm page cache) and return the same float32 array.
Every figure is the best of 2 runs (the machine is shared; the first run warms caches).

- ``read``: ``LogReader.read`` of every frame as every command reads them, verified (the CRC of
  each chunk unless the zstd / lz4 frame checksum was checked by the decompressor, frame data
  finite); ``unchecked``: the same read with those checks switched off (the naive baseline, what
  the reader did before issue 8), and ``verify %`` the cost of the checks relative to it (ratio
  of the medians of 9 interleaved pairs; best times shown);
  ``checks ms``: those checks timed alone on buffers in memory (CRC of the chunks the reader
  CRCs, finite test of the data), and ``checks %`` that against ``unchecked`` (steadier than the
  difference of two read times on a loaded machine; target <= 10 %);
  ``+all crc``: ``validate_crcs=True`` (chunk CRCs of compressed chunks too);
- ``seek 100``: open the log and read frames [T/2, T/2 + 100) through the chunk index (median of
  20), against slicing a memory-mapped .npy;
- ``mcap package``: zstd and uncompressed logs read with ``mcap.reader.make_reader(f)
  .iter_messages`` (with and without ``validate_crcs``; and with protobuf decoding through the
  schema record), rows copied into the same float32 array, against ``LogReader`` in the same run,
  in CPU seconds (best of 5); the seek uses ``iter_messages(starting_at=, ending_before=)``, which
  selects by log_time (exact here only because this log has one frame per 1 ms and no gaps);
- ``window``: ``tt.replay(path, l=10000, n=5, eval_frames=3000)`` on a 70 000-frame log reads
  only the frames it uses (bytes counted by ``/proc/self/io`` rchar and ``LogReader.bytes_read``)
  against reading the whole log first; both replays bit-equal;
- ``tt ingest``: the console command in a fresh process, default scenario (70 000 frames of
  24 x 24), the ``<= 10 s`` target on 2 cores; with its parts (simulate alone, write alone).

    python benchmarks/bench_log.py
    python benchmarks/bench_log.py --quick      # fewer frames, no end-to-end ingest
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def frames_for(n_pix: int, count: int) -> np.ndarray:
    from telemetry_tools.optics.turbulence import Layer
    from telemetry_tools.scenarios.frozen_flow import Scenario
    from telemetry_tools.sim.frozen_flow import simulate

    sc = Scenario(layers=(Layer(r0=0.1, speed=10.0),), n_pix=n_pix, frames=count, seed=2)
    return np.concatenate(list(simulate(sc, block=5000)))


def write_mcap(path: Path, x: np.ndarray, compression: str) -> float:
    from telemetry_tools.log.writer import write_log

    t = time.perf_counter()
    with write_log(path, force=True, compression=compression) as w:
        w.add_metadata("telemetry_tools", {"rate_hz": "1000.0", "units": "nm"})
        w.add_image_channel("/wfs/phase", x.shape[1], x.shape[2], frames_expected=len(x))
        for a in range(0, len(x), 4096):
            fr = np.arange(a, min(a + 4096, len(x)), dtype=np.int64)
            w.write("/wfs/phase", fr, fr * 1_000_000, x[a:a + 4096])
    return time.perf_counter() - t


def read_mcap(path: Path, validate: bool, checks: bool = True) -> tuple[float, np.ndarray]:
    from telemetry_tools.log.reader import LogReader

    t = time.perf_counter()
    with LogReader(path, validate_crcs=validate) as r:
        r._checks = checks
        data = r.read("/wfs/phase").data
    return time.perf_counter() - t, data


def check_cost(path: Path, data: np.ndarray, reps: int = 9) -> float:
    """Seconds of the checks alone, on buffers already in memory: the CRC of every chunk the
    reader CRCs (not those whose zstd / lz4 checksum the decompressor checked) and the finite
    test of the frame data. Steadier than a difference of two read times on a shared machine."""
    from telemetry_tools.log.reader import LogReader
    from telemetry_tools.log.records import crc32, embedded_checksum, expand_chunk, parse_chunk

    with LogReader(path) as r:
        bodies = []
        for ci in r.chunk_indexes:
            chunk = parse_chunk(r._pread(ci.chunk_start_offset, ci.chunk_length), 0)
            if chunk.crc and not embedded_checksum(chunk):
                bodies.append(expand_chunk(chunk, _skip_crc=True))
    # chunk by chunk, as the reader runs them: each check right after its bytes were touched
    # (the CRC after the read of the chunk, the finite test after the copy of its rows)
    pieces = np.array_split(data, max(len(r.chunk_indexes), 1))
    scratch = np.empty_like(pieces[0])
    best = float("inf")
    for _ in range(reps):
        total = 0.0
        for i, piece in enumerate(pieces):
            if i < len(bodies):
                np.frombuffer(bodies[i], np.uint8).max()  # touch it (untimed)
                t = time.perf_counter()
                crc32(bodies[i])
                total += time.perf_counter() - t
            out = scratch[:len(piece)]
            np.copyto(out, piece)  # untimed
            t = time.perf_counter()
            np.isfinite(out).all()
            total += time.perf_counter() - t
        best = min(best, total)
    return best


def seek_mcap(path: Path, start: int, reps: int = 20) -> float:
    from telemetry_tools.log.reader import LogReader

    times = []
    for _ in range(reps):
        t = time.perf_counter()
        with LogReader(path) as r:
            b = r.read("/wfs/phase", start, start + 100)
        times.append(time.perf_counter() - t)
        assert b.frames[0] == start and len(b) == 100
    return statistics.median(times)


def seek_npy(path: Path, start: int, reps: int = 20) -> float:
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        a = np.array(np.load(path, mmap_mode="r")[start:start + 100])
        times.append(time.perf_counter() - t)
        assert a.shape[0] == 100
    return statistics.median(times)


def table_for(n_pix: int, count: int, folder: Path) -> None:
    x = frames_for(n_pix, count)
    raw_mb = x.nbytes / 1e6
    print(f"\n## {count:,} frames of {n_pix} x {n_pix} float32 ({raw_mb:,.0f} MB raw)")
    header = (f"{'format':<10} {'file MB':>8} {'ratio':>6} {'write s':>8} {'write MB/s':>11} "
              f"{'read s':>7} {'read MB/s':>10} {'unchecked s':>12} {'verify %':>9} "
              f"{'checks ms':>10} {'checks %':>9} {'+all crc s':>11} {'seek 100 ms':>12}")
    print(header)
    print("-" * len(header))
    mid = count // 2
    npy = folder / "frames.npy"
    w_np = r_np = float("inf")
    for _ in range(2):          # best of 2, as for the logs
        t = time.perf_counter()
        np.save(npy, x)
        w_np = min(w_np, time.perf_counter() - t)
        t = time.perf_counter()
        back = np.load(npy)
        r_np = min(r_np, time.perf_counter() - t)
        assert np.array_equal(back, x)
        del back
    s_np = seek_npy(npy, mid)
    npy_mb = npy.stat().st_size / 1e6
    for comp in ("zstd", "lz4", "none"):
        path = folder / f"frames_{comp}.mcap"
        w = min(write_mcap(path, x, comp) for _ in range(2))
        r, data = read_mcap(path, False)
        assert np.array_equal(data.reshape(x.shape).view(np.uint32), x.view(np.uint32))
        c = check_cost(path, data)
        del data
        # 9 interleaved pairs in alternating order: the machine is shared and the difference is
        # small, so the overhead is taken from the medians (the best times are shown)
        runs: dict[bool, list[float]] = {True: [], False: []}
        for i in range(9):
            for checks in ((True, False) if i % 2 else (False, True)):
                runs[checks].append(read_mcap(path, False, checks=checks)[0])
        r, u = min(runs[True]), min(runs[False])
        over = statistics.median(runs[True]) / statistics.median(runs[False]) - 1
        rc = min(read_mcap(path, True)[0] for _ in range(2))
        s = seek_mcap(path, mid)
        mb = path.stat().st_size / 1e6
        print(f"{'mcap ' + comp:<10} {mb:>8,.1f} {mb / raw_mb:>6.2f} {w:>8.3f} "
              f"{raw_mb / w:>11,.0f} {r:>7.3f} {raw_mb / r:>10,.0f} {u:>12.3f} "
              f"{100 * over:>8.0f}% {c * 1e3:>10.2f} {100 * c / u:>8.1f}% {rc:>11.3f} "
              f"{s * 1e3:>12.2f}")
        path.unlink()
    print(f"{'np.save':<10} {npy_mb:>8,.1f} {npy_mb / raw_mb:>6.2f} {w_np:>8.3f} "
          f"{raw_mb / w_np:>11,.0f} {r_np:>7.3f} {raw_mb / r_np:>10,.0f} {'-':>12} "
          f"{'-':>9} {'-':>10} {'-':>9} {'-':>11} {s_np * 1e3:>12.2f}")
    npy.unlink()


# ---------------------------------------------------------------------------------------------
# The mcap package's own reader against ours (same log, same output array)
# ---------------------------------------------------------------------------------------------

def read_mcap_package(path: Path, validate: bool, shape: tuple[int, ...],
                      start_ns: int | None = None, end_ns: int | None = None
                      ) -> tuple[float, np.ndarray]:
    """``make_reader(...).iter_messages`` of one topic, each message's float32 tail copied into a
    preallocated array (what a user of the mcap package writes; no layout checks)."""
    from mcap.reader import make_reader

    m = int(np.prod(shape[1:]))
    t = time.perf_counter()
    out = np.empty((shape[0], m), np.float32)
    n = 0
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=validate)
        for _, _, msg in reader.iter_messages(topics=["/wfs/phase"], starting_at=start_ns,
                                              ending_before=end_ns, log_time_order=False):
            out[n] = np.frombuffer(msg.data, "<f4", count=m, offset=len(msg.data) - 4 * m)
            n += 1
    return time.perf_counter() - t, out[:n]


def read_mcap_protobuf(path: Path, shape: tuple[int, ...]) -> tuple[float, np.ndarray]:
    """The fully standard path: mcap reader + protobuf classes built from the schema record."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    t = time.perf_counter()
    out = np.empty((shape[0], int(np.prod(shape[1:]))), np.float32)
    classes: dict[int, type] = {}
    n = 0
    with open(path, "rb") as f:
        for schema, _, msg in make_reader(f).iter_messages(topics=["/wfs/phase"],
                                                           log_time_order=False):
            cls = classes.get(schema.id)
            if cls is None:
                pool = descriptor_pool.DescriptorPool()
                for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(fd)
                cls = classes[schema.id] = message_factory.GetMessageClass(
                    pool.FindMessageTypeByName(schema.name))
            out[n] = np.frombuffer(cls.FromString(msg.data).data, "<f4")
            n += 1
    return time.perf_counter() - t, out[:n]


def _cpu(fn) -> float:
    t = time.process_time()
    fn()
    return time.process_time() - t


def mcap_package_table(n_pix: int, count: int, folder: Path) -> None:
    """Our reader against the mcap package's on the same log, in CPU seconds (both read in one
    thread, so CPU time compares them fairly on a shared machine); reads best of 5, interleaved;
    seeks median of 20."""
    x = frames_for(n_pix, count)
    print(f"\n## {count:,} frames of {n_pix} x {n_pix}: LogReader against the mcap package's "
          "reader (CPU s)")
    header = (f"{'log':<5} {'reader':<31} {'read s':>7} {'read MB/s':>10} {'x ours':>7} "
              f"{'read+crc s':>11} {'x ours':>7} {'seek 100 ms':>12} {'x ours':>7}")
    print(header)
    print("-" * len(header))
    for comp in ("zstd", "none"):
        path = folder / f"frames_pkg_{comp}.mcap"
        write_mcap(path, x, comp)
        _package_rows(comp, path, x)
        path.unlink()


def _package_rows(comp: str, path: Path, x: np.ndarray) -> None:
    """One log's rows: LogReader, mcap's reader, mcap's reader + protobuf decoding."""
    from telemetry_tools.log.reader import LogReader

    raw_mb = x.nbytes / 1e6
    want = x.reshape(len(x), -1).view(np.uint32)
    mid, shape = len(x) // 2, x.shape
    # the same array from every reader (checked once, outside the timings)
    assert np.array_equal(read_mcap_package(path, True, shape)[1].view(np.uint32), want)
    assert np.array_equal(read_mcap_protobuf(path, shape)[1].view(np.uint32), want)
    part = read_mcap_package(path, False, (100, *shape[1:]), mid * 1_000_000,
                             (mid + 100) * 1_000_000)[1]
    assert np.array_equal(part.view(np.uint32), want[mid:mid + 100])
    del part
    runs = {
        "ours": lambda: read_mcap(path, False),
        "ours crc": lambda: read_mcap(path, True),
        "pkg": lambda: read_mcap_package(path, False, shape),
        "pkg crc": lambda: read_mcap_package(path, True, shape),
        "protobuf": lambda: read_mcap_protobuf(path, shape),
    }
    best = dict.fromkeys(runs, float("inf"))
    for _ in range(5):
        for key, fn in runs.items():
            best[key] = min(best[key], _cpu(fn))

    def seek_ours() -> None:
        with LogReader(path) as r:
            r.read("/wfs/phase", mid, mid + 100)

    s_ours = statistics.median(_cpu(seek_ours) for _ in range(20))
    s_pkg = statistics.median(
        _cpu(lambda: read_mcap_package(path, False, (100, *shape[1:]), mid * 1_000_000,
                                       (mid + 100) * 1_000_000)) for _ in range(20))
    rows = [("LogReader.read (ours)", best["ours"], best["ours crc"], s_ours),
            ("mcap make_reader.iter_messages", best["pkg"], best["pkg crc"], s_pkg),
            ("mcap iter_messages + protobuf", best["protobuf"], None, None)]
    for name, r, rc, s in rows:
        rc_txt = (f"{rc:>11.3f} {rc / best['ours crc']:>7.2f}" if rc is not None
                  else f"{'-':>11} {'-':>7}")
        s_txt = (f"{s * 1e3:>12.2f} {s / s_ours:>7.2f}" if s is not None
                 else f"{'-':>12} {'-':>7}")
        print(f"{comp:<5} {name:<31} {r:>7.3f} {raw_mb / r:>10,.0f} "
              f"{r / best['ours']:>7.2f} {rc_txt} {s_txt}")


def ingest_table(folder: Path) -> None:
    from telemetry_tools.scenarios.frozen_flow import default_scenario_path, load_scenario
    from telemetry_tools.sim.frozen_flow import simulate

    sc = load_scenario(default_scenario_path())
    t = time.perf_counter()
    x = np.concatenate(list(simulate(sc)))
    sim = time.perf_counter() - t
    write = min(write_mcap(folder / "w.mcap", x, "zstd") for _ in range(2))
    del x
    out = folder / "telemetry.mcap"
    env = dict(os.environ, RERUN_ANALYTICS="off")
    walls = []
    for _ in range(3):
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "telemetry_tools", "ingest", "-o", str(out),
                        "--force", "-q"], check=True, env=env, cwd=folder,
                       stdout=subprocess.DEVNULL)
        walls.append(time.perf_counter() - t)
    size = out.stat().st_size / 1e6
    print(f"\n## tt ingest, default scenario ({sc.frames:,} frames of {sc.n_pix} x {sc.n_pix}, "
          f"zstd), {os.cpu_count()} cores")
    header = f"{'step':<44} {'s':>7}"
    print(header)
    print("-" * len(header))
    print(f"{'simulate alone (in process)':<44} {sim:>7.2f}")
    print(f"{'write alone (in process, frames in memory)':<44} {write:>7.2f}")
    print(f"{'tt ingest (fresh process, best of 3)':<44} {min(walls):>7.2f}")
    print(f"{'tt ingest (fresh process, worst of 3)':<44} {max(walls):>7.2f}")
    print(f"# {size:,.1f} MB written; target <= 10 s: "
          f"{'met' if max(walls) <= 10 else 'NOT met'} ({10 / min(walls):.1f}x margin)")


def _rchar() -> int:
    """Bytes this process has read through read() so far (Linux /proc/self/io; page cache too)."""
    with open("/proc/self/io") as fh:
        return next(int(v) for k, v in (line.split(":") for line in fh) if k == "rchar")


def window_table(n_pix: int, count: int, l: int, e: int, folder: Path) -> None:  # noqa: E741
    """``tt.replay`` of a ``l + e`` window of a ``count``-frame log: bytes read and time, against
    reading the whole log first (``tt.replay(tt.load(path))``, the naive baseline); the two
    replays must agree bit for bit."""
    import telemetry_tools as tt
    from telemetry_tools.log.reader import LogReader
    from telemetry_tools.playback.telemetry import load

    path = folder / "window.mcap"
    write_mcap(path, frames_for(n_pix, count), "zstd")
    size = path.stat().st_size
    kw = dict(l=l, n=5, eval_frames=e, focal=False, rrd=None)
    tt.replay(path, **(kw | {"l": 100, "eval_frames": 100}))  # imports done before counting
    rows = []
    for name, fn in (("whole log read first (naive)", lambda: tt.replay(tt.load(path), **kw)),
                     ("tt.replay(path): frames used only", lambda: tt.replay(path, **kw))):
        r0, t = _rchar(), time.perf_counter()
        res = fn()
        rows.append((name, len(res.frames), _rchar() - r0, time.perf_counter() - t, res))
    same = all(np.array_equal(rows[0][4].controllers[k].rms_nm, c.rms_nm)
               for k, c in rows[1][4].controllers.items())
    with LogReader(path) as r:
        load(r, stop=len(rows[1][4].frames))
        own = r.bytes_read
    print(f"\n## replay of a window (l = {l}, n = 5, eval = {e}) of a {count:,}-frame log of "
          f"{n_pix} x {n_pix} (zstd, {size / 1e6:,.1f} MB); bytes = /proc/self/io rchar")
    header = f"{'read':<36} {'frames':>8} {'MB read':>9} {'% of file':>10} {'s':>7} {'ratio':>6}"
    print(header)
    print("-" * len(header))
    for name, frames, nbytes, secs, _ in rows:
        print(f"{name:<36} {frames:>8,} {nbytes / 1e6:>9.1f} {100 * nbytes / size:>9.1f}% "
              f"{secs:>7.2f} {rows[0][3] / secs:>5.1f}x")
    print(f"# LogReader.bytes_read of that window: {own / 1e6:.1f} MB ({100 * own / size:.1f} % "
          f"of the file; target <= 25 %); results bit-equal: {'yes' if same else 'NO'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames, no end-to-end ingest")
    ap.add_argument("--window", action="store_true",
                    help="only the window replay (13 000 of 70 000 frames; bytes read)")
    args = ap.parse_args()
    import mcap

    from telemetry_tools import __version__

    print(f"# MCAP log: telemetry_tools {__version__}, mcap {getattr(mcap, '__version__', '?')}, "
          f"numpy {np.__version__}; MB/s of raw float32 frame bytes; warm page cache")
    folder = Path(tempfile.mkdtemp(prefix="tt-bench-log-"))
    try:
        if args.window:
            window_table(24, 70_000, 10_000, 3_000, folder)
        elif args.quick:
            table_for(24, 10_000, folder)
            window_table(24, 20_000, 3_000, 1_000, folder)
            mcap_package_table(24, 10_000, folder)
        else:
            table_for(24, 70_000, folder)
            table_for(48, 20_000, folder)
            mcap_package_table(24, 70_000, folder)
            mcap_package_table(48, 20_000, folder)
            window_table(24, 70_000, 10_000, 3_000, folder)
            ingest_table(folder)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    main()
