"""PNG figures of a replay's focal-plane and temporal metrics (matplotlib, Agg backend).

- :func:`images_png`: long-exposure PSFs (top row) and perfect-coronagraph images (bottom row) of
  every controller side by side, log scale, one shared colour bar per row, dark zone outlined;
- :func:`contrast_png`: azimuthal contrast curves (λ/D) with the dark zone shaded;
- :func:`psd_png`: residual PSDs against the open-loop input, and the rejection transfer
  function in Hz with the integrator's and the hold's model curves;
- :func:`rms_series_png`: per-frame residual RMS of every controller over the whole evaluation
  (the paper's WFE figure);
- :func:`mode_variance_png`: per-mode residual variance (DM logs).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from telemetry_tools.sinks.figures import DPI, _pyplot, _save

COLOURS = {"eof": "tab:blue", "integrator": "tab:red", "no_prediction": "tab:gray"}
ORDER = ("eof", "integrator", "no_prediction")


def _names(res: Any) -> list[str]:
    return [k for k in ORDER if k in res.controllers] + \
        [k for k in res.controllers if k not in ORDER]


def _label(res: Any, name: str) -> str:
    return res.controllers[name].label


def images_png(res: Any, path: str | Path, force: bool = False, dpi: int = DPI) -> Path:
    """PSFs and coronagraphic images of every controller, log scale, shared colour bars."""
    from matplotlib.colors import LogNorm

    plt = _pyplot()
    f = res.focal
    names = _names(res)
    ext = f.coordinates[[0, -1]]
    extent = (ext[0], ext[1], ext[0], ext[1])
    fig, axes = plt.subplots(2, len(names), figsize=(4.2 * len(names) + 1.2, 8.4),
                             squeeze=False, constrained_layout=True)
    rows = [("psf", "long-exposure PSF (peak of the perfect PSF = 1)"),
            ("coronagraph", "perfect coronagraph: raw contrast")]
    for r, (key, title) in enumerate(rows):
        stack = [getattr(f.controllers[k], key) for k in names]
        hi = max(float(s.max()) for s in stack)
        lo = hi * (1e-5 if key == "psf" else 1e-4)
        if key == "coronagraph":  # every dark zone on the scale: a floor set by the brightest
            # image drew a 100x better controller (EOF, 1e-7) as black
            dz = [f.controllers[k].contrast for k in names if f.controllers[k].contrast > 0]
            lo = min([lo] + [0.1 * v for v in dz])
        norm = LogNorm(vmin=lo, vmax=hi)
        im = None
        for c, (k, img) in enumerate(zip(names, stack, strict=True)):
            ax = axes[r, c]
            im = ax.imshow(np.clip(img, lo, None), origin="lower", extent=extent, norm=norm,
                           cmap="inferno", interpolation="nearest")
            fc = f.controllers[k]
            sub = (f"Strehl {fc.strehl:.5f}" if key == "psf"
                   else f"dark zone {fc.contrast:.3g}")
            ax.set_title(f"{_label(res, k)}\n{sub}", fontsize=10)
            ax.set_xlabel("x (λ/D)")
            if c == 0:
                ax.set_ylabel(f"{title}\ny (λ/D)")
            if key == "coronagraph":
                t = np.linspace(0, 2 * np.pi, 200)
                for rad in f.dark_zone:
                    ax.plot(rad * np.cos(t), rad * np.sin(t), color="cyan", lw=0.8, ls="--")
        fig.colorbar(im, ax=list(axes[r]), shrink=0.9,
                     label="intensity / perfect PSF peak" if key == "psf" else "raw contrast")
    fig.suptitle(f"{Path(str(res.params.get('log', ''))).name}: {f.wavelength_nm:g} nm, "
                 f"{f.samples_per_lambda_d:g} px per λ/D, dark zone {f.dark_zone[0]:g}–"
                 f"{f.dark_zone[1]:g} λ/D (dashed)", fontsize=11)
    return _save(fig, path, force, dpi)


def contrast_png(res: Any, path: str | Path, force: bool = False, dpi: int = DPI) -> Path:
    """Azimuthal mean raw contrast against separation, every controller, log scale."""
    from telemetry_tools.optics.focal import contrast_curve

    plt = _pyplot()
    f = res.focal
    fig, ax = plt.subplots(figsize=(8, 5.5), constrained_layout=True)
    x = f.curve_radius
    r = np.hypot(*np.meshgrid(f.coordinates, f.coordinates))
    _, perfect = contrast_curve(f.perfect_psf, r, x[1] - x[0], r_max=x[-1] + (x[1] - x[0]) / 2)
    ax.semilogy(x, perfect, color="k", lw=1, ls=":", label="perfect PSF (no coronagraph)")
    for k in _names(res):
        c = f.controllers[k]
        ax.semilogy(x, c.curve, color=COLOURS.get(k), lw=1.8,
                    label=f"{_label(res, k)}: {c.contrast:.3g} in the dark zone")
    ax.axvspan(*f.dark_zone, color="tab:green", alpha=0.12, label="dark zone")
    ax.axvline(f.control_radius, color="tab:green", lw=0.8, ls="--",
               label=f"control radius {f.control_radius:g} λ/D")
    ax.set_xlabel("separation (λ/D)")
    ax.set_ylabel("azimuthal mean raw contrast (perfect coronagraph)")
    ax.set_xlim(0, x[-1])
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=9)
    ax.set_title(f"contrast at {f.wavelength_nm:g} nm, long exposure of {res.split.eval} frames")
    return _save(fig, path, force, dpi)


def psd_png(res: Any, path: str | Path, force: bool = False, dpi: int = DPI) -> Path:
    """Residual PSDs against the open-loop input, and the rejection transfer function."""
    from telemetry_tools.control.temporal import hold_rejection, integrator_rejection

    plt = _pyplot()
    f = res.focal
    fr = f.freqs
    keep = fr > 0
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 5.2), constrained_layout=True)
    a1.loglog(fr[keep], f.input_psd[keep], color="k", lw=1.5, label="open-loop input")
    for k in _names(res):
        a1.loglog(fr[keep], f.controllers[k].psd[keep], color=COLOURS.get(k), lw=1.2,
                  label=_label(res, k))
    a1.set_xlabel("frequency (Hz)")
    a1.set_ylabel("PSD of the residual (nm² / Hz, summed over the pupil)")
    a1.grid(True, which="both", alpha=0.3)
    a1.legend(fontsize=9)
    a1.set_title("temporal power spectra")
    for k in _names(res):
        a2.semilogx(fr[keep], 10 * np.log10(f.controllers[k].rejection[keep]),
                    color=COLOURS.get(k), lw=1.2, label=_label(res, k))
    rate, lag = float(res.params["rate_hz"]), int(res.params["lag"])
    if "integrator" in res.controllers:
        g = float(res.params["gain"])
        model = integrator_rejection(fr[keep], rate, g, lag, float(res.params.get("leak", 0)))
        a2.semilogx(fr[keep], 10 * np.log10(model), color="tab:red", ls="--", lw=0.9,
                    label=f"integrator model (g={g:g}, {lag}-frame delay)")
    if "no_prediction" in res.controllers:
        a2.semilogx(fr[keep], 10 * np.log10(hold_rejection(fr[keep], rate, lag)),
                    color="tab:gray", ls="--", lw=0.9, label="hold model |1 − z^−lag|²")
    a2.axhline(0, color="k", lw=0.6)
    # Model zeros (the hold's at multiples of rate / lag) would stretch the axis to −300 dB.
    measured = np.concatenate([10 * np.log10(f.controllers[k].rejection[keep])
                               for k in res.controllers])
    measured = measured[np.isfinite(measured)]
    a2.set_ylim(max(float(measured.min()) - 5, -120) if measured.size else -60,
                max(float(measured.max()) + 5, 10) if measured.size else 10)
    a2.set_xlabel("frequency (Hz)")
    a2.set_ylabel("rejection: residual PSD / input PSD (dB)")
    a2.grid(True, which="both", alpha=0.3)
    a2.legend(fontsize=9)
    a2.set_title("rejection transfer function")
    return _save(fig, path, force, dpi)


def rms_series_png(res: Any, path: str | Path, force: bool = False, dpi: int = DPI) -> Path:
    """Per-frame residual RMS (nm) of every controller over the whole evaluation window."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(12, 4.8), constrained_layout=True)
    frames = np.asarray(res.target_frames)
    for k in _names(res):
        c = res.controllers[k]
        ax.plot(frames, c.rms_nm, color=COLOURS.get(k), lw=0.6,
                label=f"{c.label}: median {c.summary['median_rms_nm']:.2f} nm")
    ax.set_yscale("log")
    ax.set_xlim(frames[0], frames[-1])
    ax.set_xlabel("frame")
    ax.set_ylabel("residual RMS (nm, piston removed)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=9, loc="upper right")
    ax.set_title(f"wavefront error over the {len(frames)} evaluation frames")
    return _save(fig, path, force, dpi)


def mode_variance_png(res: Any, path: str | Path, force: bool = False, dpi: int = DPI) -> Path:
    """Per-mode residual variance (nm²) of every controller (orthonormal DM modes)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 5), constrained_layout=True)
    for k in _names(res):
        v = res.focal.controllers[k].mode_variance
        ax.semilogy(np.arange(1, v.size + 1), v, color=COLOURS.get(k), lw=1,
                    label=_label(res, k))
    ax.set_xlabel("DM mode index (orthonormal modes over the pupil, pol.DMMetric order)")
    ax.set_ylabel("residual variance (nm²)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=9)
    return _save(fig, path, force, dpi)


def replay_figures(res: Any, folder: str | Path, force: bool = False) -> list[Path]:
    """Every figure of a replay into ``folder`` (created); returns the paths."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    paths = [rms_series_png(res, out / "rms_series.png", force)]
    if res.focal is not None:
        paths += [images_png(res, out / "psf_coronagraph.png", force),
                  contrast_png(res, out / "contrast.png", force),
                  psd_png(res, out / "psd_rejection.png", force)]
        if any(c.mode_variance is not None for c in res.focal.controllers.values()):
            paths.append(mode_variance_png(res, out / "mode_variance.png", force))
    return paths
