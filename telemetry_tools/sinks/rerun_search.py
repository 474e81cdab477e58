"""Searches as rerun recordings: the heat map, per-cell series, annealing walks, parameters.

Entities:

- ``/params``: the inputs and hyper-parameters (Markdown ``TextDocument``);
- ``/grid/median_nm``: the heat map as an ``l × n`` ``Tensor`` (dim names ``l``, ``n``) and
  ``/grid/heatmap`` as a colour-mapped image (rows = ``l``, columns = ``n``) with the values as
  labelled points at the cell centres and the optimum boxed;
- ``/grid/by_n/nN``: median RMS against ``l`` (timeline ``l``), one series per ``n``;
- ``/cells/lL/nN``: a cell's per-frame residual RMS over its evaluation frames
  (timeline ``eval_frame``, the index inside the evaluation window);
- ``/anneal/…``: an annealing walk on the timeline ``step`` (candidate, current and best
  scores) and ``/grid/heatmap/walk``: the sampled points and the accepted path over the map.

Adapters take an open ``rerun.RecordingStream``; see :func:`telemetry_tools.sinks.rerun.rrd_recording`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from telemetry_tools.sinks.rerun import params_markdown, whole_axis


def _alpha_part(a: float) -> str:
    # Entity path parts stay plain (rerun escapes '=', '+', '.').
    return "alpha_" + format(a, "g").replace(".", "p").replace("+", "").replace("-", "m")


def search_blueprint(grid: bool = True, cells: bool = True, anneal: bool = False,
                     label: str = "median RMS (nm)",
                     ranges: dict[str, tuple[int, int]] | None = None,
                     scores: str = "scores (nm)") -> Any:
    """A layout: heat map and parameters on top, series below (``scores``: the annealing
    scores' plot title, with their unit)."""
    import rerun.blueprint as rrb

    top = [rrb.Spatial2DView(origin="/grid/heatmap", name=f"{label}: l rows × n columns"),
           rrb.TextDocumentView(origin="/params", name="parameters")]
    def whole(timeline: str) -> dict[str, Any]:
        # Plots show the whole axis, not the viewer's default window around the time cursor;
        # ``ranges`` (timeline -> first, last) also zooms the x axis onto it.
        return whole_axis(timeline, *(ranges or {}).get(timeline, (None, None)))

    below = []
    if grid:
        below.append(rrb.TimeSeriesView(origin="/grid/by_n", name=f"{label} against l",
                                        **whole("l")))
    if cells:
        below.append(rrb.TimeSeriesView(origin="/cells", name="per-frame RMS (nm) per cell",
                                        **whole("eval_frame")))
    if anneal:
        # One unit per plot: scores (nm), filter builds (count), acceptance (0/1).
        for origin, name in (("/anneal/scores", f"annealing: {scores}"),
                             ("/anneal/builds", "annealing: distinct filters built"),
                             ("/anneal/accepted", "annealing: accepted (1) / rejected (0)"),
                             ("/anneal/convergence", "runs: fraction converged")):
            below.append(rrb.TimeSeriesView(origin=origin, name=name,
                                            **whole("step")))
    # The time panel opens on the timeline the curves are drawn against (l for a grid, step for
    # annealing); the per-cell series live on eval_frame, a click away in the time panel.
    timeline = "step" if anneal else ("l" if grid else "eval_frame")
    return rrb.Blueprint(rrb.Vertical(rrb.Horizontal(*top, column_shares=[3, 2]),
                                      rrb.Horizontal(*below)),
                         rrb.TimePanel(timeline=timeline, state="collapsed"), collapse_panels=True)


def log_params(rec: Any, title: str, params: dict[str, Any]) -> None:
    import rerun as rr

    rec.log("/params", rr.TextDocument(params_markdown(title, params),
                                       media_type=rr.MediaType.MARKDOWN), static=True)


def log_heatmap(rec: Any, values: np.ndarray, l_values: Any, n_values: Any,
                optimum: tuple[int, int] | None = None, units: str = "nm",
                tensor: str = "/grid/median_nm") -> None:
    """The ``l × n`` median-RMS map as a Tensor and as a colour-mapped labelled image."""
    import rerun as rr

    v = np.asarray(values, dtype=np.float64)
    rec.log(tensor, rr.Tensor(v, dim_names=["l", "n"]), static=True)
    finite = v[np.isfinite(v) & (v > 0)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (1.0, 2.0)
    # Colour by log10 of the RMS: EOF grids span orders of magnitude.
    img = np.log10(np.where(np.isfinite(v) & (v > 0), v, hi)).astype(np.float32)
    rec.log("/grid/heatmap", rr.DepthImage(img, meter=1.0, colormap="viridis",
                                           depth_range=(np.log10(lo), np.log10(hi))),
            static=True)
    ii, jj = np.meshgrid(np.arange(v.shape[0]), np.arange(v.shape[1]), indexing="ij")
    pos = np.stack([jj.ravel() + 0.5, ii.ravel() + 0.5], axis=1)
    sfx = f" {units}" if units else ""
    labels = [f"l={int(l_values[i])} n={int(n_values[j])}: {v[i, j]:.3g}{sfx}"
              for i, j in zip(ii.ravel(), jj.ravel(), strict=True)]
    rec.log("/grid/heatmap/cells", rr.Points2D(pos, radii=0.08, labels=labels,
                                               colors=[200, 200, 200], show_labels=True),
            static=True)
    # Axis ticks: l down the left edge, n along the bottom (a 2-D view has no axes of its own).
    rows = np.stack([np.full(v.shape[0], -0.6), np.arange(v.shape[0]) + 0.5], axis=1)
    rec.log("/grid/heatmap/ticks_l", rr.Points2D(
        rows, radii=0.05, labels=[f"l={int(x)}" for x in l_values], colors=[255, 255, 255],
        show_labels=True), static=True)
    cols = np.stack([np.arange(v.shape[1]) + 0.5, np.full(v.shape[1], v.shape[0] + 0.4)], axis=1)
    rec.log("/grid/heatmap/ticks_n", rr.Points2D(
        cols, radii=0.05, labels=[f"n={int(x)}" for x in n_values], colors=[255, 255, 255],
        show_labels=True), static=True)
    if optimum is not None:
        i, j = optimum
        rec.log("/grid/heatmap/optimum",
                rr.Boxes2D(mins=[[j, i]], sizes=[[1, 1]], colors=[255, 0, 0],
                           labels=[f"best: l={int(l_values[i])} n={int(n_values[j])} "
                                   f"{v[i, j]:.3g}{sfx}"]), static=True)


def log_grid(rec: Any, result: Any, params: dict[str, Any] | None = None,
             series: bool = True) -> None:
    """Log a :class:`~telemetry_tools.search.grid.GridResult`: map(s), curves, per-cell series."""
    import rerun as rr

    from telemetry_tools.search.space import Cell

    space = result.space
    opt = result.optimum
    k_opt = space.alpha.index(opt["alpha"]) if opt["alpha"] in space.alpha else 0
    med = result.slice3("median_nm")  # a rolling grid: at the optimum's every and blend
    units = result.params.get("units") or "nm"
    roll = f" every={opt['every']} blend={opt['blend']:g}" if space.rolling else ""
    log_params(rec, "tt grid", {**(params or result.params),
                                "optimum": f"l={opt['l']} n={opt['n']} alpha={opt['alpha']:g}"
                                           f"{roll} median {opt['median_nm']:.4g} {units}"})
    oi = space.index_of(Cell(opt["l"], opt["n"], opt["alpha"], opt.get("every"),
                             opt.get("blend")))
    log_heatmap(rec, med[:, :, k_opt], space.l, space.n, (oi[0], oi[1]), units=units)
    l_seq = np.asarray(space.l, dtype=np.int64)
    for k, a in enumerate(space.alpha):
        for j, n in enumerate(space.n):
            ent = f"/grid/by_n/n{n}" + (f"/{_alpha_part(a)}" if len(space.alpha) > 1 else "")
            rec.log(ent, rr.SeriesLines(names=f"n = {n}"), static=True)
            rec.send_columns(ent, indexes=[rr.TimeColumn("l", sequence=l_seq)],
                             columns=rr.Scalars.columns(scalars=med[:, j, k]))
    if series:
        for s in result.scores:
            if s.rms is None:
                continue
            c = s.cell
            ent = f"/cells/l{c.l}/n{c.n}" + (f"/{_alpha_part(c.alpha)}"
                                             if len(space.alpha) > 1 else "")
            if c.every is not None:  # a rolling grid: one series per retrain schedule
                ent += f"/K{c.every}/b{c.blend:g}".replace(".", "p")
            r = np.asarray(s.rms, dtype=np.float64)
            rec.send_columns(ent, indexes=[rr.TimeColumn("eval_frame",
                                                         sequence=np.arange(r.size))],
                             columns=rr.Scalars.columns(scalars=r))


def log_metric_grid(rec: Any, mg: Any) -> None:
    """Log a :class:`~telemetry_tools.playback.focal.MetricGrid`: the map and the curves against l."""
    import rerun as rr

    space = mg.space
    v = mg.array()
    i, j, k = mg.optimum_index
    o = mg.optimum
    log_params(rec, "tt grid", {**mg.params, "optimum": f"l={o['l']} n={o['n']} "
                                f"alpha={o['alpha']:g} {mg.metric} {o[mg.metric]:.4g}"})
    # Strehl maps span little: colour by the Strehl loss (1 − S) on the same log scale.
    shown = 1.0 - v[:, :, k] if mg.metric == "strehl" else v[:, :, k]
    log_heatmap(rec, shown, space.l, space.n, (i, j), units="",
                tensor=f"/grid/{mg.metric}" if mg.metric != "strehl" else "/grid/strehl_loss")
    l_seq = np.asarray(space.l, dtype=np.int64)
    for kk, a in enumerate(space.alpha):
        for jj, n in enumerate(space.n):
            ent = f"/grid/by_n/n{n}" + (f"/{_alpha_part(a)}" if len(space.alpha) > 1 else "")
            rec.log(ent, rr.SeriesLines(names=f"n = {n}"), static=True)
            rec.send_columns(ent, indexes=[rr.TimeColumn("l", sequence=l_seq)],
                             columns=rr.Scalars.columns(scalars=v[:, jj, kk]))


def log_anneal(rec: Any, run: Any, prefix: str = "/anneal", on_map: bool = True) -> None:
    """Log one :class:`~telemetry_tools.search.anneal.AnnealRun` on the timeline ``step``."""
    import rerun as rr

    w = run.walk
    steps = np.array([x.step for x in w], dtype=np.int64)
    # Entities named after the objective's units: scores/best_nm, scores/best_log10_contrast…
    sfx = run.objective.entity if hasattr(run, "objective") else "nm"
    for name, vals in ((f"scores/candidate_{sfx}", [x.score for x in w]),
                       (f"scores/current_{sfx}", [x.current_score for x in w]),
                       (f"scores/best_{sfx}", [x.best_score for x in w]),
                       ("builds", [x.builds for x in w]),
                       ("accepted", [float(x.accepted) for x in w])):
        ent = f"{prefix}/{name}"
        rec.log(ent, rr.SeriesLines(names=name.rsplit("/", 1)[-1]), static=True)
        rec.send_columns(ent, indexes=[rr.TimeColumn("step", sequence=steps)],
                         columns=rr.Scalars.columns(scalars=np.asarray(vals, np.float64)))
    if on_map:
        idx = np.array([x.index for x in w], dtype=np.float64)
        cur = np.array([run.space.index_of(x.current) for x in w], dtype=np.float64)
        pts = np.stack([idx[:, 1] + 0.5, idx[:, 0] + 0.5], axis=1)
        colors = np.where(np.array([x.accepted for x in w])[:, None],
                          np.array([[255, 255, 255]]), np.array([[255, 60, 60]])).astype(np.uint8)
        # Cumulative views along the step timeline: what had been sampled by then.
        for k in range(len(w)):
            rec.set_time("step", sequence=int(steps[k]))
            rec.log("/grid/heatmap/walk/sampled", rr.Points2D(pts[: k + 1], radii=0.12,
                                                              colors=colors[: k + 1]))
            path = np.stack([cur[: k + 1, 1] + 0.5, cur[: k + 1, 0] + 0.5], axis=1)
            rec.log("/grid/heatmap/walk/path", rr.LineStrips2D([path], colors=[255, 165, 0]))
        rec.reset_time()


def log_convergence(rec: Any, best_so_far: np.ndarray, optimum: float, tol: float = 0.1,
                    units: str = "nm") -> None:
    """Fractions of runs within ``tol`` (``units``) of the optimum and at it, per step."""
    import rerun as rr

    b = np.atleast_2d(np.asarray(best_so_far, dtype=np.float64))
    eps = 1e-9 * max(abs(optimum), 1e-300)
    steps = np.arange(b.shape[1], dtype=np.int64)
    # Fractions and nm on separate entities (separate plots), never one axis.
    for name, vals in ((f"convergence/within_{tol:g}{units}", np.mean(b <= optimum + tol + eps,
                                                                      axis=0)),
                       ("convergence/exact", np.mean(b <= optimum + eps, axis=0)),
                       (f"scores/median_best_{units}", np.median(b, axis=0))):
        ent = f"/anneal/{name}"
        rec.log(ent, rr.SeriesLines(names=name), static=True)
        rec.send_columns(ent, indexes=[rr.TimeColumn("step", sequence=steps)],
                         columns=rr.Scalars.columns(scalars=vals))
