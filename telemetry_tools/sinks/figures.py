"""PNG figures of searches, in the style of the paper (matplotlib, Agg backend).

- :func:`heatmap_png`: median residual RMS over training length ``l`` (rows) × history length
  ``n`` (columns), the value printed in every cell, the optimum boxed;
- :func:`walk_png`: an annealing walk over the heat map: the accepted path (left) and every
  sampled point, accepted or not (right), as in the paper's Figure 5;
- :func:`best_so_far_png`: best median RMS against step, with the step where it came within
  a tolerance of the optimum;
- :func:`convergence_png`: with many runs, the fraction within the tolerance and at the optimum.

Figures have a fixed size in pixels (``size`` inches × ``dpi``), not a tight bounding box.
matplotlib is imported inside the functions.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from telemetry_tools.fileio import atomic_path

DPI = 100


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: str | Path, force: bool, dpi: int) -> Path:
    plt = _pyplot()
    try:
        with atomic_path(path, force=force, suffix=".png") as tmp:
            fig.savefig(str(tmp), dpi=dpi, format="png")
    finally:
        plt.close(fig)
    return Path(path)


def _fmt(v: float) -> str:
    if not np.isfinite(v):
        return "—"
    a = abs(v)
    if a >= 1000:
        return f"{v:.3g}"
    if a >= 100:
        return f"{v:.0f}"
    if a >= 10:
        return f"{v:.1f}"
    return f"{v:.2f}"


def _draw_heatmap(ax: Any, values: np.ndarray, l_values: Sequence[int],
                  n_values: Sequence[int], optimum: tuple[int, int] | None,
                  annotate: bool = True, colorbar: bool = True, units: str = "nm",
                  label: str | None = None, log: bool | None = None,
                  marks: np.ndarray | None = None) -> Any:
    """Draw the heat map (rows = l, columns = n) on ``ax``; return the image.

    ``label`` names the values (default: median residual RMS in ``units``); ``marks`` (bool,
    the shape of ``values``) outlines cells dashed (those indistinguishable from the optimum).
    """
    label = label or f"median residual RMS ({units})"
    from matplotlib.colors import LogNorm, Normalize
    from matplotlib.patches import Rectangle

    v = np.asarray(values, dtype=np.float64)
    finite = v[np.isfinite(v) & (v > 0)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (1.0, 2.0)
    # EOF grids span orders of magnitude (340 nm for l < m·n, 0.5 nm at the optimum): a log
    # colour scale keeps the good corner readable.
    if log is None:
        log = hi / max(lo, 1e-300) > 20
    norm = LogNorm(lo, hi) if log and lo < hi else Normalize(lo, hi)
    text = _fmt if "RMS" in label else (lambda x: f"{x:.3g}" if np.isfinite(x) else "—")
    im = ax.imshow(v, origin="lower", aspect="auto", cmap="viridis", norm=norm,
                   interpolation="nearest")
    ax.set_xticks(range(len(n_values)), [str(n) for n in n_values])
    ax.set_yticks(range(len(l_values)), [f"{int(x):,}" for x in l_values])
    ax.set_xlabel("history length n (frames)")
    ax.set_ylabel("training length l (histories)")
    if annotate and v.size <= 600:
        fs = 8 if v.shape[1] <= 12 else 6
        cmap = im.get_cmap()
        for i in range(v.shape[0]):
            for j in range(v.shape[1]):
                rgba = cmap(norm(v[i, j])) if np.isfinite(v[i, j]) else (1, 1, 1, 1)
                lum = 0.299 * rgba[0] + 0.587 * rgba[1] + 0.114 * rgba[2]
                ax.text(j, i, text(v[i, j]), ha="center", va="center", fontsize=fs,
                        color="black" if lum > 0.5 else "white")
    if marks is not None:
        for i, j in zip(*np.nonzero(np.asarray(marks, dtype=bool)), strict=True):
            if optimum is None or (i, j) != tuple(optimum):
                ax.add_patch(Rectangle((j - 0.42, i - 0.42), 0.84, 0.84, fill=False,
                                       edgecolor="red", linewidth=1.3, linestyle="--"))
    if optimum is not None:
        i, j = optimum
        ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="red",
                               linewidth=2.5))
    if colorbar:
        cb = ax.figure.colorbar(im, ax=ax)
        cb.set_label(label)
    return im


def heatmap_png(values: np.ndarray, l_values: Sequence[int], n_values: Sequence[int],
                path: str | Path, force: bool = False, title: str | None = None,
                optimum: tuple[int, int] | None = None, size: tuple[float, float] = (8.0, 6.0),
                dpi: int = DPI, units: str = "nm", label: str | None = None,
                log: bool | None = None, marks: np.ndarray | None = None,
                marks_label: str | None = None) -> Path:
    """Heat map of ``values`` (``len(l_values)`` × ``len(n_values)``, in ``units``) to a PNG.

    ``optimum`` is the ``(i_l, i_n)`` to box; default the lowest finite value. ``label`` names
    the values and their unit (colour bar); ``log`` forces a log colour scale (default: when the
    values span more than a factor 20). ``marks``: cells outlined dashed, explained by
    ``marks_label`` under the title.
    """
    plt = _pyplot()
    v = np.asarray(values, dtype=np.float64)
    if optimum is None and np.isfinite(v).any():
        optimum = tuple(int(x) for x in np.unravel_index(np.nanargmin(v), v.shape))
    fig, ax = plt.subplots(figsize=size, layout="constrained")
    label = label or f"median residual RMS ({units})"
    _draw_heatmap(ax, v, l_values, n_values, optimum, units=units, label=label, log=log,
                  marks=marks)
    if optimum is not None:
        i, j = optimum
        value = f"{_fmt(v[i, j])} {units}" if "RMS" in label else f"{v[i, j]:.4g}"
        best = f"best: l = {int(l_values[i]):,}, n = {n_values[j]}, {value}"
        if marks_label:
            best += f"\n{marks_label}"
        ax.set_title(f"{title}\n{best}" if title else best, fontsize=11)
    elif title:
        ax.set_title(title)
    return _save(fig, path, force, dpi)


def grid_heatmap_png(result: Any, path: str | Path, force: bool = False,
                     alpha: float | None = None, title: str | None = None, **kw: Any) -> Path:
    """Heat map of a :class:`~telemetry_tools.search.grid.GridResult` (one alpha)."""
    space = result.space
    opt = result.optimum
    a = opt["alpha"] if alpha is None else float(alpha)
    k = min(range(len(space.alpha)), key=lambda q: abs(space.alpha[q] - a))
    v = result.slice3("median_nm")[:, :, k]
    units = result.params.get("units") or "nm"  # the log's (V, counts, ...) when not OPD
    kw.setdefault("units", units)
    if title is None:
        title = f"EOF median residual RMS ({units})"
    # Which slice is drawn, whoever wrote the title: a rolling map without its K and b reads as
    # the static filter's.
    if len(space.alpha) > 1 or alpha is not None:
        title += f", alpha = {space.alpha[k]:g}"
    if space.rolling:
        title += f", rolling K = {opt['every']}, b = {opt['blend']:g}"
    marks, text = grid_marks(result, k)
    kw.setdefault("marks", marks)
    kw.setdefault("marks_label", text)
    return heatmap_png(v, space.l, space.n, path, force, title, **kw)


def grid_marks(result: Any, k: int) -> tuple[np.ndarray | None, str | None]:
    """The cells of alpha ``k`` indistinguishable from the grid's optimum, and what the
    dashed outline means (None when the grid has no confidence intervals)."""
    if "indistinguishable" not in result.frame:
        return None, None
    b = result.params.get("bootstrap") or {}
    marks = result.slice3("indistinguishable")[:, :, k] > 0.5
    lvl = f"{100 * b.get('level', 0.95):g} %"
    return marks, (f"dashed: indistinguishable from the best ({lvl} bootstrap of the "
                   "difference, paired at the same l)")


def draw_grid_heatmap(result: Any, ax: Any = None, alpha: float | None = None) -> Any:
    """The heat map of :func:`grid_heatmap_png` on a matplotlib Axes (default a new figure, in
    whatever backend is active: inline in a notebook); returns the Axes."""
    import matplotlib.pyplot as plt

    space = result.space
    a = result.optimum["alpha"] if alpha is None else float(alpha)
    k = min(range(len(space.alpha)), key=lambda q: abs(space.alpha[q] - a))
    v = result.slice3("median_nm")[:, :, k]
    units = result.params.get("units") or "nm"
    if ax is None:
        _fig, ax = plt.subplots(figsize=(8.0, 6.0), layout="constrained")
    optimum = (tuple(int(x) for x in np.unravel_index(np.nanargmin(v), v.shape))
               if np.isfinite(v).any() else None)
    marks, text = grid_marks(result, k)
    _draw_heatmap(ax, v, space.l, space.n, optimum, units=units, marks=marks)
    if optimum is not None:
        i, j = optimum
        ax.set_title(f"EOF median residual RMS ({units}), alpha = {space.alpha[k]:g}\n"
                     f"best: l = {int(space.l[i]):,}, n = {space.n[j]}, "
                     f"{_fmt(v[i, j])} {units}" + (f"\n{text}" if text else ""), fontsize=11)
    return ax


def walk_png(values: np.ndarray, l_values: Sequence[int], n_values: Sequence[int],
             walk: Any, path: str | Path, force: bool = False, title: str | None = None,
             size: tuple[float, float] = (14.0, 6.0), dpi: int = DPI, units: str = "nm",
             label: str | None = None, log: bool | None = None) -> Path:
    """Annealing walk over the heat map: accepted path (left), every sampled point (right).

    ``walk`` is an :class:`~telemetry_tools.search.anneal.AnnealRun` (only the ``l`` and ``n``
    axes are drawn; with several alphas, ``values`` is the slice to draw under the walk).
    ``label`` / ``log``: colour bar label and scale of ``values`` (default median RMS).
    """
    plt = _pyplot()
    v = np.asarray(values, dtype=np.float64)
    idx = np.array([w.index for w in walk.walk])
    acc = np.array([w.accepted for w in walk.walk])
    cur = np.array([walk.space.index_of(w.current) for w in walk.walk])
    best = walk.space.index_of(walk.best)
    fig, axes = plt.subplots(1, 2, figsize=size, layout="constrained")
    for ax in axes:
        _draw_heatmap(ax, v, l_values, n_values, (best[0], best[1]), annotate=v.size <= 150,
                      colorbar=ax is axes[1], units=units, label=label, log=log)
    # The path of the current cell, with a little jitter so repeated visits stay visible.
    rng = np.random.default_rng(0)
    jit = rng.uniform(-0.12, 0.12, size=(len(cur), 2))
    axes[0].plot(cur[:, 1] + jit[:, 1], cur[:, 0] + jit[:, 0], "-", color="white", lw=1.0,
                 alpha=0.8)
    axes[0].plot(cur[0, 1], cur[0, 0], "o", ms=10, mfc="none", mec="orange", mew=2,
                 label="start")
    axes[0].plot(best[1], best[0], "*", ms=16, color="red", label="best")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(f"walk: accepted cells ({int(acc[1:].sum())} of {len(acc) - 1} steps)")
    axes[1].scatter(idx[acc, 1] + jit[acc, 1], idx[acc, 0] + jit[acc, 0], s=14, c="white",
                    edgecolors="black", linewidths=0.4, label="accepted")
    axes[1].scatter(idx[~acc, 1] + jit[~acc, 1], idx[~acc, 0] + jit[~acc, 0], s=14, c="red",
                    marker="x", linewidths=0.8, label="rejected")
    axes[1].legend(loc="upper right", fontsize=8)
    axes[1].set_title(f"every sampled point ({len(idx)}; {walk.builds} distinct builds)")
    if title:
        fig.suptitle(title)
    return _save(fig, path, force, dpi)


def best_so_far_png(best_so_far: np.ndarray, path: str | Path, force: bool = False,
                    optimum: float | None = None, tol: float = 0.1, title: str | None = None,
                    size: tuple[float, float] = (10.0, 4.5), dpi: int = DPI,
                    units: str = "nm", label: str = "median RMS") -> Path:
    """Best score (``label`` in ``units``, default median RMS) against step for one run
    ``(steps + 1,)`` or many ``(R, steps + 1)``.

    With several runs the median over runs and the 10–90 % band are drawn. A dashed line marks
    the first step within ``tol`` nm of ``optimum`` (of the median curve).
    """
    plt = _pyplot()
    b = np.atleast_2d(np.asarray(best_so_far, dtype=np.float64))
    steps = np.arange(b.shape[1])
    fig, axes = plt.subplots(1, 2, figsize=size, layout="constrained")
    zoom = min(b.shape[1] - 1, 20)
    for ax, last in zip(axes, (b.shape[1] - 1, zoom), strict=True):
        sl = slice(0, last + 1)
        if b.shape[0] == 1:
            ax.step(steps[sl], b[0, sl], where="post", color="C0", label="best so far")
        else:
            med = np.median(b, axis=0)
            ax.fill_between(steps[sl], np.percentile(b, 10, axis=0)[sl],
                            np.percentile(b, 90, axis=0)[sl], step="post", alpha=0.3,
                            color="C0", label="10–90 % of runs")
            ax.step(steps[sl], med[sl], where="post", color="C0",
                    label=f"median of {b.shape[0]} runs")
        if optimum is not None:
            ax.axhline(optimum, color="gray", lw=0.8)
            curve = b[0] if b.shape[0] == 1 else np.median(b, axis=0)
            hit = np.flatnonzero(curve <= optimum + tol + 1e-12)
            if hit.size:
                ax.axvline(hit[0], ls="--", color="k",
                           label=f"within {tol:g} {units} at step {hit[0]}")
        ax.set_xlabel("step")
        ax.set_ylabel(f"best {label} ({units})")
        ax.set_xlim(0, max(last, 1))
        lo, hi = float(np.nanmin(b)), float(np.nanmax(b))
        if lo > 0 and hi / lo > 20:  # EOF scores span decades (hundreds of nm to < 1 nm)
            ax.set_yscale("log")
        ax.legend(fontsize=8)
    axes[0].set_title("full run")
    axes[1].set_title(f"first {zoom} steps")
    if title:
        fig.suptitle(title)
    return _save(fig, path, force, dpi)


def convergence_png(best_so_far: np.ndarray, optimum: float, path: str | Path,
                    force: bool = False, tol: float = 0.1, title: str | None = None,
                    size: tuple[float, float] = (8.0, 5.0), dpi: int = DPI,
                    units: str = "nm") -> Path:
    """Fraction of runs within ``tol`` (in ``units``) of the optimum, and exactly at it, against step."""
    plt = _pyplot()
    b = np.atleast_2d(np.asarray(best_so_far, dtype=np.float64))
    eps = 1e-9 * max(abs(optimum), 1e-300)
    steps = np.arange(b.shape[1])
    within = np.mean(b <= optimum + tol + eps, axis=0)
    exact = np.mean(b <= optimum + eps, axis=0)
    fig, ax = plt.subplots(figsize=size, layout="constrained")
    ax.step(steps, within, where="post", label=f"within {tol:g} {units} of the best cell")
    ax.step(steps, exact, where="post", label="at the best cell")
    ax.set_xscale("symlog", linthresh=1)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("step")
    ax.set_ylabel(f"fraction of {b.shape[0]} runs")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(title or "simulated annealing convergence")
    return _save(fig, path, force, dpi)


def heatmap_panels_png(panels: Sequence[tuple[np.ndarray, Sequence[int], Sequence[int], str]],
                       path: str | Path, force: bool = False, title: str | None = None,
                       panel_size: tuple[float, float] = (6.0, 5.0), dpi: int = DPI) -> Path:
    """Heat maps side by side (the paper's three-panel figures): ``(values, l, n, title)`` each.

    Each panel has its own colour scale and its optimum boxed.
    """
    plt = _pyplot()
    k = len(panels)
    fig, axes = plt.subplots(1, k, figsize=(panel_size[0] * k, panel_size[1]),
                             layout="constrained", squeeze=False)
    for ax, (values, l_values, n_values, sub) in zip(axes[0], panels, strict=True):
        v = np.asarray(values, dtype=np.float64)
        opt = tuple(int(x) for x in np.unravel_index(np.nanargmin(v), v.shape))
        _draw_heatmap(ax, v, l_values, n_values, opt)
        ax.set_title(f"{sub}\nbest l = {int(l_values[opt[0]]):,}, n = {n_values[opt[1]]}: "
                     f"{_fmt(v[opt])} nm", fontsize=10)
    if title:
        fig.suptitle(title)
    return _save(fig, path, force, dpi)
