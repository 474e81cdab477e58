"""The figure of a sweep: each log's optimum ``(l, n)`` against its observing conditions."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

LABELS = {"r0_m": "r0 at 500 nm (m)", "wind_ms": "wind speed (m/s)",
          "noise_nm": "slope noise (nm)", "rate_hz": "frame rate (Hz)"}


def optimum_conditions_png(optima: Any, path: str | Path, force: bool = False,
                           title: str | None = None, dpi: int = 100) -> Path:
    """Optimum ``l`` (top) and ``n`` (bottom) of every log against each condition that some log
    records (one column per condition); the log's index when none does. Failed logs are left
    out; the median RMS at the optimum colours the points."""
    from telemetry_tools.sinks.figures import _pyplot, _save

    plt = _pyplot()
    ok = optima[optima["cells"] > 0]
    known = [c for c in LABELS if c in ok and np.isfinite(ok[c].to_numpy(float)).any()]
    # Conditions that differ between logs explain something; a constant one only if none does.
    conds = [c for c in known if len(set(ok[c].dropna())) > 1] or known
    xs = {c: ok[c].to_numpy(float) for c in conds} or {"log": np.arange(len(ok), dtype=float)}
    labels = {**LABELS, "log": "log (no conditions recorded)"}
    fig, axes = plt.subplots(2, len(xs), figsize=(4.2 * len(xs) + 1.0, 7.0), squeeze=False,
                             layout="constrained")
    med = ok["median_nm"].to_numpy(float) if len(ok) else np.zeros(0)
    sc = None
    for j, (c, x) in enumerate(xs.items()):
        for i, (col, name) in enumerate((("l", "optimum l (histories)"),
                                         ("n", "optimum n (frames)"))):
            ax = axes[i, j]
            y = ok[col].to_numpy(float)
            sc = ax.scatter(x, y, c=med, cmap="viridis", s=40, edgecolors="black",
                            linewidths=0.5)
            if col == "n":
                from matplotlib.ticker import MaxNLocator

                ax.yaxis.set_major_locator(MaxNLocator(integer=True))
            ax.set_xlabel(labels[c])
            ax.set_ylabel(name)
            ax.grid(alpha=0.3)
    if sc is not None and len(med):
        fig.colorbar(sc, ax=axes[:, -1], label="median RMS at the optimum (nm)")
    fig.suptitle(title or f"optimum (l, n) of {len(ok)} logs against their conditions")
    return _save(fig, path, force, dpi)
