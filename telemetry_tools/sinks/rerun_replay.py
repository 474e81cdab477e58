"""A replay's results as a rerun recording: RMS series, maps on a frame timeline, spectrum, text."""

from __future__ import annotations

from typing import Any

import numpy as np

from telemetry_tools.sinks.rerun import params_markdown


def replay_blueprint(res: Any) -> Any:
    """Lay out the RMS series, the maps side by side, the spectrum and the parameters."""
    import rerun.blueprint as rrb

    map_views = [rrb.Spatial2DView(origin="/maps/input", name="input")]
    map_views += [rrb.Spatial2DView(origin=f"/maps/{k}", name=k.replace("/", " "))
                  for k in res.maps if k != "input"]
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.TimeSeriesView(origin="/rms",
                               name=f"residual RMS ({res.params.get('units', 'nm')}) per frame"),
            rrb.Horizontal(*map_views),
            rrb.Horizontal(
                rrb.BarChartView(origin="/eof/spectrum", name="eigenvalues of D Dᵀ (lag-0 block)"),
                rrb.TextDocumentView(origin="/params", name="parameters"),
                rrb.TextLogView(origin="/notes", name="notes"),
            ),
            row_shares=[2, 3, 2],
        ),
        collapse_panels=True,
    )


def log_replay(rec: Any, res: Any) -> None:
    """Log a :class:`~telemetry_tools.replay.ReplayResult` into an open recording."""
    import rerun as rr

    frames = np.asarray(res.target_frames, dtype=np.int64)
    for name, c in res.controllers.items():
        rec.log(f"/rms/{name}", rr.SeriesLines(names=c.label), static=True)
        fr = frames if getattr(c, "frames", None) is None else np.asarray(c.frames, np.int64)
        rec.send_columns(f"/rms/{name}", indexes=[rr.TimeColumn("frame", sequence=fr)],
                         columns=rr.Scalars.columns(scalars=np.asarray(c.rms_nm, np.float64)))
    # One symmetric colour range per kind keeps maps comparable across frames.
    ranges: dict[str, float] = {}
    for key, stack in res.maps.items():
        kind = key.split("/")[0]
        finite = stack[np.isfinite(stack)]
        lim = float(np.percentile(np.abs(finite), 99.5)) if finite.size else 1.0
        ranges[kind] = max(ranges.get(kind, 0.0), lim or 1.0)
    ranges["prediction"] = ranges["input"] = max(ranges.get("input", 1.0),
                                                  ranges.get("prediction", 1.0))
    for i, f in enumerate(res.map_frames):
        rec.set_time("frame", sequence=int(f))
        for key, stack in res.maps.items():
            lim = ranges[key.split("/")[0]]
            if stack.ndim == 2:  # vectors without a pupil geometry (modal coefficients, slopes)
                rec.log(f"/maps/{key}", rr.BarChart(np.asarray(stack[i], dtype=np.float64)))
                continue
            img = np.nan_to_num(stack[i], nan=0.0).astype(np.float32)
            rec.log(f"/maps/{key}", rr.DepthImage(img, meter=1.0, colormap="turbo",
                                                  depth_range=(-lim, lim)))
    if res.spectrum is not None:
        rec.log("/eof/spectrum", rr.BarChart(np.asarray(res.spectrum, dtype=np.float64)),
                static=True)
    params = dict(res.params)
    params.update({k: v for k, v in res.eof_info.items()})
    params.update({f"{k} median {res.params.get('units', 'nm')}":
                   f"{c.summary['median_rms_nm']:.3f}"
                   for k, c in res.controllers.items()})
    rec.log("/params", rr.TextDocument(params_markdown("tt replay", params),
                                       media_type=rr.MediaType.MARKDOWN), static=True)
    for w in res.warnings:
        rec.log("/notes", rr.TextLog(w, level=rr.TextLogLevel.WARN), static=True)
