"""``tt anneal``: simulated annealing over the ``l × n (× alpha)`` grid (the paper's Appendix A)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

from telemetry_tools.cli import HelpFormatter, add_ci_options, add_common, progress_bar
from telemetry_tools.cli.grid import (
    add_precision_option,
    add_rolling_axes,
    add_search_data_options,
)


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "anneal", help="simulated annealing for the best (l, n [, alpha]) in few filter builds",
        description="Walk the l × n (× alpha) grid by simulated annealing: from a preset or "
        "random cell, move at most --step-size grid steps per axis, keep the best, accept a "
        "worse cell if a uniform draw < exp(-diff / (T / (i + 1))). Each distinct cell is built "
        "and scored once (as tt replay with --start n_max-1). With --runs R it repeats from "
        "seeds S … S+R-1 and reports the fraction of runs within 0.1 nm of the best cell and at "
        "it, per step. With --grid TABLE every step is a lookup in a grid from tt grid.",
        formatter_class=HelpFormatter)
    add_search_data_options(p, None, None)
    add_precision_option(p)
    add_rolling_axes(p)
    p.add_argument("--grid", default=None, metavar="TABLE",
                   help="anneal over a precomputed grid (CSV or Parquet from tt grid) instead of "
                   "building filters from LOG")
    p.add_argument("--steps", type=int, default=400, help="iterations per run")
    p.add_argument("--temp", type=float, default=None,
                   help="initial temperature T in the score's units, cooled as T / (i + 1) "
                   "(default 119 nm; 1 decade for --metric strehl / contrast, which anneal on "
                   "log10(1 - Strehl) / log10(contrast))")
    p.add_argument("--step-size", type=int, default=5, help="largest move per axis (grid steps)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first run")
    p.add_argument("--runs", type=int, default=1, help="runs from seeds S, S+1, …")
    p.add_argument("--start-cell", default=None, metavar="L,N[,ALPHA]",
                   help="preset start cell, L,N,ALPHA,K,B with --retrain-every (default: a "
                   "random cell for each run)")
    p.add_argument("--tol", type=float, default=None,
                   help="tolerance of the convergence statistics (default 0.1 nm; 0.01 decade "
                   "for --metric strehl / contrast)")
    add_ci_options(p)
    add_walk_outputs(p, "anneal")
    p.set_defaults(run=run)


def add_walk_outputs(p: argparse.ArgumentParser, prefix: str) -> None:
    """Options shared by ``tt anneal`` and ``tt tune``: output prefix, PNG, recording, the
    focal-plane metric options and the common ones."""
    from telemetry_tools.cli._focal import add_focal_options

    p.add_argument("-o", "--output", default=prefix, metavar="PREFIX",
                   help="prefix of the output files")
    p.add_argument("--png", default=None, metavar="PATH",
                   help="walk PNG (default PREFIX_walk.png; '' for no PNGs)")
    p.add_argument("--rrd", default=None, metavar="PATH",
                   help="rerun recording (default PREFIX.rrd; '' for none)")
    add_focal_options(p)
    add_common(p, json_flag=True, force=True)


def run(args: argparse.Namespace) -> int:
    from telemetry_tools.api import anneal
    from telemetry_tools.search.objectives import objective_defaults

    _not_a_table(args)
    args.temp, args.tol = objective_defaults(args.metric, args.temp, args.tol)
    res = anneal(args.grid or args.log, l=args.l_range, n=args.n_range, alpha=args.alpha_range,
                 steps=args.steps, temp=args.temp, step_size=args.step_size, seed=args.seed,
                 runs=args.runs, start_cell=args.start_cell, tol=args.tol, lag=args.lag,
                 eval_frames=args.eval, start=args.start, channel=args.channel,
                 space=args.space, **_focal(args), score=args.score,
                 retrain_every=args.every_range, blend=args.blend_range, out=args.output,
                 png=args.png, rrd=args.rrd, force=args.force, progress=progress_bar(args),
                 ci_draws=args.ci_draws, ci_seed=args.ci_seed, precision=args.precision)
    if args.json:
        json.dump(res.to_dict(), sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        from telemetry_tools.sinks.outputs import anneal_units

        print(_format(args, res.multi, res.summary(), res.convergence, res.multi.runs[0].space,
                      anneal_units(res.params), res.objective.column))
        for k, v in res.outputs.items():
            print(f"{k}: {v}")
    return 0


def _not_a_table(args: argparse.Namespace) -> None:
    """LOG is a log: a grid table goes to --grid (the API tells them apart by suffix)."""
    if args.grid is None and str(args.log).lower().endswith((".csv", ".parquet", ".pq")):
        from telemetry_tools.errors import TTError

        raise TTError(f"{args.log} is a grid table, not a log; pass it as --grid {args.log}")


def _scorer(args: argparse.Namespace) -> tuple[Any, bool]:
    """The scorer of ``tt anneal`` / ``tt tune`` options and whether it knows the whole grid."""
    from telemetry_tools.api import search_scorer

    _not_a_table(args)
    sc, known, _name = search_scorer(
        args.grid or args.log, l=args.l_range, n=args.n_range, alpha=args.alpha_range,
        lag=args.lag, eval_frames=args.eval, start=args.start, channel=args.channel,
        space=args.space, **_focal(args), score=args.score, progress=progress_bar(args),
        precision=getattr(args, "precision", "float64"))  # tt tune has no --precision
    return sc, known


def _focal(args: argparse.Namespace) -> dict[str, Any]:
    """The metric and focal-plane options as keyword arguments of the API."""
    return {"metric": args.metric, "wavelength_nm": args.wavelength, "pad": args.pad,
            "dark_zone": args.dark_zone}


def _format(args: argparse.Namespace, multi: Any, summary: dict[str, Any], conv: Any,
            space: Any, units: str = "nm", column: str = "median_nm") -> str:
    first = multi.runs[0]
    b = summary["best"]
    lines = [f"simulated annealing: {args.steps} steps, T = {args.temp:g}, step size "
             f"{args.step_size}, over {space.size} cells ({len(space.l)} l × {len(space.n)} n"
             f" × {len(space.alpha)} alpha)",
             f"run seed {first.seed}: best l = {b['l']}, n = {b['n']}, alpha = {b['alpha']:g}"
             f"{_roll(b)}: "
             f"{_what(column)} {b[column]:.4g} {units}{_also(b)}{_ci(b, units)}, "
             f"{first.builds} distinct filter builds"]
    o = summary["optimum"]
    what = "grid optimum" if o["known"] else "best cell any run sampled"
    lines.append(f"{what}: l = {o['l']}, n = {o['n']}, alpha = {o['alpha']:g}{_roll(o)}: "
                 f"{_what(column)} {o[column]:.4g} {units}{_also(o)}")
    if args.runs > 1:
        fw = multi.first_within(args.tol)
        got = fw[fw >= 0]
        lines.append(f"{args.runs} runs (seeds {args.seed}…{args.seed + args.runs - 1}): "
                     f"{summary['distinct_builds_all_runs']} distinct cells built in all; "
                     + (f"median first step within {args.tol:g} {units}: "
                        f"{int(np.median(got))}"
                        if got.size else f"no run came within {args.tol:g} {units}"))
        lines += ["", f"{'step':>6}{'within ' + format(args.tol, 'g') + ' ' + units:>16}"
                  f"{'exact':>10}{'mean builds':>13}"]
        for r in conv.itertuples(index=False):
            lines.append(f"{r.step:>6d}{r.within_tol:>16.3f}{r.exact:>10.3f}"
                         f"{r.mean_builds:>13.1f}")
    return "\n".join(lines)


def _roll(cell: dict[str, Any]) -> str:
    """", K = 1000, b = 0.5" for a rolling EOF cell, else nothing."""
    return f", K = {cell['every']}, b = {cell['blend']:g}" if "every" in cell else ""


def _what(column: str) -> str:
    return "median" if column == "median_nm" else column


def _ci(scored: dict[str, Any], units: str) -> str:
    """The 95 % confidence interval of a median, when there is one."""
    ci = scored.get("median_ci_nm")
    return f" (95 % CI {ci[0]:.4g} – {ci[1]:.4g} {units})" if ci else ""


def _also(scored: dict[str, Any]) -> str:
    """The metric next to its log10 score: " (contrast 3.7e-04)"."""
    for k in ("contrast", "strehl"):
        if k in scored:
            return f" ({k} {scored[k]:.4g})"
    return ""
