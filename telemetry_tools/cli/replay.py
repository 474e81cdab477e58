"""``tt replay``: train EOF on a log's first frames, replay the rest next to the baselines."""

from __future__ import annotations

import argparse
import json
import sys

from telemetry_tools.cli import HelpFormatter, add_ci_options, add_common, progress_bar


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
    from telemetry_tools.cli.grid import add_score_option

    add_score_option(p)
    p.add_argument("--retrain-every", type=int, default=None, metavar="K",
                   help="also replay a rolling EOF retrained every K frames on the latest "
                   "--window histories (its row: rolling EOF); off by default")
    p.add_argument("--blend", type=float, default=None, metavar="B",
                   help="rolling EOF: F <- B F_old + (1 - B) F_new at each retrain, B in [0, 1] "
                   "(default 0: the fresh filter; 1: never replaced)")
    p.add_argument("--window", type=int, default=None, metavar="L",
                   help="rolling EOF: histories per retraining window (default: --l)")
    p.add_argument("--rrd", default="replay.rrd", help="rerun recording to write ('' for none)")
    p.add_argument("--map-every", type=int, default=100,
                   help="log input / prediction / residual maps of every k-th evaluation frame")
    from telemetry_tools.cli._focal import add_focal_options

    add_focal_options(p, replay=True)
    add_ci_options(p)
    add_common(p, json_flag=True, force=True)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from telemetry_tools.api import replay
    from telemetry_tools.sinks.text import format_table

    res = replay(args.log, l=args.l, n=args.n, alpha=args.alpha, lag=args.lag,
                 start=args.start, eval_frames=args.eval, target=args.target,
                 baselines=tuple(args.baseline or ("no_prediction", "integrator")),
                 gain=args.gain, leak=args.leak, gain_scan=args.gain_scan,
                 map_every=args.map_every, focal=not args.no_focal, metric=args.metric,
                 wavelength_nm=args.wavelength, pad=args.pad, dark_zone=args.dark_zone,
                 closed_loop=args.closed_loop, closed_loop_eval=args.closed_loop_eval,
                 channel=args.channel, space=args.space, score=args.score,
                 retrain_every=args.retrain_every, blend=args.blend, window=args.window,
                 rrd=args.rrd or None, figures=args.figures, force=args.force,
                 progress=progress_bar(args), ci_draws=args.ci_draws, ci_seed=args.ci_seed)
    out = res.to_dict()
    if args.json:
        json.dump(out, sys.stdout, indent=1, default=float)
        sys.stdout.write("\n")
        return 0
    from telemetry_tools.playback.focal import format_focal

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
    if res.closed_loop is not None:
        from telemetry_tools.sinks.text import format_check

        print()
        print(format_check(res.closed_loop))
    if args.rrd:
        print(f"recording: {args.rrd}   (open it with: rerun {args.rrd})")
    return 0
