"""``tt sweep``: the same EOF grid on many logs (or scenarios), on Dask distributed."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path
from typing import Any

from telemetry_tools.cli import HelpFormatter, add_common, progress_bar


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep", help="the same l × n (× alpha) grid on many logs, on Dask (local or a cluster)",
        description="Score the EOF grid of tt grid on every log (or scenario TOML, simulated "
        "first) on Dask distributed: an embedded LocalCluster on this machine by default "
        "(worker processes, one BLAS thread each, bound to 127.0.0.1), or an existing cluster "
        "with --scheduler. Each cell equals tt grid's on that log. Every finished cell is "
        "written at once into PREFIX_cells/ (--resume continues an interrupted sweep without "
        "redoing one); a log that fails is reported in the table with its error. Writes "
        "PREFIX.csv and PREFIX.parquet (one row per log × cell with the log's conditions), "
        "PREFIX_optima.csv (each log's optimum) and PREFIX_optima.png.",
        formatter_class=HelpFormatter)
    p.add_argument("sources", nargs="+", metavar="LOG_OR_SCENARIO",
                   help="MCAP logs and/or scenario TOML files (simulated into PREFIX_cells/logs)")
    p.add_argument("--l", dest="l_range", default="5000:60000:12", metavar="RANGE",
                   help="training lengths: start:stop:count, start:stop or a,b,c (as tt grid)")
    p.add_argument("--n", dest="n_range", default="1:10", metavar="RANGE",
                   help="history lengths (frames), same syntax")
    p.add_argument("--alpha", dest="alpha_range", default=None, metavar="RANGE",
                   help="regularisation in nm² (as tt grid; default replay's 6333 nm²)")
    p.add_argument("--lag", type=int, default=None, help="frames (default: each log's lag)")
    p.add_argument("--eval", type=int, default=None,
                   help="evaluation frames per cell (default: what the largest l leaves)")
    p.add_argument("--start", type=int, default=None,
                   help="first training prediction time (default: n_max - 1)")
    p.add_argument("--channel", default=None, help="stream to use (default as tt grid)")
    p.add_argument("--space", choices=["actuator", "modal"], default="actuator",
                   help="DM vectors: actuator commands or orthonormal DM modes (as tt grid)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing Dask scheduler (tcp://HOST:PORT or tls://…, security from "
                   "dask's configuration); the workers must see the logs at the same paths "
                   "(default: an embedded LocalCluster)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes of the embedded cluster (default: the CPU count)")
    p.add_argument("--blas-threads", type=int, default=1,
                   help="BLAS threads per task (threadpoolctl)")
    p.add_argument("--dashboard", action="store_true",
                   help="serve the embedded cluster's dashboard on 127.0.0.1 (address printed)")
    p.add_argument("--split", choices=["auto", "log", "l"], default="auto",
                   help="one task per log, or one per l of each log (auto: per log when there "
                   "are at least twice as many logs as workers)")
    p.add_argument("--covariances", choices=["auto", "ship", "recompute"], default="auto",
                   help="per-l tasks: ship each l's lag covariances from one pass, or recompute "
                   "them on the worker (auto: by size, see docs)")
    p.add_argument("--resume", action="store_true",
                   help="continue the sweep in PREFIX_cells/, computing only missing cells")
    p.add_argument("-o", "--output", default="sweep", metavar="PREFIX",
                   help="prefix of the output files")
    add_common(p, json_flag=True, force=True)
    p.set_defaults(run=run)


def _spec(args: argparse.Namespace) -> Any:
    from telemetry_tools.api import grid_alpha
    from telemetry_tools.errors import TTError
    from telemetry_tools.search.grid import parse_range
    from telemetry_tools.search.sweep import SweepSpec

    if args.blas_threads < 1:
        raise TTError(f"--blas-threads must be at least 1 (got {args.blas_threads})")
    ls = parse_range(args.l_range, True, "l")
    ns = parse_range(args.n_range, True, "n")
    alphas = grid_alpha(args.alpha_range) if args.alpha_range is not None else None
    return SweepSpec(ls, ns, alphas, args.lag, args.eval, args.start, args.channel, args.space,
                     args.blas_threads)


def _client(args: argparse.Namespace) -> tuple[Any, Any]:
    """``(client, cluster or None)``."""
    from telemetry_tools.errors import TTError

    try:
        from distributed import Client
    except ImportError:
        raise TTError("tt sweep needs Dask distributed: pip install 'telemetry_tools[dask]'"
                      ) from None
    if args.scheduler:
        if args.workers is not None or args.dashboard:
            raise TTError("--workers and --dashboard apply to the embedded cluster; an existing "
                          "cluster (--scheduler) has its own")
        try:
            return Client(args.scheduler, timeout="10s"), None
        except (OSError, TimeoutError, ValueError) as exc:
            raise TTError(f"cannot reach the Dask scheduler {args.scheduler}: "
                          f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}; "
                          "start one with `dask scheduler` or drop --scheduler") from None
    from telemetry_tools.search.sweep import local_cluster

    workers = args.workers if args.workers is not None else (os.cpu_count() or 1)
    if workers < 1:
        raise TTError(f"--workers must be at least 1 (got {workers})")
    cluster = local_cluster(workers, dashboard=args.dashboard)
    client = Client(cluster)
    if args.dashboard and not args.quiet:
        print(f"dashboard: {client.dashboard_link}", file=sys.stderr)
    return client, cluster


def run(args: argparse.Namespace) -> int:
    from telemetry_tools.fileio import check_output
    from telemetry_tools.search.sweep import run_sweep

    spec = _spec(args)
    prefix = args.output
    outs = {"csv": Path(f"{prefix}.csv"), "parquet": Path(f"{prefix}.parquet"),
            "optima_csv": Path(f"{prefix}_optima.csv"), "png": Path(f"{prefix}_optima.png")}
    for p in outs.values():  # checked before any work; a resumed sweep rewrites its tables
        check_output(p, args.force or args.resume)
    folder = Path(f"{prefix}_cells")

    def stop(signum: int, frame: Any) -> None:  # SIGTERM: close the cluster like Ctrl-C
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, stop)
    client, cluster = _client(args)
    try:
        res = run_sweep(args.sources, spec, client, folder, split=args.split,
                        covariances=args.covariances, resume=args.resume, force=args.force,
                        progress=progress_bar(args))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
        signal.signal(signal.SIGTERM, old)
    write_sweep_outputs(res, outs, force=True)
    if args.json:
        from telemetry_tools.serialize import jsonable

        out = {"params": res.params, "optima": res.optima.to_dict(orient="records"),
               "outputs": {k: str(v) for k, v in outs.items()}}
        json.dump(jsonable(out), sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        print(format_sweep(res))
        for k, v in outs.items():
            print(f"{k}: {v}")
    return 0


def write_sweep_outputs(res: Any, outs: dict[str, Path], force: bool) -> None:
    from telemetry_tools.sinks.sweep_figures import optimum_conditions_png
    from telemetry_tools.sinks.tables import write_csv, write_parquet

    write_csv(res.table, outs["csv"], res.params, force)
    write_parquet(res.table, outs["parquet"], res.params, force)
    write_csv(res.optima, outs["optima_csv"], res.params, force)
    optimum_conditions_png(res.optima, outs["png"], force)


def format_sweep(res: Any) -> str:
    p = res.params
    lines = [f"sweep of {len(p['items'])} logs on {p['workers']} workers ({p['split']} tasks): "
             f"{res.computed} cells computed, {res.reused} reused from "
             f"{p['results_folder']}, {p['seconds']:.1f} s",
             f"{'log':<28}{'r0 (m)':>8}{'wind':>7}{'l':>8}{'n':>4}{'median nm':>11}"
             f"{'hold nm':>9}  error"]
    for r in res.optima.itertuples(index=False):
        if r.cells:
            lines.append(f"{r.log[:27]:<28}{r.r0_m:>8.3g}{r.wind_ms:>7.3g}{int(r.l):>8d}"
                         f"{int(r.n):>4d}{r.median_nm:>11.4g}{r.hold_nm:>9.4g}  {r.error}")
        else:
            lines.append(f"{r.log[:27]:<28}{'':>47}  {r.error}")
    return "\n".join(lines)
