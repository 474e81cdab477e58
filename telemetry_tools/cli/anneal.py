"""``tt anneal``: simulated annealing over the ``l × n (× alpha)`` grid (the paper's Appendix A)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from telemetry_tools.cli import HelpFormatter, add_common, progress_bar
from telemetry_tools.cli.grid import add_search_data_options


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
    p.add_argument("--grid", default=None, metavar="TABLE",
                   help="anneal over a precomputed grid (CSV or Parquet from tt grid) instead of "
                   "building filters from LOG")
    p.add_argument("--steps", type=int, default=400, help="iterations per run")
    p.add_argument("--temp", type=float, default=119.0,
                   help="initial temperature T (nm); cooled as T / (i + 1)")
    p.add_argument("--step-size", type=int, default=5, help="largest move per axis (grid steps)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first run")
    p.add_argument("--runs", type=int, default=1, help="runs from seeds S, S+1, …")
    p.add_argument("--start-cell", default=None, metavar="L,N[,ALPHA]",
                   help="preset start cell (default: a random cell for each run)")
    p.add_argument("--tol", type=float, default=0.1,
                   help="tolerance (nm) of the convergence statistics")
    p.add_argument("-o", "--output", default="anneal", metavar="PREFIX",
                   help="prefix of the output files")
    p.add_argument("--png", default=None, metavar="PATH",
                   help="walk PNG (default PREFIX_walk.png; '' for no PNGs)")
    p.add_argument("--rrd", default=None, metavar="PATH",
                   help="rerun recording (default PREFIX.rrd; '' for none)")
    add_common(p, json_flag=True, force=True)
    p.set_defaults(run=run)


def _parse_cell(text: str, space: Any) -> Any:
    from telemetry_tools.errors import TTError
    from telemetry_tools.search.space import Cell

    parts = [t.strip() for t in text.split(",")]
    try:
        if len(parts) == 2:
            cell = Cell(int(parts[0]), int(parts[1]), space.alpha[0])
        elif len(parts) == 3:
            cell = Cell(int(parts[0]), int(parts[1]), float(parts[2]))
        else:
            raise ValueError
    except ValueError:
        raise TTError(f"--start-cell {text!r} is not L,N or L,N,ALPHA (e.g. 30000,4)") from None
    space.index_of(cell)
    return cell


def run(args: argparse.Namespace) -> int:
    from telemetry_tools.errors import TTError
    from telemetry_tools.search.anneal import check_anneal_params

    check_anneal_params(steps=args.steps, temp=args.temp, step_size=args.step_size,
                        runs=args.runs, seed=args.seed)
    if not (np.isfinite(args.tol) and args.tol >= 0):
        raise TTError(f"--tol must be >= 0 nm (got {args.tol})")
    names = {"walk_csv": "_walk.csv", "walk_parquet": "_walk.parquet", "png": "_walk.png",
             "best_png": "_best.png", "rrd": ".rrd"}
    if args.runs > 1:
        names.update({"convergence_csv": "_convergence.csv",
                      "convergence_png": "_convergence.png"})
    from telemetry_tools.cli.grid import output_paths

    outs = output_paths(args.output, args, names)
    if "png" not in outs:  # --png '' turns every PNG off
        outs.pop("best_png", None)
        outs.pop("convergence_png", None)
    scorer, known = _scorer(args)
    space = scorer.space
    start = _parse_cell(args.start_cell, space) if args.start_cell else None

    from telemetry_tools.search.anneal import anneal_runs
    from telemetry_tools.search.scorers import CachingScorer

    cache = CachingScorer(scorer)
    multi = anneal_runs(cache, runs=args.runs, steps=args.steps, temp=args.temp,
                        step_size=args.step_size, seed=args.seed, start=start,
                        progress=progress_bar(args))
    first = multi.runs[0]
    params = {**scorer.describe(), "steps": args.steps, "temp": args.temp,
              "step_size": args.step_size, "seed": args.seed, "runs": args.runs,
              "start_cell": args.start_cell or "random", "space": space.as_dict(),
              "grid_table": args.grid}
    conv = multi.convergence(tol=args.tol) if args.runs > 1 else None
    _write(outs, args, multi, cache, known, params, conv)
    summary = {
        "best": first.best.as_dict() | {"median_nm": first.best_score},
        "builds": first.builds, "cells": space.size,
        "optimum": multi.optimum.as_dict() | {"median_nm": multi.optimum_score,
                                              "known": multi.optimum_known},
        "distinct_builds_all_runs": multi.distinct_builds,
    }
    if args.json:
        from telemetry_tools.sinks.tables import jsonable

        out = {"params": params, **summary,
               "walk": first.frame().to_dict(orient="records"),
               "outputs": {k: str(v) for k, v in outs.items()}}
        if args.runs > 1:
            fw = multi.first_within(args.tol)
            out["runs"] = [{"seed": r.seed, "best": r.best.as_dict(),
                            "best_nm": r.best_score, "builds": r.builds,
                            "first_within_tol": int(f)} for r, f in zip(multi.runs, fw,
                                                                      strict=True)]
            out["convergence"] = conv.to_dict(orient="records")
        json.dump(jsonable(out), sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        print(_format(args, multi, summary, conv, space, _units(params)))
        for k, v in outs.items():
            print(f"{k}: {v}")
    return 0


def _scorer(args: argparse.Namespace) -> tuple[Any, bool]:
    """The scorer and whether the whole grid is known (a table)."""
    from telemetry_tools.errors import TTError
    from telemetry_tools.search.grid import parse_range

    if args.grid:
        if any(v is not None for v in (args.l_range, args.n_range, args.alpha_range)):
            raise TTError("--grid gives the l, n and alpha axes; drop --l / --n / --alpha "
                          "(or anneal on the log without --grid)")
        from telemetry_tools.search.scorers import TableScorer
        from telemetry_tools.sinks.tables import read_table

        df, params = read_table(args.grid)
        return TableScorer.from_frame(df, {"grid_params": params}), True
    from telemetry_tools.cli.grid import load_scorer, resolve_alpha

    # Only an absent option takes the default: an empty --l "" is an error, as in tt grid.
    ls = parse_range("5000:60000:12" if args.l_range is None else args.l_range, True, "l")
    ns = parse_range("1:10" if args.n_range is None else args.n_range, True, "n")
    alphas = resolve_alpha(args.alpha_range) if args.alpha_range is not None else None
    return load_scorer(args, ls, ns, alphas, keep_series=False), False


def _values(scorer: Any, cache: Any, alpha_index: int) -> np.ndarray:
    """Median map for drawing: the table, or the cells built so far (NaN elsewhere)."""
    from telemetry_tools.search.scorers import TableScorer

    space = scorer.space
    if isinstance(scorer, TableScorer):
        return scorer.median[:, :, alpha_index]
    v = np.full(space.shape, np.nan)
    for cell, s in cache.cache.items():
        v[space.index_of(cell)] = s.median
    return v[:, :, alpha_index]


def _write(outs: dict[str, Path], args: argparse.Namespace, multi: Any, cache: Any,
           known: bool, params: dict[str, Any], conv: Any) -> None:
    """Every output of the run, published together or not at all."""
    from telemetry_tools.fileio import output_set

    with output_set():
        _write_all(outs, args, multi, cache, known, params, conv)


def _write_all(outs: dict[str, Path], args: argparse.Namespace, multi: Any, cache: Any,
               known: bool, params: dict[str, Any], conv: Any) -> None:
    from telemetry_tools.sinks.tables import write_csv, write_parquet

    first = multi.runs[0]
    space = first.space
    walk = first.frame()
    write_csv(walk, outs["walk_csv"], params, args.force)
    write_parquet(walk, outs["walk_parquet"], params, args.force)
    if conv is not None:
        write_csv(conv, outs["convergence_csv"], {**params, "tol_nm": args.tol,
                                                  "optimum": multi.optimum.as_dict(),
                                                  "optimum_nm": multi.optimum_score,
                                                  "optimum_known": multi.optimum_known},
                  args.force)
    k = space.index_of(first.best)[2]
    values = _values(cache.inner, cache, k)
    u = _units(params)
    title = (f"T = {args.temp:g}, step size {args.step_size}, seed {args.seed}: best l = "
             f"{first.best.l:,}, n = {first.best.n}, {first.best_score:.3g} {u}")
    if "png" in outs:
        from telemetry_tools.sinks.figures import best_so_far_png, walk_png

        walk_png(values, space.l, space.n, first, outs["png"], args.force, title=title, units=u)
        bsf = multi.best_so_far if args.runs > 1 else first.best_so_far
        best_so_far_png(bsf, outs["best_png"], args.force, optimum=multi.optimum_score,
                        tol=args.tol, title="best median RMS so far", units=u)
        if "convergence_png" in outs:
            from telemetry_tools.sinks.figures import convergence_png

            convergence_png(multi.best_so_far, multi.optimum_score, outs["convergence_png"],
                            args.force, tol=args.tol, units=u,
                            title=f"{args.runs} runs, T = {args.temp:g}, step {args.step_size}")
    if "rrd" in outs:
        from telemetry_tools.sinks.rerun import rrd_recording
        from telemetry_tools.sinks.rerun_search import (
            log_anneal,
            log_convergence,
            log_heatmap,
            log_params,
            search_blueprint,
        )
        from telemetry_tools.sinks.tables import jsonable

        with rrd_recording(outs["rrd"], "tt_anneal", jsonable(params), force=args.force,
                           blueprint=search_blueprint(grid=False, cells=False, anneal=True,
                                                      ranges={"step": (0, args.steps)})) as rec:
            log_params(rec, "tt anneal", jsonable(params))
            bi = space.index_of(first.best)
            log_heatmap(rec, values, space.l, space.n, (bi[0], bi[1]), units=u)
            log_anneal(rec, first)
            if args.runs > 1:
                log_convergence(rec, multi.best_so_far, multi.optimum_score, args.tol)


def _units(params: dict[str, Any]) -> str:
    """Units of the scores: the log's (nm of OPD unless it says V, counts, …)."""
    return str(params.get("units") or params.get("grid_params", {}).get("units") or "nm")


def _format(args: argparse.Namespace, multi: Any, summary: dict[str, Any], conv: Any,
            space: Any, units: str = "nm") -> str:
    first = multi.runs[0]
    b = summary["best"]
    lines = [f"simulated annealing: {args.steps} steps, T = {args.temp:g}, step size "
             f"{args.step_size}, over {space.size} cells ({len(space.l)} l × {len(space.n)} n"
             f" × {len(space.alpha)} alpha)",
             f"run seed {first.seed}: best l = {b['l']}, n = {b['n']}, alpha = {b['alpha']:g}: "
             f"median {b['median_nm']:.4g} {units}, {first.builds} distinct filter builds"]
    o = summary["optimum"]
    what = "grid optimum" if o["known"] else "best cell any run sampled"
    lines.append(f"{what}: l = {o['l']}, n = {o['n']}, alpha = {o['alpha']:g}: "
                 f"{o['median_nm']:.4g} {units}")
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
