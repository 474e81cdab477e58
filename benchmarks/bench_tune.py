"""Benchmark ``tt tune``'s samplers against the paper's annealing on a finished 12 × 10 grid.

    python benchmarks/bench_tune.py [--grid GRID.csv] [--seeds 100] [--budget 120]

Without ``--grid`` a 12 × 10 grid (l = 1 000…16 000, n = 1…10) is computed once on a small
simulated log (12 px, r0 = 15 cm, 11 m/s, 20 000 frames). Every search then walks the same
grid through a :class:`TableScorer` (lookups), so the table measures search efficiency only.

For each sampler (TPE, GP, CMA-ES, random, and the paper's annealing at T = 119, step size 5)
and each seed, one search of ``--budget`` evaluations; the table gives, over the seeds, the
evaluations (trials, repeats included) and the distinct cells (filter builds) needed to come
within 0.1 nm of the grid's optimum and to hit it exactly: median, 90th percentile (of the
seeds that got there), and the fraction of seeds that got there within 10 evaluations and
within the budget. Random search (uniform cells with replacement) is the naive baseline.
GP needs PyTorch; without it the row says so.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SCENARIO = """name = "bench_tune"
type = "simulate"
n_pix = 12
rate = 1000.0
frames = 20000
lag = 2
seed = 7
[[layers]]
r0 = 0.15
speed = 11.0
"""


def first_hit(values: np.ndarray, target: float) -> int:
    """1-based index of the first value <= target (0 if none)."""
    hit = np.flatnonzero(values <= target)
    return int(hit[0]) + 1 if hit.size else 0


def searches(sampler: str, table, seeds: int, budget: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per seed: (scores of each evaluation, distinct cells after each evaluation)."""
    from telemetry_tools.search.anneal import Annealer
    from telemetry_tools.search.tune import run_tune

    out = []
    for s in range(seeds):
        if sampler == "anneal":
            walk = Annealer(table, 119.0, 5, seed=s).run(budget - 1).walk
            idx = [w.index for w in walk]
            vals = np.array([w.score for w in walk])
        else:
            res = run_tune(table, sampler, budget, seed=s, study_name=f"{sampler}-{s}")
            idx = [w.index for w in res.run.walk]
            vals = np.array([w.score for w in res.run.walk])
        seen: set = set()
        distinct = []
        for i in idx:
            seen.add(tuple(i))
            distinct.append(len(seen))
        out.append((vals, np.array(distinct)))
    return out


def stats(runs, target: float, budget: int) -> dict[str, float]:
    ev, bu = [], []
    for vals, distinct in runs:
        k = first_hit(np.minimum.accumulate(vals), target)
        ev.append(k)
        bu.append(distinct[k - 1] if k else 0)
    ev_a, bu_a = np.array(ev), np.array(bu)
    ok = ev_a > 0
    return {"median_eval": float(np.median(ev_a[ok])) if ok.any() else np.nan,
            "p90_eval": float(np.percentile(ev_a[ok], 90)) if ok.any() else np.nan,
            "median_builds": float(np.median(bu_a[ok])) if ok.any() else np.nan,
            "within10": float(np.mean(ok & (ev_a <= 10))), "within_budget": float(ok.mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--grid", default=None, help="a 12 × 10 grid table from tt grid")
    ap.add_argument("--seeds", type=int, default=100)
    ap.add_argument("--budget", type=int, default=120, help="evaluations per search")
    ap.add_argument("--tol", type=float, default=0.1)
    ap.add_argument("--save-grid", default=None, help="keep the computed grid here (CSV)")
    ap.add_argument("--samplers", default="tpe,gp,cmaes,random,anneal")
    args = ap.parse_args()

    from telemetry_tools.errors import TTError
    from telemetry_tools.search.scorers import TableScorer
    from telemetry_tools.search.tune import make_sampler
    from telemetry_tools.sinks.tables import read_table

    tmp = tempfile.TemporaryDirectory(prefix="bench_tune_")
    grid = args.grid
    if grid is None:
        d = Path(tmp.name)
        (d / "s.toml").write_text(SCENARIO, encoding="utf-8")
        tt = [sys.executable, "-m", "telemetry_tools"]
        t0 = time.perf_counter()
        subprocess.run([*tt, "ingest", str(d / "s.toml"), "-o", str(d / "s.mcap"), "-q"],
                       check=True)
        subprocess.run([*tt, "grid", str(d / "s.mcap"), "--l", "1000:16000:12", "--n", "1:10",
                        "-o", str(d / "g"), "-q", "--png", "", "--rrd", ""], check=True,
                       stdout=subprocess.DEVNULL)
        print(f"12 × 10 grid computed once in {time.perf_counter() - t0:.1f} s")
        grid = str(d / "g.csv")
        if args.save_grid:
            import shutil

            shutil.copy(grid, args.save_grid)
    df, _ = read_table(grid)
    table = TableScorer.from_frame(df)
    opt_cell, opt = table.optimum()
    print(f"grid {table.space.shape[0]} l × {table.space.shape[1]} n; optimum l = {opt_cell.l}, "
          f"n = {opt_cell.n}: {opt:.4f} nm; {np.sum(table.median <= opt + args.tol)} cells within "
          f"{args.tol:g} nm")
    print(f"{args.seeds} seeds × {args.budget} evaluations per sampler; evaluations = trials "
          "(repeats included), builds = distinct cells; median / p90 over the seeds that got "
          "there. Measured under load (shared 2-core machine).")
    head = (f"{'sampler':<10}{'target':<8}{'median eval':>12}{'p90 eval':>10}{'med builds':>11}"
            f"{'≤10 eval':>10}{'≤budget':>9}{'s/search':>10}")
    print(head)
    eps = 1e-9 * abs(opt)
    for name in [s.strip() for s in args.samplers.split(",")]:
        if name not in ("anneal",):
            try:
                make_sampler(name, 0)
            except TTError as exc:
                print(f"{name:<10}not run: {exc}")
                continue
        t0 = time.perf_counter()
        runs = searches(name, table, args.seeds, args.budget)
        per = (time.perf_counter() - t0) / args.seeds
        for label, target in ((f"{args.tol:g} nm", opt + args.tol + eps), ("exact", opt + eps)):
            s = stats(runs, target, args.budget)
            print(f"{name:<10}{label:<8}{s['median_eval']:>12.1f}{s['p90_eval']:>10.1f}"
                  f"{s['median_builds']:>11.1f}{s['within10']:>10.2f}{s['within_budget']:>9.2f}"
                  f"{per:>10.3f}")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
