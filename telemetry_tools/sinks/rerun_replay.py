"""A replay's results as a rerun recording: RMS series, maps on a frame timeline, spectrum, text.

Entities: ``/rms/<controller>`` (per-frame residual RMS, nm), ``/maps/<kind>/image``
(colour-mapped maps of every k-th evaluation frame, off-pupil pixels transparent, each with its
own symmetric scale and a labelled colour bar ``/maps/<kind>/colorbar``; the float values, NaN
off the pupil, in ``/maps/<kind>/values``), ``/eof/spectrum``
(log10 of the eigenvalues of ``D Dᵀ``), ``/focal/...`` (long-exposure PSF and coronagraphic
images in log10 contrast, short exposures on the frame timeline, contrast curves, residual PSD and
rejection as bar charts), ``/params`` and ``/notes``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from telemetry_tools.sinks.rerun import params_markdown, whole_axis

ORDER = ("eof", "integrator", "no_prediction")
COLOURS = {"eof": [31, 119, 180], "integrator": [214, 39, 40], "no_prediction": [150, 150, 150]}


def _lut(name: str) -> np.ndarray:
    """(256, 3) uint8 colour table of a matplotlib colormap."""
    from matplotlib import colormaps

    return (colormaps[name](np.linspace(0, 1, 256))[:, :3] * 255).astype(np.uint8)


def colour_map(img: np.ndarray, lo: float, hi: float, lut: np.ndarray) -> np.ndarray:
    """(ny, nx) floats -> (ny, nx, 4) RGBA uint8; NaN (off the pupil) fully transparent."""
    v = np.asarray(img, dtype=np.float64)
    ok = np.isfinite(v)
    span = hi - lo if hi > lo else 1.0
    idx = np.clip(((np.where(ok, v, lo) - lo) / span * 255).round(), 0, 255).astype(np.int64)
    out = np.empty((*v.shape, 4), dtype=np.uint8)
    out[..., :3] = lut[idx]
    out[..., 3] = np.where(ok, 255, 0)
    return out


def log_colorbar(rec: Any, entity: str, lo: float, hi: float, lut: np.ndarray, height: int,
                 x: float, unit: str, log: bool = False) -> None:
    """A vertical colour bar image beside a map (``x`` pixels right of it), labelled ticks."""
    import rerun as rr

    h = max(int(height), 8)
    ramp = np.linspace(1, 0, h)[:, None].repeat(max(h // 10, 2), axis=1)
    bar = colour_map(ramp, 0.0, 1.0, lut)
    rec.log(entity, rr.Transform3D(translation=[x, 0, 0]), static=True)
    rec.log(f"{entity}/image", rr.Image(bar), static=True)
    ticks = np.linspace(0, 1, 5)
    vals = lo + (hi - lo) * ticks
    labels = [(f"1e{v:.1f}" if log else f"{v:+.3g}") + (f" {unit}" if unit else "") for v in vals]
    pos = np.stack([np.full(5, bar.shape[1] + 0.5), (1 - ticks) * (h - 1) + 0.5], axis=1)
    rec.log(f"{entity}/ticks", rr.Points2D(pos, radii=0.3, labels=labels, colors=[255, 255, 255],
                                           show_labels=True), static=True)


def _map_ranges(res: Any) -> dict[str, float]:
    """One symmetric colour range per map (each controller's residual its own)."""
    ranges: dict[str, float] = {}
    for key, stack in res.maps.items():
        finite = stack[np.isfinite(stack)]
        lim = float(np.percentile(np.abs(finite), 99.5)) if finite.size else 1.0
        ranges[key] = lim or 1.0
    # Input and prediction share one scale: the prediction should look like the input.
    shared = max(ranges.get("input", 0.0), ranges.get("prediction/eof", 0.0)) or 1.0
    for key in ("input", "prediction/eof"):
        if key in ranges:
            ranges[key] = shared
    return ranges


def replay_blueprint(res: Any) -> Any:
    """Lay out the RMS series, the maps side by side, focal images, the spectrum and the text."""
    import rerun.blueprint as rrb

    ranges = _map_ranges(res)
    unit = res.params.get("units", "nm")

    def name(k: str) -> str:
        return f"{k.replace('/', ' ')} (±{ranges[k]:.3g} {unit})"

    def view(k: str) -> Any:
        # The float values (for analysis) stay in the recording but out of the picture.
        return rrb.Spatial2DView(origin=f"/maps/{k}", name=name(k),
                                 contents=["+ $origin/**", "- $origin/values"])

    map_views = [view("input")] + [view(k) for k in res.maps if k != "input"]
    fr = np.asarray(res.target_frames)
    whole = whole_axis("frame", int(fr[0]), int(fr[-1])) if fr.size else whole_axis("frame")
    rows = [rrb.TimeSeriesView(origin="/rms", name=f"residual RMS ({unit}) per frame, whole evaluation",
                               **whole),
            rrb.Horizontal(*map_views)]
    shares = [2, 3]
    focal = getattr(res, "focal", None)
    if focal is not None:
        names = [k for k in ORDER if k in focal.controllers]
        views = []
        for kind, label in (("coronagraph", "long-exposure coronagraph, log10 contrast"),
                            ("short_coronagraph", "short exposure, log10 contrast")):
            views += [rrb.Spatial2DView(origin=f"/focal/{kind}/{k}", name=f"{k}: {label}")
                      for k in names]
        rows.append(rrb.Horizontal(*views))
        rows.append(rrb.Horizontal(
            rrb.BarChartView(origin="/focal/contrast_curve",
                             name="log10 contrast per 0.5 λ/D ring (ring 0 = axis)"),
            rrb.BarChartView(origin="/focal/rejection_db",
                             name="rejection (dB) per frequency bin"),
            rrb.TextDocumentView(origin="/focal/summary", name="Strehl and contrast")))
        shares += [3, 2]
    rows.append(rrb.Horizontal(
        rrb.BarChartView(origin="/eof/spectrum",
                         name="log10 eigenvalues of D Dᵀ (lag-0 block), descending"),
        rrb.TextDocumentView(origin="/params", name="parameters"),
        rrb.TextLogView(origin="/notes", name="notes")))
    shares.append(2)
    return rrb.Blueprint(rrb.Vertical(*rows, row_shares=shares),
                         rrb.TimePanel(timeline="frame", state="collapsed"), collapse_panels=True)


def log_replay(rec: Any, res: Any) -> None:
    """Log a :class:`~telemetry_tools.playback.engine.ReplayResult` into an open recording."""
    import rerun as rr

    frames = np.asarray(res.target_frames, dtype=np.int64)
    for name, c in res.controllers.items():
        rec.log(f"/rms/{name}", rr.SeriesLines(names=c.label), static=True)
        fr = frames if getattr(c, "frames", None) is None else np.asarray(c.frames, np.int64)
        rec.send_columns(f"/rms/{name}", indexes=[rr.TimeColumn("frame", sequence=fr)],
                         columns=rr.Scalars.columns(scalars=np.asarray(c.rms_nm, np.float64)))
    ranges = _map_ranges(res)
    lut = _lut("RdBu_r")
    unit = res.params.get("units", "nm")
    for key, stack in res.maps.items():
        if stack.ndim == 3:
            lim = ranges[key]
            log_colorbar(rec, f"/maps/{key}/colorbar", -lim, lim, lut, stack.shape[1],
                         stack.shape[2] + 1, unit)
    for i, f in enumerate(res.map_frames):
        rec.set_time("frame", sequence=int(f))
        for key, stack in res.maps.items():
            if stack.ndim == 2:  # vectors without a pupil geometry (modal coefficients, slopes)
                rec.log(f"/maps/{key}", rr.BarChart(np.asarray(stack[i], dtype=np.float64)))
                continue
            lim = ranges[key]
            rec.log(f"/maps/{key}/image", rr.Image(colour_map(stack[i], -lim, lim, lut)))
            # The values themselves (NaN off the pupil), for analysis and for checks.
            rec.log(f"/maps/{key}/values", rr.DepthImage(np.asarray(stack[i], np.float32),
                                                         meter=1.0))
    if res.spectrum is not None:
        s = np.asarray(res.spectrum, dtype=np.float64)
        s = np.sort(s[s > 0])[::-1]
        rec.log("/eof/spectrum", rr.BarChart(np.log10(s)), static=True)
    if getattr(res, "focal", None) is not None:
        log_focal(rec, res)
    params = dict(res.params)
    params.update({k: v for k, v in res.eof_info.items()})
    params.update({f"{k} median {res.params.get('units', 'nm')}":
                   f"{c.summary['median_rms_nm']:.3f}"
                   for k, c in res.controllers.items()})
    rec.log("/params", rr.TextDocument(params_markdown("tt replay", params),
                                       media_type=rr.MediaType.MARKDOWN), static=True)
    for w in res.warnings:
        rec.log("/notes", rr.TextLog(w, level=rr.TextLogLevel.WARN), static=True)


def log_focal(rec: Any, res: Any) -> None:
    """Focal-plane images (log10 raw contrast, one shared scale), curves and the summary."""
    import rerun as rr

    f = res.focal
    lut = _lut("inferno")
    names = [k for k in ORDER if k in f.controllers] + \
        [k for k in f.controllers if k not in ORDER]
    # One log scale for every controller's coronagraphic image, so they compare at a glance.
    hi = max(float(c.coronagraph.max()) for c in f.controllers.values())
    lo_log, hi_log = np.log10(hi) - 5.0, np.log10(hi)
    hi_psf = 0.0
    n = f.focal_pixels
    for k in names:
        c = f.controllers[k]
        img = np.log10(np.maximum(c.coronagraph, 10 ** lo_log))
        rec.log(f"/focal/coronagraph/{k}/image", rr.Image(colour_map(img, lo_log, hi_log, lut)),
                static=True)
        log_colorbar(rec, f"/focal/coronagraph/{k}/colorbar", lo_log, hi_log, lut, n, n + 2,
                     "", log=True)
        psf = np.log10(np.maximum(c.psf, 1e-6))
        rec.log(f"/focal/psf/{k}/image", rr.Image(colour_map(psf, -6.0, hi_psf, lut)),
                static=True)
        colour = COLOURS.get(k, [200, 200, 200])
        rec.log("/focal/contrast_curve/" + k, rr.BarChart(np.log10(np.where(
            np.isfinite(c.curve) & (c.curve > 0), c.curve, 10 ** lo_log)), color=colour),
            static=True)
        with np.errstate(divide="ignore", invalid="ignore"):
            rej = 10 * np.log10(c.rejection[1:])
        rec.log("/focal/rejection_db/" + k, rr.BarChart(np.nan_to_num(rej, nan=0.0,
                                                                      neginf=-100.0),
                                                        color=colour), static=True)
        if c.short_coronagraph is not None:
            # Speckles outshine the mean: a decade more on top, the same floor.
            log_colorbar(rec, f"/focal/short_coronagraph/{k}/colorbar", lo_log, hi_log + 1,
                         lut, n, n + 2, "", log=True)
            for i, pos in enumerate(f.short_index[: len(c.short_coronagraph)]):
                if pos >= len(res.target_frames):
                    break
                rec.set_time("frame", sequence=int(res.target_frames[pos]))
                im = np.log10(np.maximum(c.short_coronagraph[i], 10 ** lo_log))
                rec.log(f"/focal/short_coronagraph/{k}/image",
                        rr.Image(colour_map(im, lo_log, hi_log + 1, lut)))
    rows = "\n".join(f"| {res.controllers[k].label} | {f.controllers[k].strehl:.5f} | "
                     f"{f.controllers[k].contrast:.3g} |" for k in names)
    text = (f"**{f.wavelength_nm:g} nm**, {f.samples_per_lambda_d:g} samples per λ/D, perfect "
            f"coronagraph, dark zone {f.dark_zone[0]:g}–{f.dark_zone[1]:g} λ/D (control radius "
            f"{f.control_radius:g} λ/D)\n\n| controller | Strehl | dark-zone contrast |\n"
            f"|---|---|---|\n{rows}\n")
    rec.log("/focal/summary", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN),
            static=True)
