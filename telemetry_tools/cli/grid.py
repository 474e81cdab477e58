"""``tt grid``: median residual RMS of EOF over a whole ``l × n (× alpha)`` grid, in one pass."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from telemetry_tools.cli import HelpFormatter, add_ci_options, add_common, progress_bar


def add_search_data_options(p: argparse.ArgumentParser, l_default: str | None,
                            n_default: str | None) -> None:
    """Options shared by ``tt grid`` and ``tt anneal``: the log, the axes, the split."""
    p.add_argument("log", nargs="?", default="telemetry.mcap", help="MCAP log to search on")
    p.add_argument("--l", dest="l_range", default=l_default, metavar="RANGE",
                   help="training lengths (histories): start:stop:count (evenly spaced, "
                   "rounded), start:stop (every integer) or a,b,c (default: 5000:60000:12)")
    p.add_argument("--n", dest="n_range", default=n_default, metavar="RANGE",
                   help="history lengths (frames), same syntax (default: 1:10)")
    p.add_argument("--alpha", dest="alpha_range", default=None, metavar="RANGE",
                   help="regularisation in nm² (data units squared): a value, a,b,c, or "
                   "start:stop:count spaced geometrically (default: 1 rad² at 500 nm = 6333 nm², "
                   "as tt replay)")
    p.add_argument("--lag", type=int, default=None,
                   help="frames between measurement and correction (default: the log's lag)")
    p.add_argument("--eval", type=int, default=None,
                   help="evaluation frames per cell (default: what the largest l leaves, the "
                   "same count for every cell)")
    p.add_argument("--start", type=int, default=None,
                   help="first training prediction time, shared by every cell "
                   "(default: n_max - 1)")
    p.add_argument("--channel", default=None,
                   help="stream to use (default /wfs/phase, else a bench or AOT log's "
                   "/pol/commands)")
    p.add_argument("--space", choices=["actuator", "modal"], default="actuator",
                   help="DM vectors: fit actuator commands or orthonormal DM modes; either way "
                   "scored in nm on the pupil through the influence functions, as tt replay")
    add_score_option(p)


def add_rolling_axes(p: argparse.ArgumentParser) -> None:
    """``--retrain-every`` and ``--blend`` as search axes (tt grid, tt anneal)."""
    p.add_argument("--retrain-every", dest="every_range", default=None, metavar="RANGE",
                   help="search rolling EOF filters: frames K between retrains (on the latest l "
                   "histories), same syntax as --l, e.g. 500,1000,2000 (default: the static "
                   "filter)")
    p.add_argument("--blend", dest="blend_range", default=None, metavar="RANGE",
                   help="rolling EOF: weights b in [0, 1] of the old filter at each retrain, "
                   "start:stop:count evenly spaced or a,b,c (default 0; needs --retrain-every)")


def add_precision_option(p: argparse.ArgumentParser) -> None:
    """``--precision float32|float64`` (tt grid, tt anneal): the arithmetic of scoring."""
    p.add_argument("--precision", choices=["float32", "float64"], default="float32",
                   help="arithmetic of scoring the evaluation frames (the covariances, factors "
                   "and filters are float64 either way): float32 is about twice as fast and "
                   "moves medians by less than 1e-4 relative (tested at the paper's "
                   "conditioning); float64 scores every cell exactly as tt replay")


def add_score_option(p: argparse.ArgumentParser) -> None:
    """``--score measured|truth`` (replay, grid, anneal, tune)."""
    p.add_argument("--score", choices=["measured", "truth"], default="measured",
                   help="what residuals are taken against: measured (the recorded frame t + lag) or truth (what "
                   "was there: /truth/phase of a noisy simulated log, /truth/dm_projection of a "
                   "bench log); either way the filters are trained on the measurement")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "grid", help="EOF median residual RMS over an l × n (× alpha) grid (heat map)",
        description="Score EOF filters for every cell of an l × n (× alpha) grid on one log, "
        "each exactly as tt replay scores it with --start n_max-1 (median / mean / p90 of the "
        "per-frame residual RMS over the pupil, nm, piston removed). One streaming pass and one "
        "Cholesky factor per l and alpha serve every n. Writes PREFIX.csv, PREFIX.parquet, a heat "
        "map PREFIX.png and a rerun recording PREFIX.rrd.",
        formatter_class=HelpFormatter)
    add_search_data_options(p, "5000:60000:12", "1:10")
    add_precision_option(p)
    add_rolling_axes(p)
    p.add_argument("-o", "--output", default="grid", metavar="PREFIX",
                   help="prefix of the output files")
    p.add_argument("--png", default=None, metavar="PATH",
                   help="heat map PNG (default PREFIX.png; '' for none)")
    p.add_argument("--rrd", default=None, metavar="PATH",
                   help="rerun recording (default PREFIX.rrd; '' for none)")
    p.add_argument("--no-series", action="store_true",
                   help="leave the per-frame RMS series of every cell out of the recording")
    from telemetry_tools.cli._focal import add_focal_options

    add_focal_options(p)
    add_ci_options(p)
    add_common(p, json_flag=True, force=True)
    p.set_defaults(run=run)


def format_grid(result: Any) -> str:
    """l rows × n columns of median RMS (nm), one block per alpha, then the optimum."""
    space = result.space
    med = result.slice3("median_nm")  # a rolling grid: at the optimum's every and blend
    p = result.params
    lines = [f"EOF grid on {p.get('log', '?')} {p.get('channel', '')}: m = {p.get('points', '?')} "
             f"points, lag {p.get('lag')}, start {p.get('start')}, {p.get('eval')} evaluation "
             f"frames per cell, scored in {p.get('precision', 'float64')}",
             f"median residual RMS ({p.get('units') or 'nm'}), piston removed, scored against "
             + ("the truth (" + str(p.get("truth_channel")) + ")" if p.get("score") == "truth"
                else "the measurement")]
    o = result.optimum
    if space.rolling:
        lines.append(f"rolling EOF: every K in {list(space.every)}, blend b in "
                     f"{[float(b) for b in space.blend]}; the table is at the optimum's K = "
                     f"{o['every']}, b = {o['blend']:g} (all cells: --json, the CSV)")
    for k, a in enumerate(space.alpha):
        lines.append("")
        lines.append(f"alpha = {a:g} {p.get('units', 'nm')}²" if p.get("units") else
                     f"alpha = {a:g}")
        corner = "l \\ n"
        head = f"{corner:>8}" + "".join(f"{n:>9d}" for n in space.n) + f"  | {'hold':>8}"
        lines.append(head)
        hold = result.slice3("hold_nm")
        for i, l in enumerate(space.l):  # noqa: E741
            lines.append(f"{l:>8d}" + "".join(f"{med[i, j, k]:>9.3f}"
                                             for j in range(len(space.n)))
                         + f"  | {hold[i, 0, k]:>8.3f}")
    roll = f", K = {o['every']}, b = {o['blend']:g}" if space.rolling else ""
    lines += ["", f"optimum: l = {o['l']}, n = {o['n']}, alpha = {o['alpha']:g}{roll}: median "
              f"{o['median_nm']:.4g} {p.get('units') or 'nm'} (mean {o['mean_nm']:.4g}, p90 {o['p90_nm']:.4g})",
              f"{space.size} cells in {result.seconds:.1f} s (hold = no prediction on the same "
             "evaluation frames)"]
    lines += format_intervals(result)
    lines += [f"warning: {w}" for w in p.get("warnings", [])]
    return "\n".join(lines)


def format_intervals(result: Any) -> list[str]:
    """The optimum's confidence interval and the cells indistinguishable from it."""
    import numpy as np

    b = result.params.get("bootstrap") or {}
    df = result.frame
    if not b.get("draws") or "indistinguishable" not in df:
        return [f"({b['note']})"] if b.get("note") else []
    u = result.params.get("units") or "nm"
    k = int(np.argmin(df["median_nm"].to_numpy()))
    best = df.iloc[k]
    same = df[df["indistinguishable"].to_numpy(dtype=bool)]
    lvl = f"{100 * b['level']:g} %"
    lines = [f"{lvl} CI of the optimum's median: {best['median_lo_nm']:.4g} – "
             f"{best['median_hi_nm']:.4g} {u} (circular block bootstrap over its evaluation "
             f"frames, block {int(best['ci_block'])} frames by the Politis–White rule, "
             f"{b['draws']} resamples, seed {b['seed']})",
             f"{len(same) - 1} other cell(s) indistinguishable from it ({lvl} interval of the "
             "difference in medians contains 0; paired on the same frames for the same l)"
             + (":" if 1 < len(same) <= 13 else "")]
    if 1 < len(same) <= 13:
        for _, r in same.iterrows():
            if r.name == df.index[k]:
                continue
            how = "paired" if r["vs_best_paired"] else "independent"
            lines.append(f"  l = {int(r['l'])}, n = {int(r['n'])}, alpha = {r['alpha']:g}: "
                         f"{r['median_nm']:.4g} {u}, difference {r['vs_best_lo_nm']:+.3g} … "
                         f"{r['vs_best_hi_nm']:+.3g} ({how})")
    return lines


def run(args: argparse.Namespace) -> int:
    from telemetry_tools.api import grid

    if not args.quiet:  # the cells about to be scored (ranges are checked again by grid())
        from telemetry_tools.api import _axis

        k = len(_axis(args.l_range, "l")) * len(_axis(args.n_range, "n"))
        print(f"grid: {k} cells (l × n) per alpha", file=sys.stderr)
    result = grid(args.log, l=args.l_range, n=args.n_range, alpha=args.alpha_range,
                  lag=args.lag, eval_frames=args.eval, start=args.start, channel=args.channel,
                  space=args.space, metric=args.metric, wavelength_nm=args.wavelength,
                  pad=args.pad, dark_zone=args.dark_zone, score=args.score,
                  retrain_every=args.every_range, blend=args.blend_range,
                  out=args.output, png=args.png, rrd=args.rrd, series=not args.no_series,
                  force=args.force, progress=progress_bar(args),
                  ci_draws=args.ci_draws, ci_seed=args.ci_seed, precision=args.precision)
    if args.json:
        json.dump(result.to_dict(), sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        print(format_grid(result) if args.metric == "rms" else result.format())
        for k, v in result.outputs.items():
            print(f"{k}: {v}")
    return 0
