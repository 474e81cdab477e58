"""The output sets of replay, grid and anneal: paths from a prefix, and every file of a result
written together (a failure, a full disk or a signal leaves none of them, not half a set)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def output_paths(prefix: str | Path, names: dict[str, str], force: bool = False,
                 overrides: dict[str, str | None] | None = None) -> dict[str, Path]:
    """The outputs ``{kind: path}`` from ``prefix`` + suffix, all checked before any work.

    ``overrides``: a path for a kind (``png``, ``rrd``), ``""`` for none, None for the default.
    """
    from telemetry_tools.fileio import check_output

    out = {k: Path(f"{prefix}{suffix}") for k, suffix in names.items()}
    for k, v in (overrides or {}).items():
        if v is not None and k in out:
            if v == "":
                out.pop(k)
            else:
                out[k] = Path(v)
    for p in out.values():
        check_output(p, force)
    return out


GRID_OUTPUTS = {"csv": ".csv", "parquet": ".parquet", "png": ".png", "rrd": ".rrd"}


def write_grid_outputs(result: Any, outs: dict[str, Path], force: bool,
                       series: bool = True) -> None:
    """CSV, Parquet, heat map PNG and rerun recording of a grid result, published together;
    ``result.outputs`` records them."""
    from telemetry_tools.fileio import output_set

    with output_set():
        _write_grid_outputs(result, outs, force, series)
    result.outputs = dict(outs)


def _write_grid_outputs(result: Any, outs: dict[str, Path], force: bool, series: bool) -> None:
    from telemetry_tools.sinks.tables import write_csv, write_parquet

    params = result.params
    if "csv" in outs:
        write_csv(result.frame, outs["csv"], params, force)
    if "parquet" in outs:
        write_parquet(result.frame, outs["parquet"], params, force)
    if "png" in outs:
        from telemetry_tools.sinks.figures import grid_heatmap_png

        title = (f"EOF median residual RMS ({params.get('units') or 'nm'}): "
                 f"{Path(str(params.get('log', ''))).name}")
        grid_heatmap_png(result, outs["png"], force, title=title)
    if "rrd" in outs:
        from telemetry_tools.serialize import jsonable
        from telemetry_tools.sinks.rerun import rrd_recording
        from telemetry_tools.sinks.rerun_search import log_grid, search_blueprint

        with rrd_recording(outs["rrd"], "tt_grid", jsonable(params), force=force,
                           blueprint=search_blueprint(cells=series, ranges={
                               "l": (min(result.space.l), max(result.space.l)),
                               "eval_frame": (0, int(params.get("eval", 1)) - 1)})) as rec:
            log_grid(rec, result, series=series)


def write_metric_grid_outputs(mg: Any, outs: dict[str, Path], force: bool) -> None:
    """The outputs of a focal-plane metric grid (``tt grid --metric strehl|contrast``)."""
    from telemetry_tools.fileio import output_set
    from telemetry_tools.serialize import jsonable

    with output_set():
        if "csv" in outs:
            from telemetry_tools.sinks.tables import write_csv

            write_csv(mg.frame, outs["csv"], mg.params, force)
        if "parquet" in outs:
            from telemetry_tools.sinks.tables import write_parquet

            write_parquet(mg.frame, outs["parquet"], mg.params, force)
        if "png" in outs:
            from telemetry_tools.sinks.figures import heatmap_png

            v = mg.array()
            k = mg.alpha_index
            title = f"EOF {mg.label}: {Path(str(mg.params.get('log', ''))).name}"
            heatmap_png(v[:, :, k], mg.space.l, mg.space.n, outs["png"], force, title=title,
                        optimum=mg.optimum_index[:2], label=mg.label,
                        log=mg.metric == "contrast")
        if "rrd" in outs:
            from telemetry_tools.sinks.rerun import rrd_recording
            from telemetry_tools.sinks.rerun_search import log_metric_grid, search_blueprint

            with rrd_recording(outs["rrd"], "tt_grid", jsonable(mg.params), force=force,
                               blueprint=search_blueprint(cells=False, label=mg.label, ranges={
                                   "l": (min(mg.space.l), max(mg.space.l))})) as rec:
                log_metric_grid(rec, mg)
    mg.outputs = dict(outs)


def anneal_output_names(runs: int) -> dict[str, str]:
    """The files of an annealing run (the convergence ones for several runs)."""
    names = {"walk_csv": "_walk.csv", "walk_parquet": "_walk.parquet", "png": "_walk.png",
             "best_png": "_best.png", "rrd": ".rrd"}
    if runs > 1:
        names.update({"convergence_csv": "_convergence.csv",
                      "convergence_png": "_convergence.png"})
    return names


def anneal_units(params: dict[str, Any]) -> str:
    """Units of the scores: the log's (nm of OPD unless it says V, counts, …)."""
    return str(params.get("units") or params.get("grid_params", {}).get("units") or "nm")


def anneal_values(scorer: Any, cache: Any, alpha_index: int) -> np.ndarray:
    """Median map for drawing: the table, or the cells built so far (NaN elsewhere)."""
    from telemetry_tools.search.scorers import TableScorer

    space = scorer.space
    if isinstance(scorer, TableScorer):
        v = scorer.median
    else:
        v = np.full(space.shape, np.nan)
        for cell, s in cache.cache.items():
            v[space.index_of(cell)] = s.median
    v = v[:, :, alpha_index]
    if v.ndim > 2:  # a rolling search: the best over every and blend at each (l, n)
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN (unvisited) cells
            v = np.nanmin(v.reshape(v.shape[0], v.shape[1], -1), axis=2)
    return v


def write_anneal_outputs(result: Any, outs: dict[str, Path], force: bool) -> None:
    """Every output of an annealing result (:class:`~telemetry_tools.search.anneal.AnnealResult`),
    published together or not at all."""
    from telemetry_tools.fileio import output_set

    with output_set():
        _write_anneal(result, outs, force)
    result.outputs = dict(outs)


def _write_anneal(res: Any, outs: dict[str, Path], force: bool) -> None:
    from telemetry_tools.sinks.tables import jsonable, write_csv, write_parquet

    multi, params, conv, tol = res.multi, res.params, res.convergence, res.tol
    steps, temp, step_size = params["steps"], params["temp"], params["step_size"]
    first = multi.runs[0]
    space = first.space
    walk = first.frame()
    write_csv(walk, outs["walk_csv"], params, force)
    write_parquet(walk, outs["walk_parquet"], params, force)
    if conv is not None:
        write_csv(conv, outs["convergence_csv"], {**params, "tol_nm": tol,
                                                  "optimum": multi.optimum.as_dict(),
                                                  "optimum_nm": multi.optimum_score,
                                                  "optimum_known": multi.optimum_known},
                  force)
    k = space.index_of(first.best)[2]
    o = res.objective  # the score (median RMS, log10 contrast…) and how to draw it
    values = o.shown(anneal_values(res.cache.inner, res.cache, k))
    u = anneal_units(params)
    best = (f"{first.best_score:.3g} {u}" if o.metric == "rms" else
            f"{o.value} {o.metric_value(first.best_score):.3g}")
    title = (f"T = {temp:g} {u}, step size {step_size}, seed {params['seed']}: best l = "
             f"{first.best.l:,}, n = {first.best.n}, {best}")
    runs = params["runs"]
    if "png" in outs:
        from telemetry_tools.sinks.figures import best_so_far_png, walk_png

        walk_png(values, space.l, space.n, first, outs["png"], force, title=title, units=u,
                 label=o.shown_label, log=o.shown_log)
        bsf = multi.best_so_far if runs > 1 else first.best_so_far
        if "best_png" in outs:
            best_so_far_png(bsf, outs["best_png"], force, optimum=multi.optimum_score,
                            tol=tol, title=f"best {o.label} so far", units=u, label=o.label)
        if "convergence_png" in outs:
            from telemetry_tools.sinks.figures import convergence_png

            convergence_png(multi.best_so_far, multi.optimum_score, outs["convergence_png"],
                            force, tol=tol, units=u,
                            title=f"{runs} runs, T = {temp:g}, step {step_size}")
    if "rrd" in outs:
        from telemetry_tools.sinks.rerun import rrd_recording
        from telemetry_tools.sinks.rerun_search import (
            log_anneal,
            log_convergence,
            log_heatmap,
            log_params,
            search_blueprint,
        )

        with rrd_recording(outs["rrd"], "tt_anneal", jsonable(params), force=force,
                           blueprint=search_blueprint(grid=False, cells=False, anneal=True,
                                                      ranges={"step": (0, steps)},
                                                      label=o.shown_label or f"{o.label} ({u})",
                                                      scores=f"{o.label} ({u})")) as rec:
            log_params(rec, "tt anneal", jsonable(params))
            bi = space.index_of(first.best)
            log_heatmap(rec, values, space.l, space.n, (bi[0], bi[1]),
                        units=u if o.metric == "rms" else "",
                        tensor=f"/grid/{o.value or 'median_nm'}")
            log_anneal(rec, first)
            if runs > 1:
                log_convergence(rec, multi.best_so_far, multi.optimum_score, tol, units=u)


def write_replay_outputs(res: Any, rrd: str | Path | None = None,
                         figures: str | Path | None = None, force: bool = False) -> None:
    """The rerun recording and the PNG figures of a replay; ``res.outputs`` records them."""
    if rrd:
        from telemetry_tools.sinks.rerun import rrd_recording
        from telemetry_tools.sinks.rerun_replay import log_replay, replay_blueprint

        with rrd_recording(rrd, "tt_replay", dict(res.params), force=force,
                           blueprint=replay_blueprint(res)) as rec:
            log_replay(rec, res)
    res.outputs["rrd"] = str(rrd) if rrd else None
    if figures:
        from telemetry_tools.sinks.figures_focal import replay_figures

        res.outputs["figures"] = [str(p) for p in replay_figures(res, figures, force=force)]
