"""Benchmark ``tt sweep`` on an embedded LocalCluster: speed-up, per-task overhead, and the
break-even between shipping lag covariances and recomputing them on the worker.

    python benchmarks/bench_sweep.py [--pix 16] [--frames 10000] [--l 2000:8000:4] [--n 1:8]

1. Four small simulated logs (``--pix`` px, ``--frames`` frames, different r0 and wind), the
   same grid on each: serial in one process (``tt grid``'s code, the naive baseline) against
   the sweep on 1 and on 2 worker processes (one BLAS thread each), per-log tasks and per-``l``
   tasks with shipped covariances. Target: 2 workers ≥ 1.7× faster than 1.
2. Per-task overhead: 400 no-op tasks, throughput (mapped) and round trip (one at a time).
3. Ship vs recompute: bytes of one ``l``'s lag sums ``8 (K+1) m²`` moved between two workers
   against accumulating them (``2 (K+1) m²`` flops per frame, one thread), for several ``m``;
   the break-even ``l`` above which shipping is cheaper.

The machine is shared: every figure is measured under load.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SCEN = """name = "b{k}"
type = "simulate"
n_pix = {pix}
rate = 1000.0
frames = {frames}
lag = 2
seed = {k}
[[layers]]
r0 = {r0}
speed = {v}
"""


def noop(x: int) -> int:
    return x


def make_array(m: int, k1: int) -> np.ndarray:
    return np.ones((k1, m, m))


def shape_of(a: np.ndarray) -> tuple:
    return a.shape


def move(client, addrs: list[str], m: int, k1: int) -> float:
    """Best of 5: make (k1, m, m) float64 on the first worker, use it on the second."""
    from distributed import wait

    best = np.inf
    for _ in range(5):
        a = client.submit(make_array, m, k1, workers=[addrs[0]], pure=False)
        wait(a)
        t0 = time.perf_counter()
        client.submit(shape_of, a, workers=[addrs[1]], pure=False).result()
        best = min(best, time.perf_counter() - t0)
        del a
    return best


def warm() -> None:
    """Import what a sweep task needs, so the first task does not pay for it."""
    import scipy.linalg  # noqa: F401

    import telemetry_tools.cli.grid  # noqa: F401
    import telemetry_tools.search.sweep  # noqa: F401


def accumulate_seconds(m: int, n: int, lag: int, frames: int) -> float:
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_limits

    from telemetry_tools.control.covariance import LagCovariances

    x = np.random.default_rng(0).standard_normal((frames + n - 1 + lag, m)).astype(np.float32)
    with threadpool_limits(1, user_api="blas"):
        best = np.inf
        for _ in range(2):
            t = time.perf_counter()
            acc = LagCovariances(m, n, lag)
            for s in range(0, x.shape[0], 4096):
                acc.update(x[s:s + 4096])
            acc.sums(copy=False)
            best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pix", type=int, default=16)
    ap.add_argument("--frames", type=int, default=10000)
    ap.add_argument("--l", default="2000:8000:4")
    ap.add_argument("--n", default="1:8")
    ap.add_argument("--tasks", type=int, default=400)
    ap.add_argument("--repeat", type=int, default=2, help="best of this many sweeps")
    args = ap.parse_args()

    from distributed import Client, wait

    from telemetry_tools.api import scorer as eof_scorer
    from telemetry_tools.cli import main as tt
    from telemetry_tools.search.grid import parse_range, run_grid
    from telemetry_tools.search.sweep import SweepSpec, local_cluster, run_sweep

    tmp = Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    logs = []
    for k, (r0, v) in enumerate(((0.10, 8.0), (0.15, 11.0), (0.20, 14.0), (0.12, 10.0))):
        (tmp / f"b{k}.toml").write_text(SCEN.format(k=k, pix=args.pix, frames=args.frames,
                                                    r0=r0, v=v), encoding="utf-8")
        assert tt(["ingest", str(tmp / f"b{k}.toml"), "-o", str(tmp / f"b{k}.mcap"), "-q"]) == 0
        logs.append(str(tmp / f"b{k}.mcap"))
    ls, ns = parse_range(args.l, True, "l"), parse_range(args.n, True, "n")
    spec = SweepSpec(ls, ns)
    print(f"4 logs: {args.pix} px, {args.frames} frames; grid {len(ls)} l × {len(ns)} n; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (shared machine)")

    # 1. serial baseline (one process, 1 BLAS thread, as a worker runs it)
    import scipy.linalg  # noqa: F401  (threadpoolctl limits only the BLAS already loaded)
    from threadpoolctl import threadpool_limits

    serial = np.inf
    with threadpool_limits(1, user_api="blas"):
        for _ in range(args.repeat):  # best of, as the sweeps below
            t0 = time.perf_counter()
            for log in logs:
                run_grid(eof_scorer(log, l=ls, n=ns, keep_series=False))
            serial = min(serial, time.perf_counter() - t0)
    print(f"serial baseline: {serial:.1f} s")
    sys.stdout.flush()
    rows = [("serial, 1 process", serial)]
    times = {}
    for w in (1, 2):
        cluster = local_cluster(w)
        client = Client(cluster)
        client.run(warm)
        for split, cov in (("log", "auto"), ("l", "ship")):
            dt = np.inf
            for _ in range(args.repeat):  # best of: the least disturbed run
                t0 = time.perf_counter()
                run_sweep(logs, spec, client, tmp / f"cells_{w}_{split}", split=split,
                          covariances=cov, force=True)
                dt = min(dt, time.perf_counter() - t0)
            times[(w, split)] = dt
            rows.append((f"sweep, {w} worker{'s' if w > 1 else ''}, {split} tasks"
                         + (f" ({cov})" if split == "l" else ""), dt))
        if w == 2:
            # 2. per-task overhead
            client.run(noop, 0)
            t0 = time.perf_counter()
            wait(client.map(noop, range(args.tasks), pure=False))
            thr = (time.perf_counter() - t0) / args.tasks
            t0 = time.perf_counter()
            for i in range(50):
                client.submit(noop, i, pure=False).result()
            rtt = (time.perf_counter() - t0) / 50
            # 3. ship: move (K+1) m² float64 from one worker to the other
            addrs = sorted(client.scheduler_info()["workers"])
            k1 = max(ns) + 2  # K + 1 = n_max - 1 + lag + 1
            ship = {}
            base = move(client, addrs, 1, k1)  # the same hops with 80 bytes: no transfer
            for m in (112, 448, 1024):
                ship[m] = max(move(client, addrs, m, k1) - base, 1e-6)
        client.close()
        cluster.close()

    print("\n1. the same grid on 4 logs")
    print(f"{'run':<44}{'seconds':>9}{'vs serial':>11}")
    for name, dt in rows:
        print(f"{name:<44}{dt:>9.2f}{serial / dt:>10.2f}×")
    for split in ("log", "l"):
        print(f"speed-up 2 vs 1 worker, {split} tasks: "
              f"{times[(1, split)] / times[(2, split)]:.2f}× (target ≥ 1.7×)")
    print(f"\n2. per-task overhead (2 workers): {thr * 1e3:.2f} ms per task mapped "
          f"({args.tasks} no-op tasks), {rtt * 1e3:.2f} ms round trip one at a time")
    print("\n3. ship one l's lag sums between workers vs recompute them (1 BLAS thread), "
          f"n_max = {max(ns)}, lag 2")
    print(f"{'m':>6}{'MB':>9}{'ship s':>9}{'MB/s':>8}{'acc s/1000 fr':>15}{'GFLOP/s':>9}"
          f"{'break-even l':>14}")
    for m, ts in ship.items():
        size = 8.0 * k1 * m * m
        acc = accumulate_seconds(m, max(ns), 2, 2000) / 2.0
        flops = 2.0 * k1 * m * m * 1000 / acc
        print(f"{m:>6}{size / 1e6:>9.1f}{ts:>9.3f}{size / ts / 1e6:>8.0f}{acc:>15.3f}"
              f"{flops / 1e9:>9.2f}{ts / acc * 1000:>14.0f}")
    print("shipping is cheaper than recomputing for l above the break-even; "
          "search/sweep.py's SHIP_BYTES_PER_S and ACCUMULATE_FLOPS hold these measurements")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
