"""``tt grid``: median residual RMS of EOF over a whole ``l × n (× alpha)`` grid, in one pass."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from telemetry_tools.cli import HelpFormatter, add_common, progress_bar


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


def load_scorer(args: argparse.Namespace, ls: tuple[int, ...], ns: tuple[int, ...],
                alphas: tuple[float, ...] | None, keep_series: bool = True,
                metric: str = "rms") -> Any:
    """Read the log and build the :class:`~telemetry_tools.search.scorers.EOFScorer` over
    ``ls × ns × alphas`` (``alphas`` None: replay's default for the log's units)."""
    from telemetry_tools.errors import TTError
    from telemetry_tools.log.reader import LogReader
    from telemetry_tools.playback.split import contiguous_runs, grid_split
    from telemetry_tools.playback.telemetry import default_channel, load, log_lag
    from telemetry_tools.search.scorers import EOFScorer
    from telemetry_tools.search.space import SearchSpace

    if not Path(args.log).exists():
        raise TTError(f"log {args.log} does not exist; create one with tt ingest or give a path")
    reader = LogReader(args.log)
    meta = reader.metadata.get("telemetry_tools", {})
    lag = args.lag
    if lag is None:
        lag = log_lag(reader.metadata)
    ch = args.channel or default_channel(reader)
    if ch not in reader.channels:
        raise TTError(f"channel {ch} is not in {args.log} "
                      f"(channels: {', '.join(sorted(reader.channels))})")
    # the channel's unit first, as replay.load does
    units = reader.channels[ch].units or meta.get("units") or "nm"
    space = SearchSpace(ls, ns, alphas or resolve_alpha(None, units))
    # Check the fit on the frame count before reading any frame.
    sp = grid_split(int(reader.channels[ch].count), space, lag, args.eval, args.start)
    tel = load(reader, ch, stop=sp.last_frame(max(space.l)), progress=progress_bar(args),
               space=getattr(args, "space", "actuator"))
    first = sp.start - max(space.n) + 1
    runs = contiguous_runs(tel.frames[first:])
    if len(runs) > 1:
        raise TTError(f"the log has {len(runs) - 1} gap(s) inside the grid's frames; search a "
                      "gap-free stretch (see tt info) or record the log again")
    info = {"log": str(args.log), "channel": tel.channel, "units": tel.units,
            "rate_hz": tel.rate, "space": tel.space}
    rms_fn = tel.rms_fn
    if metric != "rms":
        # Each frame scored by its focal-plane metric (lower is better); the mean over the
        # evaluation frames is the long-exposure value tt replay reports.
        from telemetry_tools.cli._focal import focal_config
        from telemetry_tools.playback.focal import frame_metric

        rms_fn, minfo = frame_metric(tel, metric, focal_config(args))
        info.update(minfo)
    return EOFScorer(tel.X, space, lag=lag, eval_frames=sp.eval, start=sp.start,
                     keep_series=keep_series, progress=progress_bar(args), info=info, rms_fn=rms_fn)


def resolve_alpha(text: str | None, units: str = "nm") -> tuple[float, ...]:
    """The alpha axis from ``--alpha`` (default replay's: 1 rad² at 500 nm in nm²)."""
    from telemetry_tools.errors import TTError
    from telemetry_tools.playback.telemetry import default_alpha
    from telemetry_tools.search.grid import parse_range

    if text is None:
        a = default_alpha(units)
        if isinstance(a, str):
            raise TTError(f"the data are in {units}, not nm: give --alpha in {units}² "
                          "(a grid shares one Cholesky factor per alpha, so alpha is absolute)")
        return (float(a),)
    if "rel" in text:
        raise TTError("the grid takes absolute alpha values (data units squared, e.g. "
                      "--alpha 6333): a relative alpha differs between n and would need one "
                      "factorisation per cell")
    return parse_range(text, integer=False, name="alpha", minimum=0.0)


def output_paths(prefix: str, args: argparse.Namespace, names: dict[str, str]) -> dict[str, Path]:
    """The outputs ``{kind: path}`` from a prefix; all checked before any work."""
    from telemetry_tools.fileio import check_output

    out = {k: Path(f"{prefix}{suffix}") for k, suffix in names.items()}
    for k in ("png", "rrd"):
        v = getattr(args, k, None)
        if v is not None and k in out:
            if v == "":
                out.pop(k)
            else:
                out[k] = Path(v)
    for p in out.values():
        check_output(p, args.force)
    return out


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
    add_common(p, json_flag=True, force=True)
    p.set_defaults(run=run)


def format_grid(result: Any) -> str:
    """l rows × n columns of median RMS (nm), one block per alpha, then the optimum."""
    space = result.space
    med = result.array("median_nm")
    p = result.params
    lines = [f"EOF grid on {p.get('log', '?')} {p.get('channel', '')}: m = {p.get('points', '?')} "
             f"points, lag {p.get('lag')}, start {p.get('start')}, {p.get('eval')} evaluation "
             "frames per cell",
             f"median residual RMS ({p.get('units') or 'nm'}), piston removed"]
    for k, a in enumerate(space.alpha):
        lines.append("")
        lines.append(f"alpha = {a:g} {p.get('units', 'nm')}²" if p.get("units") else
                     f"alpha = {a:g}")
        corner = "l \\ n"
        head = f"{corner:>8}" + "".join(f"{n:>9d}" for n in space.n) + f"  | {'hold':>8}"
        lines.append(head)
        hold = result.array("hold_nm")
        for i, l in enumerate(space.l):  # noqa: E741
            lines.append(f"{l:>8d}" + "".join(f"{med[i, j, k]:>9.3f}"
                                             for j in range(len(space.n)))
                         + f"  | {hold[i, 0, k]:>8.3f}")
    o = result.optimum
    lines += ["", f"optimum: l = {o['l']}, n = {o['n']}, alpha = {o['alpha']:g}: median "
              f"{o['median_nm']:.4g} {p.get('units') or 'nm'} (mean {o['mean_nm']:.4g}, p90 {o['p90_nm']:.4g})",
              f"{space.size} cells in {result.seconds:.1f} s (hold = no prediction on the same "
             "evaluation frames)"]
    lines += [f"warning: {w}" for w in p.get("warnings", [])]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from telemetry_tools.search.grid import parse_range, run_grid

    ls = parse_range(args.l_range, True, "l")
    ns = parse_range(args.n_range, True, "n")
    alphas = resolve_alpha(args.alpha_range) if args.alpha_range is not None else None
    outs = output_paths(args.output, args, {"csv": ".csv", "parquet": ".parquet",
                                            "png": ".png", "rrd": ".rrd"})
    if args.metric != "rms":
        return run_metric(args, ls, ns, alphas, outs)
    scorer = load_scorer(args, ls, ns, alphas, keep_series=not args.no_series and "rrd" in outs)
    if not args.quiet:
        sp = scorer.space
        print(f"grid: {len(sp.l)} l × {len(sp.n)} n × {len(sp.alpha)} alpha = {sp.size} cells",
              file=sys.stderr)
    result = run_grid(scorer)
    write_grid_outputs(result, outs, args.force, series=not args.no_series)
    if args.json:
        out = {"params": result.params, "optimum": result.optimum,
               "cells": result.frame.to_dict(orient="records"),
               "outputs": {k: str(v) for k, v in outs.items()}}
        from telemetry_tools.sinks.tables import jsonable

        json.dump(jsonable(out), sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        print(format_grid(result))
        for k, v in outs.items():
            print(f"{k}: {v}")
    return 0


def write_grid_outputs(result: Any, outs: dict[str, Path], force: bool,
                       series: bool = True) -> None:
    """CSV, Parquet, heat map PNG and rerun recording of a grid result, published together
    (a failure, a full disk or a signal leaves none of them, not half a set)."""
    from telemetry_tools.fileio import output_set

    with output_set():
        _write_grid_outputs(result, outs, force, series)


def _write_grid_outputs(result: Any, outs: dict[str, Path], force: bool, series: bool) -> None:
    from telemetry_tools.sinks.tables import write_csv, write_parquet

    params = result.params
    if "csv" in outs:
        write_csv(result.frame, outs["csv"], params, force)
    if "parquet" in outs:
        write_parquet(result.frame, outs["parquet"], params, force)
    if "png" in outs:
        from telemetry_tools.sinks.figures import grid_heatmap_png

        title = f"EOF median residual RMS ({params.get('units') or 'nm'}): {Path(str(params.get('log', ''))).name}"
        grid_heatmap_png(result, outs["png"], force, title=title)
    if "rrd" in outs:
        from telemetry_tools.sinks.rerun import rrd_recording
        from telemetry_tools.sinks.rerun_search import log_grid, search_blueprint
        from telemetry_tools.sinks.tables import jsonable

        with rrd_recording(outs["rrd"], "tt_grid", jsonable(params), force=force,
                           blueprint=search_blueprint(cells=series, ranges={
                               "l": (min(result.space.l), max(result.space.l)),
                               "eval_frame": (0, int(params.get("eval", 1)) - 1)})) as rec:
            log_grid(rec, result, series=series)


def run_metric(args: argparse.Namespace, ls: tuple[int, ...], ns: tuple[int, ...],
               alphas: tuple[float, ...] | None, outs: dict[str, Path]) -> int:
    """``tt grid --metric strehl|contrast``: the same grid scored in the focal plane."""
    from telemetry_tools.playback.focal import metric_grid
    from telemetry_tools.search.grid import run_grid
    from telemetry_tools.sinks.tables import jsonable

    scorer = load_scorer(args, ls, ns, alphas, keep_series=False, metric=args.metric)
    mg = metric_grid(run_grid(scorer), scorer, args.metric)
    if "csv" in outs:
        from telemetry_tools.sinks.tables import write_csv

        write_csv(mg.frame, outs["csv"], mg.params, args.force)
    if "parquet" in outs:
        from telemetry_tools.sinks.tables import write_parquet

        write_parquet(mg.frame, outs["parquet"], mg.params, args.force)
    if "png" in outs:
        from telemetry_tools.sinks.figures import heatmap_png

        v = mg.array()
        k = mg.alpha_index
        title = f"EOF {mg.label}: {Path(str(mg.params.get('log', ''))).name}"
        heatmap_png(v[:, :, k], mg.space.l, mg.space.n, outs["png"], args.force, title=title,
                    optimum=mg.optimum_index[:2], label=mg.label, log=args.metric == "contrast")
    if "rrd" in outs:
        from telemetry_tools.sinks.rerun import rrd_recording
        from telemetry_tools.sinks.rerun_search import log_metric_grid, search_blueprint

        with rrd_recording(outs["rrd"], "tt_grid", jsonable(mg.params), force=args.force,
                           blueprint=search_blueprint(cells=False, label=mg.label, ranges={
                               "l": (min(mg.space.l), max(mg.space.l))})) as rec:
            log_metric_grid(rec, mg)
    if args.json:
        out = {"params": mg.params, "metric": args.metric, "optimum": mg.optimum,
               "cells": mg.frame.to_dict(orient="records"),
               "outputs": {k: str(v) for k, v in outs.items()}}
        json.dump(jsonable(out), sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        print(mg.format())
        for k, v in outs.items():
            print(f"{k}: {v}")
    return 0
