"""Benchmark the shared-work EOF grid against the naive formula applied cell by cell.

    python benchmarks/bench_grid.py [--log LOG.mcap] [--naive 5000:1,20000:4,60000:10]
                                    [--save PREFIX] [--quick]

On the default scenario (24 px, m = 448, 70 000 frames; made with ``tt ingest`` in a temporary
folder unless ``--log`` is given) it scores the 12 × 10 grid l = 5 000…60 000, n = 1…10
(α = 1 rad² at 500 nm, lag 2, start = n_max - 1, the same evaluation frames count for every cell)
three ways:

1. the grid: one streaming pass of lag covariances with a checkpoint at every l, one Cholesky
   factor per l serving every n, the evaluation frames scored for all n in one pass over them
   (running sums over ``z = L⁻¹ h`` or explicit filters, whichever needs fewer flops:
   :func:`telemetry_tools.control.filters.score_costs`) (:class:`telemetry_tools.search.scorers.EOFScorer`);
2. its single largest cell (l = 60 000, n = 10) through the same numerics on its own
   (:func:`telemetry_tools.control.eof.residual_rms`) — the grid's time over this is how many
   "largest cells" the whole grid costs;
3. the naive formula (form D, D Dᵀ, P Dᵀ, Cholesky, solve, form the evaluation histories,
   predict), timed per stage on a few cells and EXTRAPOLATED to the 120 cells: each stage's
   measured rate (flop/s, or bytes/s for forming D) times that stage's count in every cell.

It prints the expected flop counts next to the times and checks that the naive cells' medians
equal the grid's. It is a script, not a test; run it on an otherwise idle machine if you can.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

L_VALUES = tuple(range(5000, 60001, 5000))
N_VALUES = tuple(range(1, 11))


def make_default_log(folder: Path) -> Path:
    out = folder / "default.mcap"
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "telemetry_tools", "ingest", "-o", str(out),
                    "--quiet"], check=True)
    print(f"tt ingest (default scenario): {time.perf_counter() - t0:.1f} s -> {out}")
    return out


def naive_cell(X: np.ndarray, l: int, n: int, alpha: float, lag: int, start: int,  # noqa: E741
               E: int) -> tuple[np.ndarray, dict[str, float]]:
    """The paper's formula for one cell, stage by stage (forms D). Returns (rms, seconds)."""
    from scipy.linalg import cho_factor, cho_solve

    from telemetry_tools.control.covariance import history_matrix
    from telemetry_tools.control.metrics import rms

    t: dict[str, float] = {}
    c = time.perf_counter
    t0 = c()
    D = history_matrix(X, n, start, start + l)  # (N, l) float64
    P = np.asarray(X[start + lag:start + l + lag], dtype=np.float64).T  # (m, l)
    t["form D"] = c() - t0
    t0 = c()
    G = D @ D.T
    t["D Dᵀ"] = c() - t0
    t0 = c()
    B = P @ D.T
    t["P Dᵀ"] = c() - t0
    del D, P
    t0 = c()
    G[np.diag_indices_from(G)] += alpha
    fac = cho_factor(G, lower=True, overwrite_a=True, check_finite=False)
    t["Cholesky"] = c() - t0
    t0 = c()
    F = cho_solve(fac, B.T, check_finite=False).T
    t["solve F"] = c() - t0
    t0 = c()
    H = history_matrix(X, n, start + l, start + l + E)
    pred = (F @ H).T
    truth = np.asarray(X[start + l + lag:start + l + lag + E], dtype=np.float64)
    r = rms(truth - pred)
    t["predict"] = c() - t0
    return r, t


def naive_counts(m: int, l: int, n: int, E: int) -> dict[str, float]:  # noqa: E741
    """Expected work per stage of the naive cell (flops; bytes written for forming D)."""
    N = m * n
    return {"form D": 8.0 * N * l, "D Dᵀ": float(N) * N * l,  # numpy uses syrk for D @ D.T
            "P Dᵀ": 2.0 * m * N * l, "Cholesky": N ** 3 / 3.0, "solve F": 2.0 * m * N * N,
            "predict": 2.0 * m * N * E}


def score_counts(m: int, ns: tuple[int, ...], E: int, nl: int = 1) -> dict[str, float]:
    """Flops of scoring E frames for every n in ns, ``nl`` times, in the scheme the code picks."""
    from telemetry_tools.control.filters import score_costs

    c = score_costs(m, ns, E)
    top = m * max(ns)
    if c["filters"] < c["running"]:
        return {"F_n = G_n L_n⁻¹, each n (per l)": nl * sum(float(m) * (m * n) ** 2 for n in ns),
                "F_n h_n, eval, each n (per l)": nl * sum(2.0 * m * m * n * E for n in ns)}
    return {"z = L⁻¹ h, eval (per l)": nl * float(top) * top * E,
            "Σ_b G_b z_b, all n (per l)": nl * 2.0 * m * top * E}


def grid_counts(m: int, ls: tuple[int, ...], ns: tuple[int, ...], lag: int,
                E: int) -> dict[str, float]:
    """Expected flops of the shared path."""
    n_max = max(ns)
    K = n_max - 1 + lag
    N = m * n_max
    frames = max(ls) + K
    return {"stream lag covariances": frames * 2.0 * m * m * (K + 0.5),
            "assemble D Dᵀ (per l)": len(ls) * n_max * (n_max + 1) / 2 * 2.0 * (lag + n_max) * m * m,
            "Cholesky (per l)": len(ls) * N ** 3 / 3.0,
            "G = P Dᵀ L⁻ᵀ (per l)": len(ls) * float(m) * N * N,
            **score_counts(m, ns, E, len(ls))}


def ci_overhead(res: Any, space: Any, t_grid: float, draws: int = 1000) -> None:
    """Time the grid's confidence intervals (what ``tt grid`` adds by default) against the
    naive bootstrap: sort every resample of every cell (the same resamples' count)."""
    from telemetry_tools.control.bootstrap import block_length, resampled_medians
    from telemetry_tools.search.compare import cell_intervals

    cells = [s.cell for s in res.scores]
    series = [s.rms for s in res.scores]
    t0 = time.perf_counter()
    got = cell_intervals(space, cells, series, draws=draws, seed=0)
    t_ci = time.perf_counter() - t0
    t0 = time.perf_counter()
    for k, x in enumerate(series):
        resampled_medians(x, block_length(x), draws, np.random.default_rng([0, k]))
    t_naive = time.perf_counter() - t0
    E = len(series[0])
    print(f"\nconfidence intervals ({draws} circular-block resamples per cell, {E} frames, "
          f"blocks {int(got['ci_block'].min())}…{int(got['ci_block'].max())} frames):")
    print(f"{'what':<58}{'time s':>10}{'vs grid':>10}")
    print("-" * 78)
    print(f"{f'grid without intervals ({space.size} cells)':<58}{t_grid:>10.1f}{1:>9.2f}×")
    print(f"{'intervals + indistinguishable marks (tt: counting)':<58}{t_ci:>10.2f}"
          f"{t_ci / t_grid:>9.1%} ")
    print(f"{'naive: sort every resample of every cell (no marks)':<58}{t_naive:>10.2f}"
          f"{t_naive / t_grid:>9.1%} ")
    print(f"{'speed-up of the intervals over naive':<58}{t_naive / t_ci:>9.1f}×")
    print(f"cells indistinguishable from the optimum: {int(got['indistinguishable'].sum()) - 1}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--log", default=None, help="log to use (default: ingest the default scenario)")
    ap.add_argument("--naive", default="5000:1,20000:4,60000:10",
                    help="naive cells to time, l:n pairs")
    ap.add_argument("--quick", action="store_true", help="naive cells 5000:1,10000:3 only")
    ap.add_argument("--l", default="5000:60000:12", help="grid training lengths (tt grid syntax)")
    ap.add_argument("--n", default="1:10", help="grid history lengths")
    ap.add_argument("--save", default=None, metavar="PREFIX",
                    help="also write the grid table PREFIX.csv (for bench_anneal.py --grid)")
    args = ap.parse_args()

    from threadpoolctl import threadpool_info

    from telemetry_tools.control.eof import residual_rms
    from telemetry_tools.log.reader import LogReader
    from telemetry_tools.playback.telemetry import default_alpha, load
    from telemetry_tools.search.grid import parse_range, run_grid
    from telemetry_tools.search.scorers import EOFScorer
    from telemetry_tools.search.space import SearchSpace

    global L_VALUES, N_VALUES
    L_VALUES = parse_range(args.l, True, "l")
    N_VALUES = parse_range(args.n, True, "n")

    blas = [f"{i.get('internal_api')} {i.get('version')} ×{i.get('num_threads')}"
            for i in threadpool_info() if i.get("user_api") == "blas"]
    print(f"cores: {os.cpu_count()}, BLAS: {', '.join(blas)}; load average at start: "
          f"{os.getloadavg()[0]:.1f}")
    tmp = tempfile.TemporaryDirectory(prefix="bench_grid_")
    log = Path(args.log) if args.log else make_default_log(Path(tmp.name))
    t0 = time.perf_counter()
    tel = load(LogReader(log))
    X = tel.X
    T, m = X.shape
    lag = int(float(tel.metadata.get("telemetry_tools", {}).get("lag_frames", 2)))
    alpha = float(default_alpha(tel.units))
    print(f"log {log.name}: {T} frames × m = {m} points ({tel.channel}), read in "
          f"{time.perf_counter() - t0:.1f} s; lag {lag}, alpha {alpha:.1f} nm²")

    space = SearchSpace(L_VALUES, N_VALUES, (alpha,))
    sc = EOFScorer(X, space, lag=lag, keep_series=True)  # the series: for the CI table
    start, E = sc.split.start, sc.split.eval
    print(f"grid {len(L_VALUES)} l × {len(N_VALUES)} n = {space.size} cells; start {start}, "
          f"{E} evaluation frames per cell\n")

    t0 = time.perf_counter()
    res = run_grid(sc, ci_draws=0)  # the confidence intervals are timed on their own below
    t_grid = time.perf_counter() - t0

    t0 = time.perf_counter()
    big = residual_rms(X, max(L_VALUES), max(N_VALUES), alpha, lag, start, E)
    t_big = time.perf_counter() - t0
    big_grid = res.scores[-1]
    assert big_grid.cell.l == max(L_VALUES) and big_grid.cell.n == max(N_VALUES)

    cells = args.naive if not args.quick else "5000:1,10000:3"
    naive_cells = [tuple(int(v) for v in c.split(":")) for c in cells.split(",")]
    measured = []
    for (l, n) in naive_cells:  # noqa: E741
        r, st = naive_cell(X, l, n, alpha, lag, start, E)
        g = next(s for s in res.scores if s.cell.l == l and s.cell.n == n)
        measured.append(((l, n), st, float(np.median(r)), g.median))

    # -- tables ----------------------------------------------------------------------------------
    gc = grid_counts(m, L_VALUES, N_VALUES, lag, E)
    total_grid_flops = sum(gc.values())
    print("shared path, expected work:")
    for k, v in gc.items():
        print(f"  {k:<30}{v:>12.3g} flop")
    print(f"  {'total':<30}{total_grid_flops:>12.3g} flop\n")
    print(f"{'what':<44}{'time s':>10}{'expected flop':>16}{'GF/s':>8}")
    print("-" * 78)
    print(f"{f'grid, {space.size} cells (shared work)':<44}{t_grid:>10.1f}{total_grid_flops:>16.3g}"
          f"{total_grid_flops / t_grid / 1e9:>8.1f}")
    acc, scr = sc.timings_["accumulate"], sc.timings_["score"]
    print(f"{'  of which the streaming pass':<44}{acc:>10.1f}")
    print(f"{f'  of which factor + score ({len(L_VALUES)} l)':<44}{scr:>10.1f}")
    big_flops = (gc["stream lag covariances"] + (gc["Cholesky (per l)"] + gc["G = P Dᵀ L⁻ᵀ (per l)"])
                 / len(L_VALUES) + sum(score_counts(m, (max(N_VALUES),), E).values()))
    print(f"{f'largest cell alone (l={max(L_VALUES)}, n={max(N_VALUES)})':<44}{t_big:>10.1f}{big_flops:>16.3g}"
          f"{big_flops / t_big / 1e9:>8.1f}")
    print(f"{'grid time / largest cell time':<44}{t_grid / t_big:>10.2f}"
          f"{total_grid_flops / big_flops:>16.2f}   (flop ratio)")
    rel = abs(np.median(big) / big_grid.median - 1)
    print(f"  largest cell: grid {big_grid.median:.4f} nm, alone {np.median(big):.4f} nm "
          f"(rel diff {rel:.1e})\n")

    # naive: per-stage rates from the measured cells, extrapolated to every cell
    stages = list(naive_counts(m, 1, 1, 1))
    print("naive formula, measured cells (per stage, s):")
    print(f"{'cell':<14}" + "".join(f"{s:>10}" for s in stages) + f"{'total':>10}"
          f"{'median nm':>11}{'grid nm':>10}{'rel':>9}")
    for (l, n), st, med_naive, med_grid in measured:  # noqa: E741
        print(f"{f'l={l} n={n}':<14}" + "".join(f"{st[s]:>10.2f}" for s in stages)
              + f"{sum(st.values()):>10.1f}{med_naive:>11.4f}{med_grid:>10.4f}"
              f"{abs(med_naive / med_grid - 1):>9.1e}")
    rates = {}
    for s in stages:
        work = sum(naive_counts(m, cl, cn, E)[s] for (cl, cn), *_ in measured)
        secs = sum(st[s] for _, st, *_ in measured)
        rates[s] = work / max(secs, 1e-9)
    est = 0.0
    naive_flops = 0.0
    for c in space.cells():
        cnt = naive_counts(m, c.l, c.n, E)
        est += sum(cnt[s] / rates[s] for s in stages)
        naive_flops += sum(v for k, v in cnt.items() if k != "form D")
    big_cnt = naive_counts(m, max(L_VALUES), max(N_VALUES), E)
    big_naive = sum(big_cnt[s] / rates[s] for s in stages)
    print("  rates: " + ", ".join(f"{s} {rates[s] / 1e9:.1f} G{'B' if s == 'form D' else 'F'}/s"
                                  for s in stages))
    print(f"\n{f'naive, {space.size} cells (EXTRAPOLATED from the cells above)':<54}{est:>10.0f} s"
          f"{naive_flops:>14.3g} flop")
    print(f"{'naive, largest cell (extrapolated unless measured)':<54}{big_naive:>10.0f} s"
          f"{sum(v for k, v in big_cnt.items() if k != 'form D'):>14.3g} flop")
    print(f"{'grid (shared work)':<54}{t_grid:>10.1f} s{total_grid_flops:>14.3g} flop")
    print(f"{'speed-up of the grid over naive cell by cell':<54}{est / t_grid:>10.1f} ×"
          f"{naive_flops / total_grid_flops:>14.1f} × in flops")
    print(f"target: ≥ 10× and the whole grid ≤ 120 s on 2 cores -> "
          f"{'met' if est / t_grid >= 10 and t_grid <= 120 else 'NOT met'} "
          f"(load average now {os.getloadavg()[0]:.1f})")
    o = res.optimum
    print(f"\noptimum: l = {o['l']}, n = {o['n']}: median {o['median_nm']:.3f} nm")
    ci_overhead(res, space, t_grid)
    if args.save:
        from telemetry_tools.sinks.tables import write_csv

        write_csv(res.frame, f"{args.save}.csv", res.params, force=True)
        print(f"grid table: {args.save}.csv")


if __name__ == "__main__":
    main()
