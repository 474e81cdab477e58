"""The paper's six heat maps (Fowler et al., EOF hyper-parameters, Figures 3 and 4) and their optima.

    python examples/paper_grids.py [--out paper_grids] [--l 20000,40000,60000] [--n 1:6]
                                   [--logs DIR] [--reuse]
                                   [--eval 10000] [--only r0-15cm_v11,...] [--quick] [--full]

``--full`` is the paper-size grid: ``--l 6000:60000:10 --n 1:10 --eval 10000`` (to time one
scenario: ``--full --only r0-15cm_v11``). Every grid prints its time per stage (stream, assemble,
factor, project, evaluate) next to its flop count and rate.

``--quick`` (as CI runs it, ``tests/test_examples.py``) shrinks every scenario to 8 px and
6 000 frames and the grid to l = 2 000 / 4 000, n = 1…2, 1 000 evaluation frames: the same
steps in seconds, not the paper's numbers.

For each shipped paper scenario (``sample_data/paper_*.toml``: one Kolmogorov frozen-flow layer,
10 m pupil at 48 × 48 px, 1 kHz, lag 2, piston / tip / tilt removed, no noise) it runs through the
Python API (``tt.ingest``, ``tt.grid``) what a user would type::

    tt ingest sample_data/paper_r0-15cm_v11.toml -o OUT/paper_r0-15cm_v11.mcap
    tt grid OUT/paper_r0-15cm_v11.mcap --l 20000,40000,60000 --n 1:6 --eval 10000 \\
        -o OUT/paper_r0-15cm_v11

(each grid writes CSV, Parquet, a heat map PNG and a rerun recording), then draws the paper's two
three-panel figures from the tables — ``OUT/fig3_same_speed.png`` (r0 = 10 / 15 / 20 cm at
11 m/s) and ``OUT/fig4_same_r0.png`` (7 / 11 / 14 m/s at r0 = 15 cm; the r0 = 15 cm, 11 m/s map is
in both, so five grids make six panels) — and prints the optimum table (best l, best n per
scenario).

Cost (printed before the run for the chosen grid and for the paper-size one): 48 px means
m = 1 804 points, so n = 10 is N = m·n = 18 040 unknowns per output. Per l the grid needs one
Cholesky (N³/3 = 2·10¹² flop at n = 10), ``P Dᵀ L⁻ᵀ`` (m·N², 6·10¹¹) and the scoring of 10 000
evaluation frames for every n (N²·E + 2·m·N·E ≈ 4·10¹² flop), plus one streaming pass of lag
covariances per scenario (≈ 4·10¹² flop). Every stage runs on both cores at any N (the blocked
Cholesky and triangular solves of ``control.linalg``; before, BLAS ran on one thread above
N = 12 000). The paper-size grid (10 l × n = 1…10) is ≈ 7·10¹³ flop per scenario; the estimate
printed uses per-stage rates measured by ``benchmarks/bench_paper_grid.py`` (``STAGE_RATES``).
The default here is a
reduced grid that still answers both questions — l = 20 000 / 40 000 / 60 000 (is the largest
l always best?) and n = 1…6 (where is the best n, and does it move with r0 and wind speed?):
≈ 10¹³ flop per scenario, about 5 minutes each on two idle cores. Logs are ≈ 0.5 GB each.

On these noise-free logs every scenario's best cell on that grid is l = 60 000 and the largest n,
so a second stage extends n at the largest l only, reusing the logs::

    python examples/paper_grids.py --out paper_n8 --logs paper_grids --l 60000 --n 1:8 --reuse

(N = 14 432, ≈ 8·10¹² flop, 2–5 minutes per scenario) and prints the RMS-vs-n curves at
l = 60 000 side by side. Measured (Dec 2026): the best n is still the largest one in every
scenario (7 m/s too, up to n = 10), but the curves differ with wind speed — at 7 m/s the gain
from n = 5 to 8 is 1.5 %, at 14 m/s 27 % and growing — while across r0 at 11 m/s they are
scaled copies (ratio ≈ (r0 ratio)^(5/6) at every n), so on noise-free frozen flow the best n
does not move with r0 here.
"""

from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path

import telemetry_tools as tt

REPO = Path(__file__).resolve().parents[1]
SAME_SPEED = ("r0-10cm_v11", "r0-15cm_v11", "r0-20cm_v11")  # Figure 3: 11 m/s
SAME_R0 = ("r0-15cm_v7", "r0-15cm_v11", "r0-15cm_v14")  # Figure 4: r0 = 15 cm


def quick_scenario(toml: Path, out: Path) -> Path:
    """A copy of the scenario at 8 px and 6 000 frames (same seed, layer and lag)."""
    text = toml.read_text(encoding="utf-8")
    text = re.sub(r"(?m)^n_pix = .*$", "n_pix = 8", text)
    text = re.sub(r"(?m)^frames = .*$", "frames = 6000", text)
    path = out / f"quick_{toml.name}"
    path.write_text(text, encoding="utf-8")
    return path


def stage_flops(m: int, ls: list[int], ns: list[int], E: int,
                lag: int = 2) -> dict[str, float]:
    """Flops of each stage of one ``tt grid`` run (the keys of ``EOFScorer.timings_``)."""
    from telemetry_tools.control.filters import score_costs

    n_max = max(ns)
    K, N = n_max - 1 + lag, m * n_max
    c = score_costs(m, ns, E)
    if c["filters"] < c["running"]:
        score = sum(m * (m * n) ** 2 + 2.0 * m * m * n * E for n in ns)
    else:
        score = N * N * E + 2.0 * m * N * E
    return {"accumulate": (max(ls) + K) * 2.0 * m * m * (K + 0.5),
            "factor": len(ls) * N ** 3 / 3.0, "project": len(ls) * float(m) * N * N,
            "evaluate": len(ls) * score}


def grid_flops(m: int, ls: list[int], ns: list[int], E: int, lag: int = 2) -> float:
    """Expected flops of one ``tt grid`` run (the same counts as ``benchmarks/bench_grid.py``)."""
    return sum(stage_flops(m, ls, ns, E, lag).values())


#: GFLOP/s per stage measured with ``benchmarks/bench_paper_grid.py`` (l = 54 000 and 60 000,
#: n = 1…10, 48 px, E = 10 000) on the shared 2-core machine UNDER LOAD (Dec 2026, load
#: average ≈ 10, a square float64 GEMM at 32 GF/s in the same run; an idle machine is several
#: times faster: the accumulation ran at 138 GF/s there): the estimate is an upper bound.
#: The rest (assembling the equations, about 20 s per l under load) is not counted.
STAGE_RATES = {"accumulate": 29.9, "factor": 23.8, "project": 30.8, "evaluate": 22.6}


def estimate(ls: list[int], ns: list[int], E: int, scenarios: int) -> None:
    """Print the flop count and a time from the measured per-stage rates (``STAGE_RATES``)."""
    m = 1804
    for what, a, b in (("this run", ls, ns),
                       ("paper-size grid", list(range(6000, 60001, 6000)), list(range(1, 11)))):
        st = stage_flops(m, a, b, E)
        f = sum(st.values())
        sec = sum(v / (STAGE_RATES[k] * 1e9) for k, v in st.items())
        print(f"cost estimate, {what}: {len(a)} l × {len(b)} n: {f:.2g} flop per scenario, "
              f"≈ {sec / 60:.0f} min each at the measured stage rates "
              f"({f / sec / 1e9:.0f} GF/s overall), ≈ {scenarios * sec / 60:.0f} min for "
              f"{scenarios} logs", flush=True)


def print_stages(timings: dict[str, float], ls: list[int], ns: list[int], E: int) -> None:
    """Seconds, flops and rate of each stage of one grid (``timings_s`` of its params)."""
    st = stage_flops(1804, ls, ns, E)
    for k in ("accumulate", "assemble", "factor", "project", "evaluate"):
        if k in timings:
            f = st.get(k)
            rate = f"{f:9.2g} flop {f / max(timings[k], 1e-9) / 1e9:6.1f} GF/s" if f else ""
            print(f"    {k:<11}{timings[k]:8.1f} s  {rate}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="paper_grids", help="folder for logs, tables and figures")
    ap.add_argument("--logs", default=None,
                    help="folder of the logs (default --out): reuse the logs of another run")
    ap.add_argument("--l", default="20000,40000,60000", help="training lengths (tt grid syntax)")
    ap.add_argument("--n", default="1:6", help="history lengths (tt grid syntax)")
    ap.add_argument("--eval", default="10000", help="evaluation frames per cell (the paper: 10 000)")
    ap.add_argument("--only", default=None, help="comma list of scenarios (e.g. r0-15cm_v11)")
    ap.add_argument("--quick", action="store_true",
                    help="small scenarios and grid (seconds; as CI runs it)")
    ap.add_argument("--full", action="store_true",
                    help="the paper-size grid: --l 6000:60000:10 --n 1:10 --eval 10000")
    ap.add_argument("--reuse", action="store_true",
                    help="use OUT/paper_NAME.json from an earlier run with the same grid instead "
                    "of recomputing (to run the scenarios one at a time, then assemble)")
    args = ap.parse_args()
    if args.quick:
        args.l, args.n, args.eval = "2000,4000", "1:2", "1000"
    elif args.full:
        args.l, args.n, args.eval = "6000:60000:10", "1:10", "10000"

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = sorted({*SAME_SPEED, *SAME_R0})
    if args.only:
        names = [s.strip() for s in args.only.split(",")]
    from telemetry_tools.search.grid import parse_range

    estimate(list(parse_range(args.l, True, "l")), list(parse_range(args.n, True, "n")),
             int(args.eval), len(names))
    rows = []
    for name in names:
        toml = REPO / "sample_data" / f"paper_{name}.toml"
        log = Path(args.logs or out) / f"paper_{name}.mcap"
        t0 = time.perf_counter()
        if args.quick:
            toml = quick_scenario(toml, out)
            log = out / f"quick_{name}.mcap"
        if not log.exists():
            print(f"tt.ingest({toml.name!r}, {log.name!r})", flush=True)
            tt.ingest(toml, log)
        t_ingest = time.perf_counter() - t0
        saved = out / f"paper_{name}.json"
        res = json.loads(saved.read_text()) if args.reuse and saved.exists() else None
        if res is not None and res.get("grid_args") != [args.l, args.n, args.eval]:
            res = None  # an earlier run of another grid
        if res is None:
            t0 = time.perf_counter()
            print(f"tt.grid({log.name!r}, l={args.l!r}, n={args.n!r}, "
                  f"eval_frames={args.eval})", flush=True)
            g = tt.grid(log, l=args.l, n=args.n, eval_frames=int(args.eval),
                        out=out / f"paper_{name}", force=True)
            res = g.to_dict()
            res["grid_args"] = [args.l, args.n, args.eval]
            res["wall_seconds"] = time.perf_counter() - t0
            saved.write_text(json.dumps(res))
        else:
            print(f"  reusing {saved}", flush=True)
        if not args.quick and "timings_s" in res.get("params", {}):
            print_stages(res["params"]["timings_s"], list(parse_range(args.l, True, "l")),
                         list(parse_range(args.n, True, "n")), int(args.eval))
        t_grid = res["wall_seconds"]
        o = res["optimum"]
        cells = res["cells"]
        # the best n at the largest l, and the best l for each n (the paper: always the largest)
        l_max = max(c["l"] for c in cells)
        best_l_per_n = {}
        for n in sorted({c["n"] for c in cells}):
            col = [c for c in cells if c["n"] == n]
            best_l_per_n[n] = min(col, key=lambda c: c["median_nm"])["l"]
        at_lmax = {c["n"]: c["median_nm"] for c in cells if c["l"] == l_max}
        rows.append({"scenario": name, "best_l": o["l"], "best_n": o["n"], "at_lmax": at_lmax,
                     "median_nm": o["median_nm"], "l_max": l_max,
                     "best_l_is_largest_for_every_n": all(v == l_max
                                                          for v in best_l_per_n.values()),
                     # an optimum on the largest n may only mean the grid stops too early
                     "best_n_is_largest_on_grid": o["n"] == max(best_l_per_n),
                     "ingest_s": t_ingest, "grid_s": t_grid})
        print(f"  {name}: best l = {o['l']}, n = {o['n']}: {o['median_nm']:.3f} nm "
              f"(ingest {t_ingest:.0f} s, grid {t_grid:.0f} s)", flush=True)

    # The paper's three-panel figures from the tables just written.
    from telemetry_tools.search.scorers import TableScorer
    from telemetry_tools.sinks.figures import heatmap_panels_png
    from telemetry_tools.sinks.tables import read_table

    def panel(name: str, label: str):
        df, _ = read_table(out / f"paper_{name}.csv")
        ts = TableScorer.from_frame(df)
        return ts.median[:, :, 0], ts.space.l, ts.space.n, label

    done = {r["scenario"] for r in rows}
    if set(SAME_SPEED) <= done:
        heatmap_panels_png([panel(s, f"r0 = {s.split('-')[1].split('cm')[0]} cm, 11 m/s") for s in SAME_SPEED],
                           out / "fig3_same_speed.png", force=True,
                           title="EOF median residual RMS (nm), wind 11 m/s")
        print(f"figure: {out / 'fig3_same_speed.png'}")
    if set(SAME_R0) <= done:
        heatmap_panels_png([panel(s, f"r0 = 15 cm, {s.split('_v')[1]} m/s") for s in SAME_R0],
                           out / "fig4_same_r0.png", force=True,
                           title="EOF median residual RMS (nm), r0 = 15 cm")
        print(f"figure: {out / 'fig4_same_r0.png'}")

    print(f"\n{'scenario':<14}{'best l':>8}{'best n':>8}{'median nm':>11}"
          f"{'best l = largest for every n':>30}{'best n = grid edge':>20}{'grid s':>9}")
    for r in rows:
        print(f"{r['scenario']:<14}{r['best_l']:>8}{r['best_n']:>8}{r['median_nm']:>11.3f}"
              f"{('yes' if r['best_l_is_largest_for_every_n'] else 'no'):>30}"
              f"{('yes' if r['best_n_is_largest_on_grid'] else 'no'):>20}"
              f"{r['grid_s']:>9.0f}")
    ns = sorted({n for r in rows for n in r["at_lmax"]})
    print("\nmedian residual RMS (nm) at the largest l, by n (the curve whose minimum is best n)")
    print(f"{'scenario':<14}" + "".join(f"{'n=' + str(n):>8}" for n in ns))
    for r in rows:
        print(f"{r['scenario']:<14}" + "".join(
            f"{r['at_lmax'][n]:>8.3f}" if n in r["at_lmax"] else f"{'':>8}" for n in ns))
    (out / "optima.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
