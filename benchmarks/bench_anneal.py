"""Benchmark simulated annealing on a real grid: the paper's convergence table and its cost.

    python benchmarks/bench_anneal.py --grid GRID.csv [--runs 200] [--steps 400]
    python benchmarks/bench_anneal.py [--log LOG.mcap]      # computes the 12 × 10 grid first

GRID.csv is a table from ``tt grid`` (or ``benchmarks/bench_grid.py --save PREFIX``); without it
the default scenario's 12 × 10 grid (l = 5 000…60 000, n = 1…10) is computed first (minutes).

Prints:

1. the convergence table of ``--runs`` walks at the paper's settings (T = 119, step size 5): per
   step, the fraction of runs within 0.1 nm of the grid's best cell, at it exactly, and the mean
   number of distinct filter builds so far — next to the naive baseline measured in the same run,
   random search (uniform draws of cells with replacement, same seeds);
2. a small sweep of temperature × step size (fraction within 0.1 nm at step 10, exact at the
   last step, distinct builds);
3. the cost: walk steps per second over a table (lookups) and over a cached scorer, and, with
   ``--log``, one lazy walk on the log that builds filters as it goes (distinct builds and time)
   against the time of the full grid.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def random_search(table, runs: int, steps: int, seed: int) -> np.ndarray:
    """Best-so-far (runs, steps + 1) of uniform random cells (the naive baseline)."""
    flat = table.median.ravel()
    out = np.empty((runs, steps + 1))
    for r in range(runs):
        rng = np.random.default_rng(seed + r)
        out[r] = np.minimum.accumulate(flat[rng.integers(0, flat.size, steps + 1)])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--grid", default=None, help="grid table (CSV/Parquet from tt grid)")
    ap.add_argument("--log", default=None, help="log for the lazy walk (and the grid if no --grid)")
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--temp", type=float, default=119.0)
    ap.add_argument("--step-size", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tol", type=float, default=0.1)
    args = ap.parse_args()

    from telemetry_tools.search.anneal import anneal, anneal_runs, convergence
    from telemetry_tools.search.scorers import CachingScorer, FunctionScorer, TableScorer
    from telemetry_tools.sinks.tables import read_table

    tmp = tempfile.TemporaryDirectory(prefix="bench_anneal_")
    log = Path(args.log) if args.log else None
    t_grid = None
    if args.grid:
        df, params = read_table(args.grid)
        t_grid = params.get("grid_seconds")
    else:
        if log is None:
            log = Path(tmp.name) / "default.mcap"
            subprocess.run([sys.executable, "-m", "telemetry_tools", "ingest", "-o", str(log),
                            "--quiet"], check=True)
        prefix = Path(tmp.name) / "grid"
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "telemetry_tools", "grid", str(log), "--l",
                        "5000:60000:12", "--n", "1:10", "-o", str(prefix), "--quiet",
                        "--rrd", "", "--png", ""], check=True, stdout=subprocess.DEVNULL)
        t_grid = time.perf_counter() - t0
        df, params = read_table(f"{prefix}.csv")
    table = TableScorer.from_frame(df, params)
    space = table.space
    best_cell, best = table.optimum()
    v = np.sort(table.median.ravel())
    within = int(np.sum(v <= best + args.tol + 1e-9 * best))
    print(f"grid: {len(space.l)} l × {len(space.n)} n × {len(space.alpha)} alpha = {space.size} "
          f"cells from {params.get('log', args.grid)}; best l = {best_cell.l}, n = {best_cell.n}: "
          f"{best:.4f} nm; {within} cell(s) within {args.tol:g} nm of it; second best "
          f"{v[1]:.4f} nm\n")

    t0 = time.perf_counter()
    multi = anneal_runs(table, runs=args.runs, steps=args.steps, temp=args.temp,
                        step_size=args.step_size, seed=args.seed)
    t_runs = time.perf_counter() - t0
    conv = multi.convergence(tol=args.tol)
    rs = random_search(table, args.runs, args.steps, args.seed)
    rconv = convergence(rs, best, args.tol)
    print(f"{args.runs} annealing runs, T = {args.temp:g}, step size {args.step_size}, seeds "
          f"{args.seed}…{args.seed + args.runs - 1}  |  random search, same budget")
    print(f"{'step':>6}{'within ' + format(args.tol, 'g') + ' nm':>15}{'exact':>8}"
          f"{'builds':>8}  |{'within':>9}{'exact':>8}{'builds':>8}")
    for a, r in zip(conv.itertuples(index=False), rconv.itertuples(index=False), strict=True):
        # random search with replacement: distinct cells drawn so far, expected value
        rb = space.size * (1 - (1 - 1 / space.size) ** (a.step + 1))
        print(f"{a.step:>6}{a.within_tol:>15.3f}{a.exact:>8.3f}{a.mean_builds:>8.1f}  |"
              f"{r.within_tol:>9.3f}{r.exact:>8.3f}{rb:>8.1f}")
    fw = multi.first_within(args.tol)
    ok = fw[fw >= 0]
    print(f"first step within {args.tol:g} nm: median {np.median(ok) if ok.size else float('nan'):.0f}"
          f", 90th percentile {np.percentile(ok, 90) if ok.size else float('nan'):.0f} "
          f"({ok.size}/{args.runs} runs got there); exact at the end in "
          f"{conv['exact'].iloc[-1]:.1%} of runs")
    print("paper (r0 = 15 cm, 14 m/s grid, 1000 runs): within 0.1 nm in ≤ 10 steps, exact "
          "within 400\n")

    print(f"{'T':>8}{'step':>6}{'within@10':>11}{'exact@' + str(args.steps):>11}"
          f"{'builds@10':>11}{'builds@' + str(args.steps):>11}")
    for temp in (1.0, 10.0, 119.0, 1000.0):
        for step in (1, 2, 5):
            m = anneal_runs(table, runs=min(args.runs, 100), steps=args.steps, temp=temp,
                            step_size=step, seed=args.seed)
            c = m.convergence(tol=args.tol, at=(10, args.steps))
            c10, cl = c.iloc[0], c.iloc[-1]
            print(f"{temp:>8g}{step:>6}{c10.within_tol:>11.2f}{cl.exact:>11.2f}"
                  f"{c10.mean_builds:>11.1f}{cl.mean_builds:>11.1f}")

    steps_total = args.runs * args.steps
    fn = FunctionScorer(space, lambda c: float(table.median[space.index_of(c)]))
    t0 = time.perf_counter()
    for r in range(20):
        anneal(CachingScorer(fn), steps=args.steps, temp=args.temp, step_size=args.step_size,
               seed=args.seed + r)
    t_cached = time.perf_counter() - t0
    print(f"\ncost: {args.runs} × {args.steps} steps over the table in {t_runs:.2f} s "
          f"({steps_total / t_runs:,.0f} steps/s, lookups); through a cached scorer "
          f"{20 * args.steps / t_cached:,.0f} steps/s")
    if log is not None:
        from telemetry_tools.log.reader import LogReader
        from telemetry_tools.playback.telemetry import default_alpha, load
        from telemetry_tools.search.scorers import EOFScorer

        tel = load(LogReader(log))
        sc = EOFScorer(tel.X, space, lag=int(params.get("lag", 2)),
                       eval_frames=int(params.get("eval")) if params.get("eval") else None,
                       keep_series=False)
        assert abs(space.alpha[0] - default_alpha(tel.units)) < 1e-6 * space.alpha[0]
        cache = CachingScorer(sc)
        t0 = time.perf_counter()
        run = anneal(cache, steps=args.steps, temp=args.temp, step_size=args.step_size,
                     seed=args.seed)
        t_lazy = time.perf_counter() - t0
        same = run.best_score == table.median[space.index_of(run.best)] or abs(
            run.best_score / table.median[space.index_of(run.best)] - 1) < 1e-6
        print(f"lazy walk on {log.name}: {args.steps} steps, {cache.builds} distinct builds of "
              f"{space.size} cells, {t_lazy:.1f} s (covariance pass "
              f"{sc.timings_['accumulate']:.1f} s, builds + scoring {sc.timings_['score']:.1f} s)"
              f"; best l = {run.best.l}, n = {run.best.n}: {run.best_score:.4f} nm "
              f"({'equals' if same else 'DIFFERS from'} the grid's value)")
        if t_grid:
            print(f"full grid: {t_grid:.1f} s -> the lazy walk took {t_lazy / t_grid:.2f} × "
                  "the grid")
        print("(every step after the first few mostly revisits cells: the cache makes them free)")


if __name__ == "__main__":
    main()
