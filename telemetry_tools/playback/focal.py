"""Focal-plane and temporal metrics of a replay's residuals (the glue between replay and optics).

Turns a :class:`~telemetry_tools.playback.telemetry.Telemetry`'s residual rows into OPD at the pupil points
(directly for pupil maps; through the influence functions for DM vectors), then asks
:mod:`telemetry_tools.optics` for the long-exposure PSF, Strehl, perfect-coronagraph image,
contrast curve, residual PSDs and rejection. No files here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from telemetry_tools.control.workspace import work_array
from telemetry_tools.errors import TTError
from telemetry_tools.optics.focal import DEFAULT_WAVELENGTH_NM
from telemetry_tools.progress import ProgressArg

DEFAULT_DARK_ZONE = (3.0, 10.0)


METRICS = ("rms", "strehl", "contrast")


@dataclass(frozen=True)
class FocalConfig:
    """What the focal-plane metrics use: science wavelength (nm), samples per λ/D, dark zone.

    ``dark_zone=None`` takes :data:`DEFAULT_DARK_ZONE`, shrunk to the control radius if the data
    cannot support it (and says so); a dark zone given explicitly beyond it is an error.
    """

    wavelength_nm: float = DEFAULT_WAVELENGTH_NM
    pad: float = 4.0
    dark_zone: tuple[float, float] | None = None
    short_exposures: int = 50
    """Short-exposure images kept per controller for the recording (at the map frames)."""
    precision: str = "float64"
    """Precision of the per-frame intensity-grid FFTs (``FocalPlane(precision=...)``):
    ``"float64"`` (the default) or ``"float32"`` (complex64; fields, Strehl and sums stay
    float64; the reported numbers are tested within 1e-4 relative of float64, 1e-7 on the bench
    log). Not the default: complex64 rounding is ~1e-7 of the image maximum, the level of a
    good dark zone, so faint coronagraphic pixels can be off by their own size, for a 1.05-1.15x
    CPU gain."""


@dataclass
class PupilGeometry:
    """The pupil a stream's rows live on and how to turn them into OPD there."""

    amplitude: np.ndarray  # (ny, nx) bool
    to_opd: Callable[[np.ndarray], np.ndarray]  # rows (k, m) -> OPD (k, m_pupil) nm
    control_radius: float  # λ/D
    control_note: str
    to_modes: Callable[[np.ndarray], np.ndarray] | None = None  # DM vectors -> modes (nm)
    basis: np.ndarray | None = None
    """(p, m_pupil) OPD per unit of a row's value when ``to_opd`` is ``rows @ basis`` (DM
    vectors): the focal plane then forms the OPD block by block instead of for every frame."""
    modes: np.ndarray | None = None
    """(p, p) float64 matrix with ``to_modes(rows) == rows @ modes`` when known: the modal rows
    are then formed into one buffer reused for every controller (fresh pages cost more than the
    GEMM on this machine)."""


def pupil_geometry(tel: Any) -> PupilGeometry:
    """Pupil amplitude and OPD conversion for a telemetry stream (TTError if it has no pupil)."""
    from telemetry_tools.optics.dm import MirrorSurfaces
    from telemetry_tools.optics.focal import (
        actuators_across,
        control_radius_from_actuators,
        pupil_diameter_pixels,
    )

    if tel.mask is not None:
        d = pupil_diameter_pixels(tel.mask)
        return PupilGeometry(np.asarray(tel.mask, bool), lambda r: r, d / 2.0,
                             f"pupil maps of {d} samples across: a corrector that fits them "
                             f"controls up to {d / 2:g} λ/D")
    if isinstance(tel.map_fn, MirrorSurfaces):
        ms = tel.map_fn
        amp = ms.mask.reshape(ms.shape)
        flat = ms.flat_.astype(np.float64)
        n_act = actuators_across(flat.shape[0])
        metric = getattr(tel.rms_fn, "__self__", None)
        to_modes = metric.to_modes if metric is not None and hasattr(metric, "to_modes") else None
        modes = getattr(metric, "modes_", None) if to_modes is not None else None
        if modes is not None and not (isinstance(modes, np.ndarray) and modes.dtype == np.float64
                                      and modes.ndim == 2 and modes.shape[0] == flat.shape[0]):
            modes = None  # not the matrix to_modes multiplies by: use to_modes itself
        return PupilGeometry(amp, lambda r: np.asarray(r, np.float64) @ flat,
                             control_radius_from_actuators(n_act),
                             f"{flat.shape[0]} actuators ≈ {n_act} across (estimated from their "
                             f"number): control radius {n_act / 2:g} λ/D", to_modes, flat, modes)
    raise TTError(f"focal-plane metrics need pupil maps or DM vectors with influence functions; "
                  f"{tel.channel} is in {tel.space} space (use --space actuator, or --metric rms)")


def resolve_dark_zone(config: FocalConfig, geometry: PupilGeometry, extent: float
                      ) -> tuple[tuple[float, float], str | None]:
    """The dark zone to use and a note when the default had to shrink."""
    limit = min(geometry.control_radius, extent)
    if config.dark_zone is not None:
        r_in, r_out = config.dark_zone
        if r_out > limit:
            raise TTError(f"--dark-zone {r_in:g}:{r_out:g} reaches beyond the {limit:g} λ/D the "
                          f"data can control ({geometry.control_note}); use --dark-zone "
                          f"{min(r_in, limit / 2):g}:{limit:g} or less")
        return (r_in, r_out), None
    r_in, r_out = DEFAULT_DARK_ZONE
    if r_out <= limit:
        return (r_in, r_out), None
    dz = (min(r_in, 0.3 * limit), limit)
    return dz, (f"dark zone {dz[0]:g}:{dz[1]:g} λ/D instead of the default "
                f"{r_in:g}:{r_out:g}: {geometry.control_note}")


@dataclass
class ControllerFocal:
    """Focal-plane and temporal results of one controller."""

    strehl: float
    contrast: float
    strehl_frames: np.ndarray
    contrast_frames: np.ndarray
    psf: np.ndarray
    coronagraph: np.ndarray
    curve: np.ndarray
    psd: np.ndarray
    rejection: np.ndarray
    mode_variance: np.ndarray | None = None
    short_psf: np.ndarray | None = None
    short_coronagraph: np.ndarray | None = None


@dataclass
class FocalResult:
    """Focal-plane metrics of every controller of a replay."""

    wavelength_nm: float
    pad: float
    samples_per_lambda_d: float
    focal_pixels: int
    dark_zone: tuple[float, float]
    control_radius: float
    control_note: str
    coordinates: np.ndarray  # (N,) λ/D
    curve_radius: np.ndarray  # (b,) λ/D
    freqs: np.ndarray  # (f,) Hz
    input_psd: np.ndarray  # (f,) nm²/Hz
    perfect_psf: np.ndarray
    controllers: dict[str, ControllerFocal]
    short_index: np.ndarray
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0
    precision: str = "float64"
    """Precision the per-frame focal-plane FFTs ran in (see :class:`FocalConfig`)."""

    def to_json(self) -> dict[str, Any]:
        """What ``tt replay --json`` reports under ``focal``."""
        return {
            "wavelength_nm": self.wavelength_nm, "pad": self.pad,
            "samples_per_lambda_d": self.samples_per_lambda_d, "focal_pixels": self.focal_pixels,
            "dark_zone_lambda_d": list(self.dark_zone),
            "control_radius_lambda_d": self.control_radius, "control_radius_note": self.control_note,
            "coronagraph": "perfect (coherent part of the field removed)",
            "fft_precision": (f"{self.precision}: per-frame focal-plane FFTs in "
                              f"{'complex64' if self.precision == 'float32' else 'complex128'}"
                              + (", fields, Strehl and sums in float64 (within 1e-4 relative "
                                 "of float64, tested)" if self.precision == "float32" else "")),
            "strehl": "on-axis, long exposure (mean over the evaluation frames)",
            "contrast": "mean raw contrast in the dark zone of the long-exposure image, "
                        "normalised to the perfect PSF's peak",
            "controllers": {k: {"strehl": c.strehl, "dark_zone_contrast": c.contrast}
                            for k, c in self.controllers.items()},
            "seconds": round(self.seconds, 3),
        }


def focal_metrics(tel: Any, resid: dict[str, np.ndarray], truth: np.ndarray,
                  config: FocalConfig, short_index: np.ndarray | None = None,
                  progress: ProgressArg = None) -> FocalResult:
    """PSF, Strehl, coronagraphic contrast, PSDs and rejection of each controller's residuals.

    Parameters
    ----------
    tel : Telemetry
    resid : dict of name -> (E, m) residual rows (as the replay scored them)
    truth : (E, m) the open-loop input at the same frames (for the PSD / rejection)
    config : FocalConfig
    short_index : array of int, optional
        Evaluation frames (positions) whose short-exposure images to keep.
    """
    import time

    from telemetry_tools.control.temporal import mean_psd, mode_variance, rejection
    from telemetry_tools.optics.focal import FocalPlane, contrast_curve
    from telemetry_tools.progress import track

    t0 = time.perf_counter()
    geo = pupil_geometry(tel)
    fp = FocalPlane(geo.amplitude, config.wavelength_nm, config.pad,
                    precision=config.precision)
    dz, note = resolve_dark_zone(config, geo, fp.extent)
    notes = [note] if note else []
    idx = np.asarray(short_index if short_index is not None else [], dtype=np.int64)
    idx = idx[: config.short_exposures]
    radius = fp.radius

    work: dict[str, np.ndarray] = {}  # the modal rows of one controller at a time, reused

    def modal(rows: np.ndarray) -> tuple[np.ndarray, float]:
        # DM vectors: PSD of the orthonormal modes (nm), summed over modes = pupil variance.
        if geo.modes is not None:
            return modal_rows(rows, geo.modes, work), 1.0
        if geo.to_modes is not None:
            return geo.to_modes(rows), 1.0
        return rows, 1.0 / rows.shape[1]

    rate = tel.rate if np.isfinite(tel.rate) and tel.rate > 0 else 1.0
    if not (np.isfinite(tel.rate) and tel.rate > 0):
        notes.append("the log records no frame rate: PSD frequencies are in cycles per frame")
    seg = min(len(truth), 1024)
    tin, w_in = modal(np.asarray(truth))
    freqs, p_in = mean_psd(tin, rate, nperseg=seg)
    p_in = p_in * tin.shape[1] * w_in
    out: dict[str, ControllerFocal] = {}
    total = sum(len(r) for r in resid.values())
    with track(progress, total, "focal plane") as bar:
        for name, r in resid.items():
            if geo.basis is not None:  # DM vectors: the OPD is formed block by block
                res = fp.analyse(r, dz, progress=bar, basis=geo.basis)
            else:
                res = fp.analyse(geo.to_opd(r), dz, progress=bar)
            _, curve = contrast_curve(res.coronagraph, radius, 0.5, r_max=fp.extent)
            rm, w = modal(np.asarray(r))
            _, p = mean_psd(rm, rate, nperseg=seg)
            p = p * rm.shape[1] * w
            c = ControllerFocal(
                strehl=float(res.strehl.mean()), contrast=float(res.dark_zone.mean()),
                strehl_frames=res.strehl, contrast_frames=res.dark_zone,
                psf=res.psf, coronagraph=res.coronagraph, curve=curve, psd=p,
                rejection=rejection(p, p_in),
                mode_variance=mode_variance(rm) if geo.to_modes is not None else None)
            if idx.size:
                c.short_psf, c.short_coronagraph = fp.image_pairs(geo.to_opd(np.asarray(r)[idx]),
                                                                  dtype=np.float32)
            out[name] = c
    centres, _ = contrast_curve(fp.perfect_psf(), radius, 0.5, r_max=fp.extent)
    return FocalResult(config.wavelength_nm, config.pad, fp.q, fp.n, dz, geo.control_radius,
                       geo.control_note, fp.coordinates(), centres, freqs, p_in,
                       fp.perfect_psf(), out, idx, notes, time.perf_counter() - t0,
                       fp.precision)


def modal_rows(rows: np.ndarray, modes: np.ndarray, workspace: dict[str, np.ndarray]
               ) -> np.ndarray:
    """``float64(rows) @ modes`` written into ``workspace``'s ``"modal"`` array
    (:func:`~telemetry_tools.control.workspace.work_array`), the same GEMM as
    ``DMMetric.to_modes``; float32 rows are cast a block at a time so no float64 copy of the
    whole series is made. The result is overwritten by the next call."""
    x = np.asarray(rows)
    k = x.shape[0]
    out = work_array(workspace, "modal", k, modes.shape[1])
    if x.dtype == np.float64:
        np.matmul(x, modes, out=out)
        return out
    step = 2048
    tmp = np.empty((min(step, k), x.shape[1]))
    for a in range(0, k, step):
        b = min(a + step, k)
        t = tmp[:b - a]
        t[...] = x[a:b]
        np.matmul(t, modes, out=out[a:b])
    return out


def format_focal(res: Any) -> str:
    """The focal-plane block of ``tt replay``'s table."""
    f: FocalResult = res.focal
    names = list(f.controllers)
    base = [b for b in ("no_prediction", "integrator") if b in f.controllers]
    lines = [f"focal plane at {f.wavelength_nm:g} nm: {f.samples_per_lambda_d:g} samples per λ/D "
             f"({f.focal_pixels}² px), perfect coronagraph, dark zone {f.dark_zone[0]:g}–"
             f"{f.dark_zone[1]:g} λ/D (control radius {f.control_radius:g} λ/D)"]
    head = f"{'controller':<30}{'Strehl':>9}{'contrast':>11}"
    head += "".join(f"{'contrast vs ' + ('hold' if b == 'no_prediction' else 'integ.'):>20}"
                    for b in base)
    lines += [head, "-" * len(head)]
    for name in names:
        c = f.controllers[name]
        row = f"{res.controllers[name].label:<30}{c.strehl:>9.5f}{c.contrast:>11.3g}"
        for b in base:
            row += (f"{'—':>20}" if b == name else
                    f"{f.controllers[b].contrast / c.contrast:>19.2f}×")
        lines.append(row)
    return "\n".join(lines)


def scores(res: Any, metric: str) -> dict[str, float]:
    """Each controller's score by ``metric`` (median RMS nm, long-exposure Strehl, contrast)."""
    if metric == "rms":
        return {k: float(c.summary["median_rms_nm"]) for k, c in res.controllers.items()}
    if res.focal is None:
        raise TTError(f"--metric {metric} needs the focal-plane metrics (drop --no-focal)")
    key = "strehl" if metric == "strehl" else "contrast"
    return {k: float(getattr(c, key)) for k, c in res.focal.controllers.items()}


def frame_metric(tel: Any, metric: str, config: FocalConfig
                 ) -> tuple[Callable[[np.ndarray], np.ndarray], dict[str, Any]]:
    """A per-frame score of residual rows for searches, lower is better, and what it used.

    ``contrast``: the frame's mean raw contrast in the dark zone (the mean over frames is the
    long-exposure contrast ``tt replay`` reports); ``strehl``: ``1 − S`` of the frame (its mean
    is one minus the long-exposure Strehl).
    """
    from telemetry_tools.optics.focal import FocalPlane

    if metric not in ("strehl", "contrast"):
        raise TTError(f"--metric must be one of {', '.join(METRICS)}, got {metric!r}")
    geo = pupil_geometry(tel)
    # The replay's precision, so a grid cell scores what tt replay of that cell prints.
    fp = FocalPlane(geo.amplitude, config.wavelength_nm, config.pad,
                    precision=config.precision)
    dz, note = resolve_dark_zone(config, geo, fp.extent)
    info = {"metric": metric, "wavelength_nm": config.wavelength_nm, "pad": config.pad,
            "samples_per_lambda_d": fp.q, "dark_zone_lambda_d": list(dz),
            "control_radius_lambda_d": geo.control_radius}
    if metric == "contrast":
        info["fft_precision"] = fp.precision
    if note:
        info["note"] = note
    if metric == "strehl":
        def fn(rows: np.ndarray) -> np.ndarray:
            return 1.0 - fp.strehl_frames(geo.to_opd(rows))
    else:
        def fn(rows: np.ndarray) -> np.ndarray:
            if geo.basis is not None:  # DM vectors: the OPD formed block by block
                return fp.analyse(rows, dz, basis=geo.basis).dark_zone
            return fp.analyse(geo.to_opd(rows), dz).dark_zone
    return fn, info


@dataclass
class MetricGrid:
    """A grid scored by a focal-plane metric: one row per cell, the optimum, what it used."""

    frame: Any
    space: Any
    metric: str
    params: dict[str, Any]
    outputs: dict[str, Any] = field(default_factory=dict)
    """Files written from this grid (``{kind: path}``)."""

    def to_dict(self) -> dict[str, Any]:
        """What ``tt grid --metric ... --json`` prints."""
        from telemetry_tools.serialize import jsonable

        return jsonable({"params": self.params, "metric": self.metric, "optimum": self.optimum,
                         "cells": self.frame.to_dict(orient="records"),
                         "outputs": {k: str(v) for k, v in self.outputs.items()}})

    def to_pandas(self) -> Any:
        """One row per cell (a copy of ``frame``)."""
        return self.frame.copy()

    @property
    def label(self) -> str:
        """The metric with its unit, for axes and colour bars."""
        return ("dark-zone raw contrast (long exposure)" if self.metric == "contrast"
                else f"Strehl ratio at {self.params.get('wavelength_nm', 0):g} nm")

    def array(self, column: str | None = None) -> np.ndarray:
        """A column as an array of ``space.shape`` (default the metric)."""
        col = self.metric if column is None else column
        return self.frame[col].to_numpy(dtype=np.float64).reshape(self.space.shape)

    @property
    def optimum_index(self) -> tuple[int, int, int]:
        v = self.array()
        flat = int(np.nanargmax(v) if self.metric == "strehl" else np.nanargmin(v))
        return tuple(int(i) for i in np.unravel_index(flat, v.shape))  # type: ignore[return-value]

    @property
    def alpha_index(self) -> int:
        return self.optimum_index[2]

    @property
    def optimum(self) -> dict[str, Any]:
        i, j, k = self.optimum_index
        return {"l": int(self.space.l[i]), "n": int(self.space.n[j]),
                "alpha": float(self.space.alpha[k]), self.metric: float(self.array()[i, j, k])}

    def format(self) -> str:
        """l rows × n columns of the metric, one block per alpha, then the optimum."""
        p, sp, v = self.params, self.space, self.array()
        hold = self.array(f"hold_{self.metric}")
        lines = [f"EOF grid on {p.get('log', '?')} {p.get('channel', '')}: {p.get('eval')} "
                 f"evaluation frames per cell, scored by {self.label}",
                 f"{p.get('wavelength_nm'):g} nm, {p.get('samples_per_lambda_d'):g} samples per "
                 f"λ/D, dark zone {p['dark_zone_lambda_d'][0]:g}–{p['dark_zone_lambda_d'][1]:g} "
                 "λ/D, perfect coronagraph"]
        if p.get("note"):
            lines.append(f"note: {p['note']}")
        fmt = "{:>11.3e}" if self.metric == "contrast" else "{:>11.5f}"
        corner = "l \\ n"
        for k, a in enumerate(sp.alpha):
            lines += ["", f"alpha = {a:g} {p.get('units', '')}²",
                      f"{corner:>8}" + "".join(f"{n:>11d}" for n in sp.n) + f"  | {'hold':>11}"]
            for i, l in enumerate(sp.l):  # noqa: E741
                cells = "".join(fmt.format(v[i, j, k]) for j in range(len(sp.n)))
                lines.append(f"{l:>8d}{cells}  | " + fmt.format(hold[i, 0, k]).strip().rjust(11))
        o = self.optimum
        lines += ["", f"optimum: l = {o['l']}, n = {o['n']}, alpha = {o['alpha']:g}: "
                  f"{self.metric} {o[self.metric]:.4g}"]
        lines += [f"warning: {w}" for w in p.get("warnings", [])]
        return "\n".join(lines)


def metric_grid(result: Any, scorer: Any, metric: str) -> MetricGrid:
    """Turn a grid scored with :func:`frame_metric` into the metric's long-exposure values.

    The scorer's per-frame values average to the long-exposure contrast (or ``1 − Strehl``), so
    each cell's metric is the mean over its evaluation frames, the number ``tt replay`` prints.
    """
    import pandas as pd

    df = result.frame
    mean = df["mean_nm"].to_numpy(dtype=np.float64)
    hold = {int(v): float(np.mean(scorer.hold_rms(v))) for v in result.space.l}
    h = np.array([hold[int(v)] for v in df["l"]])
    if metric == "strehl":
        value, h = 1.0 - mean, 1.0 - h
        med, p90 = 1.0 - df["median_nm"].to_numpy(), 1.0 - df["p90_nm"].to_numpy()
        names = ("frame_median_strehl", "frame_p10_strehl")
    else:
        value, med, p90 = mean, df["median_nm"].to_numpy(), df["p90_nm"].to_numpy()
        names = ("frame_median_contrast", "frame_p90_contrast")
    out = pd.DataFrame({"l": df["l"], "n": df["n"], "alpha": df["alpha"], "lag": df["lag"],
                        "start": df["start"], "eval": df["eval"], metric: value,
                        f"hold_{metric}": h, names[0]: med, names[1]: p90,
                        "seconds": df["seconds"]})
    params = {k: v for k, v in result.params.items()}
    params["metric"] = metric
    return MetricGrid(out, result.space, metric, params)
