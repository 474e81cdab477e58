"""Benchmark: the paper-size grid (48 px, m = 1 804, l = 6 000…60 000 × n = 1…10, E = 10 000).

    python benchmarks/bench_paper_grid.py            # two l-slices (l = 54 000, 60 000), extrapolated
    python benchmarks/bench_paper_grid.py --full     # the whole 10 × 10 grid, measured
    python benchmarks/bench_paper_grid.py --quick    # small sizes (a smoke run of the script)
    python benchmarks/bench_paper_grid.py --l 60000  # one l-slice (the paper's largest l)

Frames of the paper scenario ``sample_data/paper_r0-15cm_v11.toml`` are simulated in memory (no
log: the grid's own stages are timed, not the reader). The grid runs through
:class:`telemetry_tools.search.scorers.EOFScorer` and :func:`telemetry_tools.search.grid.run_grid`,
exactly what ``tt grid LOG --l 6000:60000:10 --n 1:10 --eval 10000`` runs, and prints each stage's
seconds next to its flop count (``benchmarks/bench_grid.py``'s counts) and its rate against a
float64 GEMM measured in the same run. A slice's per-``l`` stages (assemble, factor, project,
evaluate) cost the same for every ``l``, so the full grid is extrapolated as one pass to the
largest ``l``, the first slice's stages once (it faults in the reused buffers) and the second
slice's nine times (labelled EXTRAPOLATED). The grid keeps its large arrays (gram, ``P Dᵀ``,
scoring and stream work arrays, the lag sums it scores) from one ``l`` to the next; the last
table line times filling one ``l``'s former new arrays fresh against kept ones, in this run
(fresh pages are slow to fault in on the 2-core VM). The naive baseline is
the per-cell formula (form ``D``, ``D Dᵀ``, ``P Dᵀ``, Cholesky, solve, predict) counted for all
100 cells at the GEMM rate of this run (a model: one naive cell at l = 60 000, n = 10 would form an
8.7 GB ``D``).

Scoring precision (``--precision``, default the grid's float32): after the grid, the filters of
its largest ``l`` (kept by the scorer) score the same evaluation frames for every ``n`` once in
float64 and once in float32, in this run: a table of flops, seconds, GFLOP/s and the ratio, and
the largest relative difference of the medians (the bound ``tests/test_precision.py`` asserts).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import gemm_seconds  # noqa: E402
from bench_grid import grid_counts, naive_counts  # noqa: E402

RAD2_NM2 = (500.0 / (2 * np.pi)) ** 2
PAPER_L = tuple(range(6000, 60001, 6000))
PAPER_N = tuple(range(1, 11))


def gemm_rate(size: int) -> float:
    return 2.0 * size ** 3 / gemm_seconds(size)


def frames(n_pix: int | None, count: int) -> np.ndarray:
    from importlib.resources import files

    from telemetry_tools.optics.pupil import circular_mask
    from telemetry_tools.scenarios.frozen_flow import load_scenario
    from telemetry_tools.sim.frozen_flow import simulate

    sc = load_scenario(files("telemetry_tools.sample_data") / "paper_r0-15cm_v11.toml")
    sc = sc.replace(frames=count) if n_pix is None else sc.replace(frames=count, n_pix=n_pix)
    mask = circular_mask(sc.n_pix, sc.obstruction)
    return np.concatenate([blk[:, mask] for blk in simulate(sc)])


def per_l_arrays(m: int, n_max: int, lag: int, chunk: int = 1024,
                 step: int = 4096) -> list[tuple[int, int]]:
    """Shapes of the float64 arrays that each ``l`` of the grid used to allocate afresh: the
    copied lag sums, ``P Dᵀ``, the scoring's history / projection / residual arrays and the
    stream's work array (about two flushes per 6 000-frame stretch)."""
    K = n_max - 1 + lag
    return [((K + 1) * m, m), (m, m * n_max), (chunk, m * n_max), (chunk, m), (chunk, m),
            (step + K, m), (step + K, m)]


def fresh_vs_reused(shapes: list[tuple[int, int]], rounds: int = 2,
                    pause: float = 5.0) -> tuple[float, float, float]:
    """Seconds to fill one ``l``'s arrays when each is new (the old way) and when they are
    kept from the previous ``l`` (the new way), measured here; and their GB. Between rounds
    the fresh arrays are freed and the run pauses, as a grid does between two ``l`` (on the
    2-core VM freed memory goes back to the host and faulting it in again is what costs)."""
    gb = sum(r * c for r, c in shapes) * 8 / 1e9
    fresh = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        arrays = [np.empty(sh) for sh in shapes]
        for a in arrays:
            a.fill(1.0)
        fresh.append(time.perf_counter() - t0)
        del arrays
        time.sleep(pause)
    kept = [np.empty(sh) for sh in shapes]
    for a in kept:
        a.fill(1.0)
    t0 = time.perf_counter()
    for a in kept:
        a.fill(2.0)
    return min(fresh), time.perf_counter() - t0, gb


def precision_table(sc: object, X: np.ndarray, ns: tuple[int, ...], E: int, m: int,
                    rate: float) -> None:
    """The evaluate stage of the grid's largest ``l`` in float64 and in float32, same filters,
    same frames, this run; and how far the medians moved."""
    ff = sc.last_filters_  # type: ignore[attr-defined]
    if ff is None or ff.method_ != "cholesky":
        print("\n(no Cholesky filters kept: precision comparison skipped)")
        return
    t0 = sc.split.start + ff.l  # type: ignore[attr-defined]
    N = m * max(ns)
    flop = float(N) * N * E + 2.0 * m * N * E  # z = L⁻¹ h, then Σ_b G_b z_b
    got = {}
    for p in ("float64", "float32"):
        ff.precision = p
        t = time.perf_counter()
        out = ff.residual_rms(X, t0, E, ns, scheme="running")
        got[p] = (time.perf_counter() - t, {n: float(np.median(r)) for n, r in out.items()})
        if p == "float32":
            check = ff.float32_check_
    ff.precision = sc.precision  # type: ignore[attr-defined]
    print(f"\nevaluate every n at l = {ff.l} (N = {N}, E = {E}), same filters and frames, "
          "this run:")
    print(f"{'precision':<12}{'flop':>10}{'seconds':>9}{'GFLOP/s':>9}{'of f64 GEMM':>13}"
          f"{'ratio':>7}")
    s64 = got["float64"][0]
    for p, (s, _) in got.items():
        print(f"{p:<12}{flop:>10.3g}{s:>9.1f}{flop / s / 1e9:>9.1f}{flop / s / rate:>13.0%}"
              f"{s64 / s:>7.2f}")
    rel = {n: abs(got["float32"][1][n] - got["float64"][1][n]) / got["float64"][1][n]
           for n in ns}
    worst = max(rel, key=rel.get)  # type: ignore[arg-type]
    print(f"medians float32 vs float64: largest relative difference {rel[worst]:.2e} at "
          f"n = {worst} (median {got['float64'][1][worst]:.4f} nm; bound 1e-4)")
    print(f"(float32 includes its float64 check of the first {check['frames']} frames: median "
          f"per-frame change {check['deviation']:.2e} at n = {check['n']}, allowed "
          f"{check['tol']:g}; {'passed' if ff.precision_used_ == 'float32' else 'FELL BACK'})")
    from telemetry_tools.control.linalg import largest_from_factor

    lam = largest_from_factor(ff.L, ff.alpha_)
    print(f"conditioning of these equations: λ_max(D Dᵀ) = {lam:.3e}, λ_max / α = "
          f"{lam / ff.alpha_:.3e} (tests/test_precision.py checks its case is at least as "
          "ill-conditioned)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="run the whole 10 × 10 grid")
    ap.add_argument("--l", default="54000,60000",
                    help="the l of the slices (default 54000,60000: the second shows the "
                    "steady per-l cost)")
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    ap.add_argument("--precision", choices=["float32", "float64"], default="float32",
                    help="the grid's scoring precision (default float32, as tt grid)")
    a = ap.parse_args()

    from telemetry_tools.control.filters import score_costs
    from telemetry_tools.search.grid import run_grid
    from telemetry_tools.search.scorers import EOFScorer
    from telemetry_tools.search.space import SearchSpace

    ls_full, ns, E, n_pix, lag = PAPER_L, PAPER_N, 10_000, None, 2
    if a.quick:
        ls_full, ns, E, n_pix = (1000, 2000), (1, 2, 3), 1000, 12
    ls = ls_full if a.full else (tuple(int(v) for v in a.l.split(",")) if not a.quick
                                 else ls_full)
    T = max(ns) - 1 + max(ls) + lag + E
    print(f"# paper-size grid benchmark: {'full grid' if a.full else 'l-slices'}, "
          f"l = {ls}, n = {ns[0]}…{ns[-1]}, E = {E}, lag {lag}, α = 1 rad²")
    print(f"# machine: {os.cpu_count()} cores; other work may be running at the same time "
          f"(load average {os.getloadavg()[0]:.1f})")
    t0 = time.perf_counter()
    X = frames(n_pix, T)
    m = X.shape[1]
    print(f"# simulated {T} frames of m = {m} points in {time.perf_counter() - t0:.0f} s")
    rate = gemm_rate(800 if a.quick else 4000)
    print(f"# float64 GEMM (square, this run): {rate / 1e9:.1f} GFLOP/s", flush=True)

    space = SearchSpace(ls, ns, (RAD2_NM2,))
    sc = EOFScorer(X, space, lag=lag, eval_frames=E, precision=a.precision)
    t0 = time.perf_counter()
    res = run_grid(sc)
    wall = time.perf_counter() - t0
    tm = sc.timings_
    cnt = grid_counts(m, ls, ns, lag, E)
    per_l_score = sum(v for k, v in cnt.items() if "eval" in k or "Σ_b" in k or "F_n" in k)
    stages = [  # (name, seconds, flops, scales with the number of l)
        ("stream lag covariances", tm["accumulate"], cnt["stream lag covariances"], False),
        ("assemble D Dᵀ, P Dᵀ", tm.get("assemble", 0.0), cnt["assemble D Dᵀ (per l)"], True),
        ("Cholesky (blocked)", tm.get("factor", 0.0), cnt["Cholesky (per l)"], True),
        ("G = P Dᵀ L⁻ᵀ", tm.get("project", 0.0), cnt["G = P Dᵀ L⁻ᵀ (per l)"], True),
        ("evaluate every n", tm.get("evaluate", 0.0), per_l_score, True),
    ]
    scheme = "filters" if (lambda c: c["filters"] < c["running"])(score_costs(m, ns, E)) \
        else "running"
    print(f"\n{'stage':<24}{'seconds':>9}{'flop':>10}{'GFLOP/s':>9}{'of GEMM':>9}")
    for name, s, f, _ in stages:
        print(f"{name:<24}{s:>9.1f}{f:>10.2g}{f / max(s, 1e-9) / 1e9:>9.1f}"
              f"{f / max(s, 1e-9) / rate:>9.0%}")
    other = wall - sum(s for _, s, _, _ in stages)
    print(f"{'other (hold, tables)':<24}{other:>9.1f}")
    print(f"{'grid wall':<24}{wall:>9.1f}   (scoring scheme: {scheme}, precision "
          f"{a.precision})")
    by_l = sc.timings_by_l_
    print("\nper l: " + "; ".join(f"l = {l_}: " + ", ".join(f"{k_} {v:.1f} s" for k_, v in
                                                           t_.items())
                                  for l_, t_ in sorted(by_l.items())))
    if not a.full:
        first, steady = by_l[min(by_l)], by_l[max(by_l)]
        stream_full = tm["accumulate"] * (max(ls_full) + max(ns) + lag) / (max(ls) + max(ns)
                                                                          + lag)
        est = (stream_full + sum(first.values()) + (len(ls_full) - 1) * sum(steady.values())
               + len(ls_full) / len(ls) * other)
        print(f"full {len(ls_full)} × {len(ns)} grid EXTRAPOLATED from these slices: "
              f"{est:.0f} s = {est / 60:.1f} min (target ≤ 10 min on 2 idle cores)")
    else:
        est = wall
    naive = sum(sum(v for k_, v in naive_counts(m, l_, n_, E).items() if k_ != "form D")
                for l_ in ls_full for n_ in ns) / rate
    print(f"naive per-cell formula, all {len(ls_full) * len(ns)} cells at this run's GEMM rate "
          f"(MODEL): {naive:.0f} s = {naive / 3600:.2f} h; ratio {naive / est:.1f}×")
    opt = res.optimum
    print(f"optimum of the cells run: l = {opt['l']}, n = {opt['n']}, "
          f"median {opt['median_nm']:.3f} nm")
    precision_table(sc, X, ns, E, m, rate)
    fresh, kept, gb = fresh_vs_reused(per_l_arrays(m, max(ns), lag))
    print(f"\nper-l arrays ({gb:.2f} GB: lag-sum copy, P Dᵀ, scoring and stream work arrays), "
          f"this run: new each l (old way) {fresh:.2f} s, kept across l (new way) {kept:.2f} s "
          f"per l; × {len(ls_full) - 1} later l: {(fresh - kept) * (len(ls_full) - 1):.0f} s "
          f"saved ({fresh / max(kept, 1e-9):.0f}×)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
