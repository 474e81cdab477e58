"""Where does the dark-zone contrast optimum differ from the RMS optimum? (docs/results.md)

    python examples/contrast_vs_rms.py LOG.mcap [LOG.mcap ...] [--l 10000:30000:3] [--n 1:3]
                                       [--eval 5000] [--metric contrast] [--json OUT.json]
    python examples/contrast_vs_rms.py --quick      # a small simulated case, seconds (a test
                                                    # runs it; EOF is not converged there)

For each log it scores the same ``l × n`` grid twice, exactly as ``tt grid`` and
``tt grid --metric contrast`` do (same split, same filters: every cell's residual scored once by
its median per-frame RMS and once by the mean per-frame dark-zone contrast behind a perfect
coronagraph, the long-exposure contrast ``tt replay`` prints), then compares the two optima with
:func:`telemetry_tools.search.compare.compare_optima`: a moving-block bootstrap (``--block``
frames, ``--draws`` resamples) of the contrast of both cells, paired when they share their
evaluation frames (same ``l``), independent otherwise (each ``l`` evaluates on the frames after
its own training window). The hold's contrast on both cells' frames says how much the frames
alone change the contrast. Prints a markdown table (``--json`` writes every number).

The paper's scenarios, cut to 40 000 frames so that the grid fits a shared machine::

    sed 's/^frames = 70100/frames = 40000/' sample_data/paper_r0-10cm_v11.toml > r10.toml
    tt ingest r10.toml -o r10.mcap
    python examples/contrast_vs_rms.py r10.mcap r20.mcap --l 10000:30000:3 --n 1:3 --eval 5000
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

QUICK = "paper_r0-20cm_v11.toml"  # piston / tip / tilt removed, as in the paper



def simulated_quick() -> Any:
    """A paper scenario (r0 = 20 cm, 11 m/s) at 8 px across, 6 000 frames, in memory."""
    from importlib.resources import files

    from telemetry_tools.optics.pupil import circular_mask
    from telemetry_tools.playback.telemetry import Telemetry, remove_piston_rows
    from telemetry_tools.scenarios.frozen_flow import load_scenario
    from telemetry_tools.sim.frozen_flow import simulate

    sc = load_scenario(files("telemetry_tools.sample_data") / QUICK).replace(frames=6000,
                                                                              n_pix=8)
    mask = circular_mask(sc.n_pix, sc.obstruction)
    # piston out, as tt ingest + load do (the score ignores it, so the fit must not chase it)
    x = remove_piston_rows(np.concatenate([blk[:, mask] for blk in simulate(sc)]))
    fr = np.arange(len(x), dtype=np.int64)
    return Telemetry(X=x, frames=fr, times_ns=fr * 10**6, mask=mask, rate=sc.rate, units="nm",
                     channel="/wfs/phase", path=f"{QUICK} (8 px, 6000 frames, in memory)")


def compare_log(tel: Any, space: Any, lag: int, eval_frames: int | None, config: Any,
                metric: str, block: int, draws: int, seed: int) -> dict[str, Any]:
    """Both grids on one telemetry stream and the comparison of their optima (overall, and of
    ``n`` at each ``l``, where both cells share their evaluation frames)."""
    from telemetry_tools.playback.focal import frame_metric
    from telemetry_tools.search.compare import compare_optima, ranking_disagreements
    from telemetry_tools.search.grid import run_grid
    from telemetry_tools.search.scorers import EOFScorer
    from telemetry_tools.search.space import SearchSpace

    t0 = time.perf_counter()
    rms = EOFScorer(tel.X, space, lag=lag, eval_frames=eval_frames, keep_series=True,
                    rms_fn=tel.rms_fn)
    fn, info = frame_metric(tel, metric, config)
    foc = rms.rescored(fn)  # one pass of lag covariances for both scores
    g_rms = run_grid(rms)
    t1 = time.perf_counter()
    g_foc = run_grid(foc)
    t2 = time.perf_counter()
    rs = {s.cell: s.rms for s in g_rms.scores}
    fs = {s.cell: s.rms for s in g_foc.scores}
    hold = {int(v): float(np.mean(foc.hold_rms(v))) for v in space.l}
    hold_rms = {int(v): float(np.median(rms.hold_rms(v))) for v in space.l}
    cmp = compare_optima(space, rs, fs, metric, hold, block=block, draws=draws, seed=seed)
    per_l = {}
    for v in space.l:  # the best n at each l: paired (same evaluation frames)
        sub = SearchSpace((v,), space.n, space.alpha)
        per_l[int(v)] = compare_optima(sub, rs, fs, metric, hold, block=block, draws=draws,
                                       seed=seed).as_dict()
        per_l[int(v)]["ranked_differently"] = ranking_disagreements(
            sub.cells(), rs, fs, block=block, draws=draws, seed=seed)
    value = {f"{c.l},{c.n}": (1.0 - float(np.mean(fs[c])) if metric == "strehl"
                              else float(np.mean(fs[c]))) for c in space.cells()}
    return {"log": tel.path, "points": int(tel.X.shape[1]), "lag": lag,
            "eval": rms.split.eval, "start": rms.split.start, "focal": info,
            "median_rms_nm": {f"{c.l},{c.n}": float(np.median(rs[c])) for c in space.cells()},
            metric: value, "hold_" + metric: hold, "hold_median_rms_nm": hold_rms,
            "comparison": cmp.as_dict(), "best_n_per_l": per_l,
            "seconds": {"accumulate_and_rms_grid": round(t1 - t0, 1),
                        "metric_grid": round(t2 - t1, 1)}}


def markdown(rows: list[dict[str, Any]], metric: str) -> str:
    """The results table: case, RMS optimum, metric optimum, verdict."""
    unit = "contrast" if metric == "contrast" else "Strehl"
    out = [f"| case | RMS optimum (l, n): median RMS, {unit} | {unit} optimum (l, n): {unit}, "
           "median RMS | differ beyond the noise? |", "|---|---|---|---|"]
    fmt = "{:.3g}" if metric == "contrast" else "{:.5f}"
    for r in rows:
        c = r["comparison"]
        a, b = c["rms_optimum"], c["metric_optimum"]
        m, rm = c[metric], c["median_rms_nm"]
        if c["same"]:
            verdict = "no: same cell"
        else:
            verdict = (f"{'yes' if c['differs'] else 'no'}: {unit} differs by "
                       f"{abs(c['z']):.1f} σ (block bootstrap, {c['bootstrap']['block_frames']}"
                       f"-frame blocks); hold's {unit} ratio between the two cells' frames "
                       f"{c['hold_metric_ratio']:.2f}")
        out.append(f"| {Path(str(r['log'])).name} | ({a['l']}, {a['n']}): "
                   f"{rm['rms_optimum']:.3f} nm, {fmt.format(m['rms_optimum'])} | "
                   f"({b['l']}, {b['n']}): {fmt.format(m['metric_optimum'])}, "
                   f"{rm['metric_optimum']:.3f} nm | {verdict} |")
    return "\n".join(out)


def markdown_per_l(rows: list[dict[str, Any]], metric: str) -> str:
    """The best n at each l by both scores (same evaluation frames: a paired bootstrap)."""
    unit = "contrast" if metric == "contrast" else "Strehl"
    fmt = "{:.3g}" if metric == "contrast" else "{:.5f}"
    out = [f"| case | l | best n by RMS: median RMS, {unit} | best n by {unit}: {unit}, "
           f"median RMS | hold: median RMS, {unit} | differ beyond the noise? | n ranked "
           f"differently (RMS-better → {unit}-better: z RMS, z {unit}) |",
           "|---|---|---|---|---|---|---|"]
    for r in rows:
        for v, c in r["best_n_per_l"].items():
            a, b = c["rms_optimum"], c["metric_optimum"]
            m, rm = c[metric], c["median_rms_nm"]
            verdict = ("no: same n" if c["same"] else
                       f"{'yes' if c['differs'] else 'no'}: {abs(c['z']):.1f} σ (paired)")
            out.append(f"| {Path(str(r['log'])).name} | {int(v):,} | n = {a['n']}: "
                       f"{rm['rms_optimum']:.3f} nm, {fmt.format(m['rms_optimum'])} | "
                       f"n = {b['n']}: {fmt.format(m['metric_optimum'])}, "
                       f"{rm['metric_optimum']:.3f} nm | "
                       f"{r['hold_median_rms_nm'][v]:.3f} nm, "
                       f"{fmt.format(r['hold_' + metric][v])} | {verdict} | "
                       + ("; ".join(f"{d['rms_better']['n']} → {d['metric_better']['n']}: "
                                    f"{d['z_rms']:.1f} σ, {d['z_metric']:.1f} σ"
                                    for d in c.get("ranked_differently", [])) or "none")
                       + " |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("logs", nargs="*", help="MCAP logs (tt ingest)")
    p.add_argument("--quick", action="store_true",
                   help="the r0 = 20 cm paper scenario at 8 px, 6 000 frames, in memory, a "
                   "2 × 2 grid (seconds; checks the plumbing: EOF is far from converged at "
                   "l = 4 500)")
    p.add_argument("--l", dest="l_range", default="10000:30000:3")
    p.add_argument("--n", dest="n_range", default="1:3")
    p.add_argument("--eval", type=int, default=5000)
    p.add_argument("--metric", choices=["contrast", "strehl"], default="contrast")
    p.add_argument("--wavelength", type=float, default=1650.0)
    p.add_argument("--dark-zone", default=None, metavar="INNER:OUTER")
    p.add_argument("--block", type=int, default=500, help="bootstrap block (frames)")
    p.add_argument("--draws", type=int, default=1000, help="bootstrap resamples")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, metavar="PATH", help="write every number here")
    p.add_argument("--tables", nargs="+", default=None, metavar="JSON",
                   help="only print the tables of earlier --json outputs (no computation)")
    args = p.parse_args(argv)
    if args.tables:
        rows = [r for f in args.tables for r in json.loads(Path(f).read_text())]
        print(markdown(rows, args.metric) + "\n\n" + markdown_per_l(rows, args.metric))
        return 0

    from telemetry_tools.log.reader import LogReader
    from telemetry_tools.optics.focal import parse_dark_zone
    from telemetry_tools.playback.focal import FocalConfig
    from telemetry_tools.playback.split import grid_split
    from telemetry_tools.playback.telemetry import default_alpha, load, log_lag
    from telemetry_tools.search.grid import parse_range
    from telemetry_tools.search.space import SearchSpace

    config = FocalConfig(wavelength_nm=args.wavelength,
                         dark_zone=parse_dark_zone(args.dark_zone) if args.dark_zone else None)
    rows = []
    if args.quick:
        tel = simulated_quick()
        space = SearchSpace((2000, 4500), (1, 2), (float(default_alpha("nm")),))
        rows.append(compare_log(tel, space, 2, 1000, config, args.metric, 100, 200, args.seed))
    if not args.quick and not args.logs:
        p.error("give MCAP logs or --quick")
    for path in args.logs:
        reader = LogReader(path)
        lag = log_lag(reader.metadata)
        ls = parse_range(args.l_range, True, "l")
        ns = parse_range(args.n_range, True, "n")
        ch = "/wfs/phase"
        units = reader.channels[ch].units or "nm"
        space = SearchSpace(ls, ns, (float(default_alpha(units)),))
        sp = grid_split(int(reader.channels[ch].count), space, lag, args.eval)
        tel = load(reader, ch, stop=sp.last_frame(max(space.l)))
        print(f"{path}: {tel.X.shape[0]} frames × {tel.X.shape[1]} points, {space.size} cells",
              file=sys.stderr)
        rows.append(compare_log(tel, space, lag, args.eval, config, args.metric, args.block,
                                args.draws, args.seed))
        print(f"  {rows[-1]['seconds']}", file=sys.stderr)
    print(markdown(rows, args.metric))
    print()
    print(markdown_per_l(rows, args.metric))
    if args.json:
        from telemetry_tools.sinks.tables import jsonable

        Path(args.json).write_text(json.dumps(jsonable(rows), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
