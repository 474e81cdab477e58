"""``tt replay``: train EOF on a log's first frames, replay the rest next to the baselines."""

from __future__ import annotations

import argparse
import json
import sys

from telemetry_tools.cli import HelpFormatter, add_common, progress_bar


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay", help="replay a log through an EOF filter and the baselines",
        description="Train an EOF predictive filter on frames [start-n+1, start+l+lag) of a log "
        "and score it, the no-prediction hold and an integrator on the frames after them "
        "(median / mean / p90 of the per-frame residual RMS over the pupil, nm, piston removed).",
        formatter_class=HelpFormatter)
    p.add_argument("log", nargs="?", default="telemetry.mcap", help="MCAP log to replay")
    p.add_argument("--l", type=int, default=60000, help="training length: number of histories")
    p.add_argument("--n", type=int, default=5, help="history length: frames per history")
    p.add_argument("--alpha", default=None,
                   help="regularisation in data units squared (nm² for phase), or relative to "
                   "the mean eigenvalue of D Dᵀ with the suffix rel, e.g. 1e-6rel (default: "
                   "1 rad² at 500 nm = 6333 nm², the paper's choice, for nm data; 1e-6rel else)")
    p.add_argument("--lag", type=int, default=None,
                   help="frames between measurement and correction (default: the log's lag)")
    p.add_argument("--target", choices=["state", "increment"], default="state",
                   help="fit x(t+lag) (state) or the change x(t+lag) - x(t) (increment, "
                   "shrinks toward no prediction)")
    p.add_argument("--start", type=int, default=None,
                   help="first training prediction time (position); default n - 1")
    p.add_argument("--eval", type=int, default=None,
                   help="evaluation frames after the training window (default: all remaining)")
    p.add_argument("--channel", default=None, help="stream to replay (default /wfs/phase)")
    p.add_argument("--baseline", action="append", choices=["no_prediction", "integrator"],
                   help="baselines to run (repeatable; default both)")
    p.add_argument("--gain", type=float, default=0.2, help="integrator gain")
    p.add_argument("--leak", type=float, default=0.0, help="integrator leak")
    p.add_argument("--gain-scan", action="store_true",
                   help="scan the integrator gain and report the best one")
    p.add_argument("--space", choices=["actuator", "modal"], default="actuator",
                   help="DM vectors (a bench log's /pol/commands): replay actuator commands or "
                   "orthonormal modal coefficients; both are scored in nm on the pupil through "
                   "the influence functions")
    p.add_argument("--closed-loop", choices=["auto", "on", "off"], default="auto",
                   help="closed-loop check (EOF run inside the emulated loop vs this replay, and "
                   "the integrator in the loop): auto runs it on bench logs")
    p.add_argument("--closed-loop-eval", type=int, default=10000,
                   help="frames compared in the closed-loop check")
    p.add_argument("--rrd", default="replay.rrd", help="rerun recording to write ('' for none)")
    p.add_argument("--map-every", type=int, default=100,
                   help="log input / prediction / residual maps of every k-th evaluation frame")
    from telemetry_tools.cli._focal import add_focal_options

    add_focal_options(p, replay=True)
    add_common(p, json_flag=True, force=True)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from telemetry_tools.control.filters import parse_alpha
    from telemetry_tools.errors import TTError
    from telemetry_tools.fileio import check_output
    from telemetry_tools.log.reader import LogReader
    from telemetry_tools.playback.engine import replay
    from telemetry_tools.playback.telemetry import default_alpha, load, log_lag
    from telemetry_tools.sinks.text import format_table

    alpha: float | str | None = None
    if args.alpha is not None:
        value, relative = parse_alpha(args.alpha)  # raises a one-line error for bad values
        alpha = args.alpha if relative else value
    if args.map_every < 1:
        raise TTError(f"--map-every must be at least 1 (got {args.map_every})")
    if args.rrd:
        check_output(args.rrd, args.force)  # fail before the work, not after it
    from telemetry_tools.cli._focal import focal_config

    focal = None if args.no_focal else focal_config(args)
    if focal is None and args.metric != "rms":
        raise TTError(f"--metric {args.metric} needs the focal-plane metrics; drop --no-focal")
    reader = LogReader(args.log)
    lag = args.lag
    if lag is None:
        lag = log_lag(reader.metadata)
    tel = load(reader, args.channel, progress=progress_bar(args), space=args.space)
    bench_log = reader.metadata.get("telemetry_tools", {}).get("source") == "bench"
    if args.closed_loop == "on" and not bench_log:
        raise TTError(f"--closed-loop on needs a bench log (tt ingest of a type = \"bench\" "
                      f"scenario); {args.log} is not one")
    if args.closed_loop_eval < 1:
        raise TTError(f"--closed-loop-eval must be at least 1 (got {args.closed_loop_eval})")
    if args.alpha is None:
        alpha = default_alpha(tel.units)
    focal_skipped = None
    if focal is not None and args.metric == "rms":
        from telemetry_tools.playback.focal import pupil_geometry

        try:
            pupil_geometry(tel)
        except TTError as exc:  # RMS still works; say why the focal plane is missing
            focal, focal_skipped = None, f"no focal-plane metrics: {exc}"
    res = replay(tel, l=args.l, n=args.n, alpha=alpha,
                 lag=lag, start=args.start, eval=args.eval, target=args.target,
                 baselines=tuple(args.baseline or ("no_prediction", "integrator")),
                 gain=args.gain, leak=args.leak, gain_scan=args.gain_scan,
                 map_every=args.map_every, progress=progress_bar(args), focal=focal)
    if args.rrd:
        from telemetry_tools.sinks.rerun import rrd_recording
        from telemetry_tools.sinks.rerun_replay import log_replay, replay_blueprint

        params = {k: v for k, v in res.params.items() if not k.startswith("_")}
        with rrd_recording(args.rrd, "tt_replay", params, force=args.force,
                           blueprint=replay_blueprint(res)) as rec:
            log_replay(rec, res)
    check = None
    if bench_log and args.closed_loop != "off":
        from telemetry_tools.experiments.closed_loop import closed_loop_check_for_log

        check = closed_loop_check_for_log(
            reader.metadata, l=args.l, n=args.n, alpha=float(res.eof_info["alpha_abs"]),
            lag=lag, eval_frames=args.closed_loop_eval, progress=progress_bar(args))
    from telemetry_tools.playback.focal import format_focal, scores

    out = res.to_json()
    out.pop("_frames", None)
    if focal_skipped:
        res.warnings.append(focal_skipped)
        out["warnings"] = res.warnings
    out["metric"] = args.metric
    out["scores"] = scores(res, args.metric)
    if args.figures:
        from telemetry_tools.sinks.figures_focal import replay_figures

        out["figures"] = [str(p) for p in replay_figures(res, args.figures, force=args.force)]
    out["rrd"] = args.rrd or None
    if check is not None:
        out["closed_loop"] = check.as_dict()
    if args.json:
        json.dump(out, sys.stdout, indent=1, default=float)
        sys.stdout.write("\n")
    else:
        print(format_table(res))
        if res.focal is not None:
            print()
            print(format_focal(res))
        if args.metric != "rms":
            sc = out["scores"]
            best = (max if args.metric == "strehl" else min)(sc, key=sc.get)
            print(f"scored by {args.metric}: best {res.controllers[best].label}")
        for p in out.get("figures", []):
            print(f"figure: {p}")
        if check is not None:
            from telemetry_tools.sinks.text import format_check

            print()
            print(format_check(check))
        if args.rrd:
            print(f"recording: {args.rrd}   (open it with: rerun {args.rrd})")
    return 0
