"""``tt tune``: Optuna samplers (or the paper's annealing) over the grid, in a resumable study."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

from telemetry_tools.cli import HelpFormatter, progress_bar
from telemetry_tools.cli.grid import add_search_data_options


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tune", help="Optuna (tpe, gp, cmaes, random) or annealing over (l, n, log alpha)",
        description="Search the l × n (× alpha) grid with an Optuna sampler or the paper's "
        "annealing, each trial one cell built once through the cached scorer of tt anneal "
        "(scored as tt replay with --start n_max-1). Parameters: the l and n grid indices and "
        "alpha log-uniform between the axis ends, snapped to the grid. With --storage "
        "sqlite:///study.db the study survives a kill: run the same command again and it "
        "continues from the trials it has (--trials is the total). Outputs as tt anneal: "
        "PREFIX_walk.csv/.parquet (one row per trial), PREFIX_walk.png, PREFIX_best.png, "
        "PREFIX.rrd.", formatter_class=HelpFormatter)
    add_search_data_options(p, None, None)
    p.add_argument("--grid", default=None, metavar="TABLE",
                   help="search a finished grid (CSV or Parquet from tt grid) instead of LOG")
    p.add_argument("--sampler", choices=["tpe", "gp", "cmaes", "random", "anneal"],
                   default="tpe", help="gp needs PyTorch")
    p.add_argument("--trials", type=int, default=100, help="trials in all (a resumed study "
                   "runs only the missing ones)")
    p.add_argument("--seed", type=int, default=0, help="sampler seed")
    p.add_argument("--storage", default=None, metavar="URL",
                   help="Optuna RDB storage, e.g. sqlite:///study.db (created with your umask); "
                   "default: in memory")
    p.add_argument("--server-storage", action="store_true",
                   help="allow a --storage URL that points at a database server")
    p.add_argument("--study-name", default=None,
                   help="study name (default tt-tune:LOG:SAMPLER:SEED)")
    p.add_argument("--temp", type=float, default=None, help="anneal: initial temperature "
                   "(default 119 nm; 1 decade for --metric strehl / contrast)")
    p.add_argument("--step-size", type=int, default=5, help="anneal: largest move per axis")
    p.add_argument("--tol", type=float, default=None, help="tolerance for the summary "
                   "(default 0.1 nm; 0.01 decade for --metric strehl / contrast)")
    from telemetry_tools.cli.anneal import add_walk_outputs

    add_walk_outputs(p, "tune")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from telemetry_tools.cli.anneal import _scorer
    from telemetry_tools.errors import TTError
    from telemetry_tools.search.anneal import check_anneal_params
    from telemetry_tools.search.objectives import objective, objective_defaults
    from telemetry_tools.search.tune import (
        check_storage,
        default_study_name,
        make_sampler,
        run_tune,
    )
    from telemetry_tools.sinks.outputs import output_paths

    args.temp, args.tol = objective_defaults(args.metric, args.temp, args.tol)
    o = objective(args.metric)
    if args.trials < 1:
        raise TTError(f"--trials must be a positive integer (got {args.trials})")
    if args.sampler == "anneal":
        check_anneal_params(temp=args.temp, step_size=args.step_size)
    else:
        make_sampler(args.sampler, args.seed)  # a missing package fails before any work
    names = {"walk_csv": "_walk.csv", "walk_parquet": "_walk.parquet", "png": "_walk.png",
             "best_png": "_best.png", "rrd": ".rrd"}
    outs = output_paths(args.output, names, args.force, {"png": args.png, "rrd": args.rrd})
    if "png" not in outs:
        outs.pop("best_png", None)
    storage = check_storage(args.storage, args.server_storage)
    scorer, known = _scorer(args)
    name = args.study_name or default_study_name(args.grid or args.log, args.sampler, args.seed)
    describe = scorer.describe()
    res = run_tune(scorer, args.sampler, args.trials, args.seed, storage, name, describe,
                   args.temp, args.step_size, progress=progress_bar(args))
    params = {**describe, **res.params, "grid_table": args.grid}
    _write(outs, args, res, scorer, known, params)
    run_ = res.run
    opt = None
    if known:
        c, v = scorer.optimum()
        opt = {**c.as_dict(), o.column: v}
    best = {**run_.best.as_dict(), o.column: run_.best_score}
    if o.value:  # the metric itself next to its log10 score
        best[o.value] = o.metric_value(run_.best_score)
    if args.json:
        from telemetry_tools.serialize import jsonable

        out = {"params": params, "best": best, "optimum": opt,
               "walk": run_.frame().to_dict(orient="records"),
               "outputs": {k: str(v) for k, v in outs.items()}}
        json.dump(jsonable(out), sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        lines = [f"{args.sampler}: {len(run_.walk)} trials over {scorer.space.size} cells "
                 f"({res.resumed_trials} from the study, {res.new_trials} new), "
                 f"{res.cache.builds} filter builds in this run",
                 f"best l = {best['l']}, n = {best['n']}, alpha = {best['alpha']:g}: "
                 f"{o.label} {best[o.column]:.4g} {o.units}"]
        if opt is not None:
            b = run_.best_so_far
            hit = np.flatnonzero(b <= opt[o.column] + args.tol + 1e-12)
            lines.append(f"grid optimum {opt[o.column]:.4g} {o.units}; within {args.tol:g} "
                         f"{o.units} at "
                         + (f"trial {hit[0] + 1}" if hit.size else "no trial"))
        print("\n".join(lines))
        for k, v in outs.items():
            print(f"{k}: {v}")
    return 0


def _write(outs: dict[str, Any], args: argparse.Namespace, res: Any, scorer: Any, known: bool,
           params: dict[str, Any]) -> None:
    from telemetry_tools.sinks.outputs import anneal_values as _values
    from telemetry_tools.sinks.tables import write_csv, write_parquet

    run = res.run
    space = run.space
    walk = run.frame()
    write_csv(walk, outs["walk_csv"], params, args.force)
    write_parquet(walk, outs["walk_parquet"], params, args.force)
    k = space.index_of(run.best)[2]
    o = run.objective
    values = o.shown(_values(scorer, res.cache, k))
    shown = (f"{run.best_score:.3g} {o.units}" if o.value is None else
             f"{o.value} {o.metric_value(run.best_score):.3g}")
    title = f"{args.sampler}, seed {args.seed}: best l = {run.best.l:,}, n = {run.best.n}, {shown}"
    optimum = scorer.optimum()[1] if known else None
    if "png" in outs:
        from telemetry_tools.sinks.figures import best_so_far_png, walk_png

        walk_png(values, space.l, space.n, run, outs["png"], args.force, title=title,
                 label=o.shown_label, log=o.shown_log)
        best_so_far_png(run.best_so_far, outs["best_png"], args.force, optimum=optimum,
                        tol=args.tol, title=f"best {o.label} so far ({args.sampler})",
                        units=o.units, label=o.label)
    if "rrd" in outs:
        from telemetry_tools.serialize import jsonable
        from telemetry_tools.sinks.rerun import rrd_recording
        from telemetry_tools.sinks.rerun_search import (
            log_anneal,
            log_heatmap,
            log_params,
            search_blueprint,
        )

        with rrd_recording(outs["rrd"], "tt_tune", jsonable(params), force=args.force,
                           blueprint=search_blueprint(grid=False, cells=False, anneal=True,
                                                      scores=f"{o.label} ({o.units})")) as rec:
            log_params(rec, "tt tune", jsonable(params))
            bi = space.index_of(run.best)
            log_heatmap(rec, values, space.l, space.n, (bi[0], bi[1]),
                        units=o.units if o.metric == "rms" else "")
            log_anneal(rec, run)
