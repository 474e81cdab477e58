"""``scorer``, ``grid``, ``search_scorer``, ``anneal``: the hyper-parameter searches."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from telemetry_tools.api._inputs import (
    PathLike,
    _axis,
    _check_log,
    _check_score,
    _lag,
    _read,
    focal_config,
    grid_alpha,
    rolling_axes,
)
from telemetry_tools.errors import TTError

if TYPE_CHECKING:  # pragma: no cover
    from telemetry_tools.playback.telemetry import Telemetry
    from telemetry_tools.search.anneal import AnnealResult
    from telemetry_tools.search.grid import GridResult

DEFAULT_L = "5000:60000:12"
DEFAULT_N = "1:10"


def scorer(telemetry: Telemetry | PathLike, *, l: Any = DEFAULT_L,  # noqa: E741
           n: Any = DEFAULT_N, alpha: Any = None, lag: int | None = None,
           eval_frames: int | None = None, start: int | None = None,
           channel: str | None = None, space: str = "actuator", keep_series: bool = True,
           metric: str = "rms", focal: Any = None, score: str = "measured",
           retrain_every: Any = None, blend: Any = None, progress: Any = None,
           precision: str = "float64") -> Any:
    """The :class:`~telemetry_tools.search.scorers.EOFScorer` that :func:`grid` and
    :func:`anneal` use: every cell scored as :func:`replay` scores it with ``start = n_max-1``
    (``score="truth"``: against what was there, as ``replay(score="truth")``). With
    ``retrain_every`` (and ``blend``) axes it is a
    :class:`~telemetry_tools.search.scorers.RollingScorer`: every cell a rolling EOF.

    A log path is read only as far as the largest cell needs (its split is checked on the
    frame count first). ``metric`` ``strehl`` / ``contrast`` scores each frame in the focal
    plane (``focal``: a :func:`focal_config`). ``precision``: the arithmetic of scoring the
    evaluation frames (``"float64"``, or ``"float32"``: medians within 1e-4 relative, about
    twice as fast; :class:`~telemetry_tools.search.scorers.EOFScorer`); rolling cells are
    always float64.
    """
    from telemetry_tools.control.filters import check_precision
    from telemetry_tools.playback.split import contiguous_runs, grid_split
    from telemetry_tools.playback.telemetry import Telemetry
    from telemetry_tools.search.scorers import EOFScorer
    from telemetry_tools.search.space import SearchSpace

    _check_score(score)
    check_precision(precision)
    ls, ns = _axis(l, "l"), _axis(n, "n")
    ks, bs = rolling_axes(retrain_every, blend)
    if ks and metric != "rms":
        raise TTError(f"a rolling EOF search scores the RMS only; drop metric {metric} or "
                      "retrain_every", params=("metric", "retrain_every"))
    if isinstance(telemetry, Telemetry):
        tel = telemetry
        lag = _lag(tel, lag)
        sspace = SearchSpace(ls, ns, grid_alpha(alpha, tel.units), ks, bs)
        sp = grid_split(len(tel.X), sspace, lag, eval_frames, start)
        where = "telemetry"
    elif isinstance(telemetry, (str, os.PathLike)):
        from telemetry_tools.log.reader import LogReader
        from telemetry_tools.playback.telemetry import default_channel, log_lag

        _check_log(telemetry)
        reader = LogReader(telemetry)
        meta = reader.metadata.get("telemetry_tools", {})
        lag = log_lag(reader.metadata) if lag is None else lag
        ch = channel or default_channel(reader)
        if ch not in reader.channels:
            raise TTError(f"channel {ch} is not in {telemetry} "
                          f"(channels: {', '.join(sorted(reader.channels))})",
                          params=("channel",))
        units = reader.channels[ch].units or meta.get("units") or "nm"  # as load() does
        sspace = SearchSpace(ls, ns, grid_alpha(alpha, units), ks, bs)
        # Check the fit on the frame count before reading any frame.
        sp = grid_split(int(reader.channels[ch].count), sspace, lag, eval_frames, start)
        tel = _read(reader, ch, stop=sp.last_frame(max(sspace.l)), space=space,
                    truth=score == "truth", progress=progress)
        where = "log"
    else:
        raise TTError(f"telemetry must be a Telemetry, a log path or a grid result, got "
                      f"{type(telemetry).__name__}", params=("telemetry",))
    first = sp.start - max(sspace.n) + 1
    runs = contiguous_runs(tel.frames[first:sp.last_frame(max(sspace.l))])
    if len(runs) > 1:
        raise TTError(f"the {where} has {len(runs) - 1} gap(s) inside the grid's frames; search "
                      "a gap-free stretch (see tt info) or record the log again")
    targets = None
    if score == "truth":
        if tel.truth is None:
            raise TTError(f"score truth needs what was there: {tel.path} was loaded without a "
                          "truth channel (tt.load(..., truth=True), Telemetry.from_array(..., "
                          "truth=...))", params=("score",))
        targets = tel.truth
    info = {"log": str(telemetry) if where == "log" else tel.path, "channel": tel.channel,
            "units": tel.units, "rate_hz": tel.rate, "space": tel.space, "score": score}
    if score == "truth":
        info["truth_channel"] = tel.truth_channel
    rms_fn = tel.rms_fn
    if metric != "rms":
        # Each frame scored by its focal-plane metric (lower is better); the mean over the
        # evaluation frames is the long-exposure value tt replay reports.
        from telemetry_tools.playback.focal import frame_metric

        rms_fn, minfo = frame_metric(tel, metric, focal or focal_config())
        info.update(minfo)
    if ks:
        from telemetry_tools.search.scorers import RollingScorer as EOFScorer  # noqa: N814
    sc = EOFScorer(tel.X, sspace, lag=lag, eval_frames=sp.eval, start=sp.start,
                   keep_series=keep_series, progress=progress, info=info, rms_fn=rms_fn,
                   targets=targets, precision=precision)
    sc.telemetry_warnings = list(tel.warnings)
    return sc


def grid(telemetry: Telemetry | PathLike, *, l: Any = DEFAULT_L,  # noqa: E741
         n: Any = DEFAULT_N, alpha: Any = None, lag: int | None = None,
         eval_frames: int | None = None, start: int | None = None, channel: str | None = None,
         space: str = "actuator", metric: str = "rms", wavelength_nm: float = 1650.0,
         pad: float = 4.0, dark_zone: str | tuple[float, float] | None = None,
         score: str = "measured", retrain_every: Any = None, blend: Any = None,
         out: PathLike | None = None, png: PathLike | None = None, rrd: PathLike | None = None,
         series: bool = True, force: bool = False, progress: Any = None,
         ci_draws: int = 1000, ci_seed: int = 0, precision: str = "float32") -> GridResult:
    """Score every cell of an ``l × n (× alpha)`` grid in one streaming pass.

    Parameters
    ----------
    telemetry : a :class:`Telemetry` or a log path.
    l, n, alpha : sequences of values or range strings (``"5000:60000:12"``, ``"1:10"``,
        ``"a,b,c"``); alpha absolute (data units squared), default 1 rad² at 500 nm.
    lag, eval_frames, start : as :func:`replay`; one split shared by every cell.
    metric : ``rms`` (default), or ``strehl`` / ``contrast`` per frame in the focal plane
        (then a :class:`~telemetry_tools.playback.focal.MetricGrid` is returned).
    score : ``"measured"`` or ``"truth"`` (as :func:`replay`; recorded in the params).
    retrain_every, blend : axes of rolling EOF filters (``"500,1000,2000"``, ``"0:1:3"``, evenly
        spaced): every cell is then a rolling EOF retrained every ``K`` frames on its latest
        ``l`` histories, blended by ``b`` (columns ``every``, ``blend``; the heat map is the
        optimum's ``K``, ``b``).
    out : prefix of ``PREFIX.csv``, ``.parquet``, ``.png``, ``.rrd`` to write (None: nothing);
        ``png`` / ``rrd`` replace one path (``""`` for none); ``series`` keeps the per-frame RMS
        of every cell in the recording.
    ci_draws, ci_seed : block-bootstrap resamples (0: none) for a 95 % interval on every
        cell's median and the cells indistinguishable from the optimum (columns
        ``median_lo_nm … indistinguishable``; ``params["bootstrap"]`` says how).
    precision : ``"float32"`` (default) or ``"float64"``: the arithmetic of scoring the
        evaluation frames (factors and filters are float64 either way). float32 runs the
        evaluate stage about twice as fast and moves the medians by less than 1e-4 relative
        at the paper's conditioning (``tests/test_precision.py``); ``params["precision"]``
        records it. ``"float64"`` gives every cell exactly as :func:`replay` scores it.

    Returns
    -------
    GridResult
        ``.to_pandas()``, ``.plot(ax=None)``, ``.optimum``, ``.array(column)``, ``.to_dict()``
        (what ``tt grid --json`` prints).
    """
    from telemetry_tools.search.grid import run_grid
    from telemetry_tools.sinks import outputs as sink

    if metric not in ("rms", "strehl", "contrast"):
        raise TTError(f"metric must be rms, strehl or contrast (got {metric!r})",
                      params=("metric",))
    _check_score(score)
    from telemetry_tools.control.filters import check_precision

    check_precision(precision)
    l, n = _axis(l, "l"), _axis(n, "n")  # noqa: E741  (cheap checks before the outputs')
    rolling_axes(retrain_every, blend)
    if retrain_every is not None and metric != "rms":
        raise TTError(f"a rolling EOF search scores the RMS only; drop metric {metric} or "
                      "retrain_every", params=("metric", "retrain_every"))
    if alpha is not None:
        alpha = grid_alpha(alpha)
    outs: dict[str, Path] = {}
    if out is not None:
        outs = sink.output_paths(out, sink.GRID_OUTPUTS, force, {"png": png, "rrd": rrd})
    if metric != "rms":
        from telemetry_tools.playback.focal import metric_grid

        cfg = focal_config(wavelength_nm=wavelength_nm, pad=pad, dark_zone=dark_zone)
        sc = scorer(telemetry, l=l, n=n, alpha=alpha, lag=lag, eval_frames=eval_frames,
                    start=start, channel=channel, space=space, keep_series=False,
                    metric=metric, focal=cfg, score=score, progress=progress,
                    precision=precision)
        mg = metric_grid(run_grid(sc), sc, metric)
        _add_warnings(mg.params, sc)
        if outs:
            sink.write_metric_grid_outputs(mg, outs, force)
        return mg
    from telemetry_tools.control.bootstrap import check_draws

    check_draws(ci_draws)
    # The intervals need every cell's per-frame series (E float64 per cell: 80 kB at 10 000
    # frames); ``series`` only decides whether the recording shows them.
    sc = scorer(telemetry, l=l, n=n, alpha=alpha, lag=lag, eval_frames=eval_frames,
                start=start, channel=channel, space=space,
                keep_series=bool(ci_draws) or (series and "rrd" in outs), score=score,
                retrain_every=retrain_every, blend=blend, progress=progress,
                precision=precision)
    result = run_grid(sc, ci_draws=ci_draws, ci_seed=ci_seed)
    _add_warnings(result.params, sc)
    if outs:
        sink.write_grid_outputs(result, outs, force, series=series)
    return result


def _add_warnings(params: dict[str, Any], sc: Any) -> None:
    extra = getattr(sc, "telemetry_warnings", [])
    if extra:
        params["warnings"] = [*extra, *params.get("warnings", [])]


def _start_cell(value: Any, space: Any) -> Any:
    from telemetry_tools.search.space import Cell

    parts = [t.strip() for t in value.split(",")] if isinstance(value, str) else list(value)
    try:
        if len(parts) == 2:
            cell = Cell(int(parts[0]), int(parts[1]), space.alpha[0])
        elif len(parts) == 3:
            cell = Cell(int(parts[0]), int(parts[1]), float(parts[2]))
        elif len(parts) == 5:  # a rolling search: L,N,ALPHA,K,B
            cell = Cell(int(parts[0]), int(parts[1]), float(parts[2]), int(parts[3]),
                        float(parts[4]))
        else:
            raise ValueError
    except (ValueError, TypeError):
        raise TTError(f"start_cell {value!r} is not L,N or L,N,ALPHA (e.g. 30000,4)",
                      params=("start_cell",)) from None
    space.index_of(cell)
    return cell


def search_scorer(source: Any, *, l: Any = None, n: Any = None, alpha: Any = None,  # noqa: E741
                  lag: int | None = None, eval_frames: int | None = None,
                  start: int | None = None, channel: str | None = None,
                  space: str = "actuator", metric: str = "rms", wavelength_nm: float = 1650.0,
                  pad: float = 4.0, dark_zone: str | tuple[float, float] | None = None,
                  score: str = "measured", retrain_every: Any = None, blend: Any = None,
                  progress: Any = None, precision: str = "float64"
                  ) -> tuple[Any, bool, str | None]:
    """The scorer a search walks, whether it knows the whole grid, and the grid table's name.

    ``source``: a :class:`~telemetry_tools.search.grid.GridResult` or a grid table path
    (``.csv`` / ``.parquet``: every cell a lookup), else telemetry or a log (cells built).
    ``metric`` ``strehl`` / ``contrast``: the score is log10 of the focal-plane metric (see
    :mod:`~telemetry_tools.search.objectives`; a table must come from ``grid(metric=...)``).
    ``precision``: of the cells built (as :func:`scorer`; a table's cells are what it holds).
    """
    from telemetry_tools.search.grid import GridResult
    from telemetry_tools.search.objectives import metric_scorer, objective

    objective(metric)  # an unknown metric fails before any work
    _check_score(score)

    table = None
    if isinstance(source, GridResult):
        table = (source.frame, source.params)
    elif isinstance(source, (str, os.PathLike)) and str(source).lower().endswith(
            (".csv", ".parquet", ".pq")):
        from telemetry_tools.sinks.tables import read_table

        table = read_table(source)
    if table is not None:
        if any(v is not None for v in (l, n, alpha, retrain_every, blend)):
            raise TTError("a grid gives the l, n and alpha (and every, blend) axes; drop l / n / "
                          "alpha / retrain_every / blend (or search the log instead)",
                          params=("l", "n", "alpha", "retrain_every", "blend"))
        scored = table[1].get("score", "measured")
        if score != "measured" and scored != score:
            raise TTError(f"the grid was scored against the {scored} frames; score {score} "
                          "needs a grid computed with it (tt grid --score truth), or search "
                          "the log", params=("score",))
        name = "<GridResult>" if isinstance(source, GridResult) else str(source)
        return metric_scorer(None, metric, (table[0], {"grid_params": table[1]})), True, name
    focal = None if metric == "rms" else focal_config(wavelength_nm=wavelength_nm, pad=pad,
                                                      dark_zone=dark_zone)
    # Only an absent axis takes the default: an empty l "" is an error, as in grid().
    sc = scorer(source, l=DEFAULT_L if l is None else l, n=DEFAULT_N if n is None else n,
                alpha=alpha, lag=lag, eval_frames=eval_frames, start=start, channel=channel,
                space=space, keep_series=metric == "rms", metric=metric, focal=focal,
                score=score, retrain_every=retrain_every, blend=blend,
                progress=progress,  # the series: the best cell's confidence interval
                precision=precision)
    return metric_scorer(sc, metric), False, None


def anneal(source: Any, *, l: Any = None, n: Any = None, alpha: Any = None,  # noqa: E741
           steps: int = 400, temp: float | None = None, step_size: int = 5, seed: int = 0,
           runs: int = 1, start_cell: Any = None, tol: float | None = None,
           lag: int | None = None, eval_frames: int | None = None, start: int | None = None,
           channel: str | None = None, space: str = "actuator", metric: str = "rms",
           wavelength_nm: float = 1650.0, pad: float = 4.0,
           dark_zone: str | tuple[float, float] | None = None, score: str = "measured",
           retrain_every: Any = None, blend: Any = None, out: PathLike | None = None,
           png: PathLike | None = None, rrd: PathLike | None = None, force: bool = False,
           progress: Any = None, ci_draws: int = 1000, ci_seed: int = 0,
           precision: str = "float32") -> AnnealResult:
    """Simulated annealing over the grid (the paper's Appendix A).

    Parameters
    ----------
    source : telemetry or a log path (cells built on demand, each once), a finished
        :class:`~telemetry_tools.search.grid.GridResult`, or the path of a grid table
        (CSV / Parquet from ``tt grid``) given as ``grid=...``-style ``Path`` ending in
        ``.csv`` / ``.parquet`` (cells looked up).
    l, n, alpha : the axes (default ``5000:60000:12`` × ``1:10`` × replay's alpha); a grid
        source gives its own.
    steps, temp, step_size : the walk; run ``r`` of ``runs`` uses seed ``seed + r``; ``temp``
        in the score's units (default 119 nm for rms, 1 decade for strehl / contrast).
    start_cell : ``(l, n[, alpha])`` or ``"L,N[,ALPHA]"`` (default a random cell per run).
    tol : tolerance of the convergence statistics in the score's units (default 0.1 nm for
        rms, 0.01 decade for strehl / contrast).
    metric : ``rms`` (median residual RMS), or ``strehl`` / ``contrast``: the walk minimises
        log10(1 - Strehl) / log10(contrast), each cell scored as ``grid(metric=...)`` does
        (``wavelength_nm``, ``pad``, ``dark_zone`` as there).
    score : ``"measured"`` or ``"truth"`` (as :func:`replay`).
    retrain_every, blend : rolling EOF axes, as :func:`grid` (the walk moves along them too).
    out : prefix of the walk / convergence tables, PNGs and recording (None: nothing).
    ci_draws, ci_seed : the best cell's 95 % confidence interval (median RMS walks on a log;
        the same resamples as that cell's in ``grid``), 0 for none.
    precision : arithmetic of scoring the cells built, as :func:`grid` (default float32).
    """
    from telemetry_tools.control.bootstrap import check_draws
    from telemetry_tools.search.anneal import AnnealResult, anneal_runs, check_anneal_params

    check_draws(ci_draws)
    from telemetry_tools.control.filters import check_precision

    check_precision(precision)
    from telemetry_tools.search.objectives import objective, objective_defaults
    from telemetry_tools.search.scorers import CachingScorer
    from telemetry_tools.sinks import outputs as sink

    temp, tol = objective_defaults(metric, temp, tol)
    check_anneal_params(steps=steps, temp=temp, step_size=step_size, runs=runs, seed=seed)
    if not (math.isfinite(tol) and tol >= 0):
        raise TTError(f"tol must be >= 0 {objective(metric).units} (got {tol})",
                      params=("tol",))
    outs: dict[str, Path] = {}
    if out is not None:
        outs = sink.output_paths(out, sink.anneal_output_names(runs), force,
                                 {"png": png, "rrd": rrd})
        if "png" not in outs:  # png '' turns every PNG off
            outs.pop("best_png", None)
            outs.pop("convergence_png", None)
    inner, known, grid_table = search_scorer(
        source, l=l, n=n, alpha=alpha, lag=lag, eval_frames=eval_frames, start=start,
        channel=channel, space=space, metric=metric, wavelength_nm=wavelength_nm, pad=pad,
        dark_zone=dark_zone, score=score, retrain_every=retrain_every, blend=blend,
        progress=progress, precision=precision)
    sspace = inner.space
    cell = _start_cell(start_cell, sspace) if start_cell is not None else None
    cache = CachingScorer(inner)
    multi = anneal_runs(cache, runs=runs, steps=steps, temp=temp, step_size=step_size,
                        seed=seed, start=cell, progress=progress)
    sc_text = start_cell if isinstance(start_cell, str) or start_cell is None else \
        ",".join(str(v) for v in start_cell)
    params = {**inner.describe(), "steps": steps, "temp": temp, "step_size": step_size,
              "seed": seed, "runs": runs, "start_cell": sc_text or "random",
              "space": sspace.as_dict(), "grid_table": grid_table}
    conv = multi.convergence(tol=tol) if runs > 1 else None
    res = AnnealResult(multi, cache, params, tol, conv, known=known)
    res.set_best_interval(ci_draws, ci_seed)
    if outs:
        sink.write_anneal_outputs(res, outs, force)
    return res
