"""Do two objectives pick different cells? The RMS optimum against a focal-plane optimum.

Each cell of a grid is evaluated on the frames after its own training window (``tt grid``'s
split: the windows nest in ``l``), so two cells of different ``l`` are scored on different
frames. Whether their scores differ beyond what the evaluation frames alone make them differ is
measured here with a moving-block bootstrap of each cell's per-frame series (blocks keep the
frame-to-frame correlation of frozen flow), paired when both cells share their evaluation frames.
Pure numpy; no files.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

# One bootstrap for the whole package (the replay engine's intervals use it too); re-exported.
from telemetry_tools.control.bootstrap import (  # noqa: F401
    block_indices,
    bootstrap_difference,
)
from telemetry_tools.errors import TTError


@dataclass(frozen=True)
class OptimaComparison:
    """The RMS optimum and the focal-plane optimum of one grid, and whether they differ."""

    rms_cell: Any
    metric_cell: Any
    metric: str
    rms_at: dict[str, float]  # median RMS (nm) at both cells
    metric_at: dict[str, float]  # long-exposure metric at both cells
    metric_diff: float  # metric(rms cell) − metric(metric cell): > 0 means the metric cell wins
    metric_se: float
    rms_diff: float  # median RMS(metric cell) − median RMS(rms cell)
    rms_se: float
    hold_metric_ratio: float  # hold's metric on the rms cell's frames / on the metric cell's
    block: int
    draws: int

    @property
    def same(self) -> bool:
        return self.rms_cell == self.metric_cell

    @property
    def z(self) -> float:
        """The metric's difference in bootstrap standard errors (0 when the cells agree)."""
        return 0.0 if self.same or self.metric_se == 0 else self.metric_diff / self.metric_se

    @property
    def differs(self) -> bool:
        """Different cells whose metric differs by more than 2 bootstrap standard errors."""
        return (not self.same) and abs(self.z) > 2.0

    def verdict(self) -> str:
        if self.same:
            return "same cell"
        what = "beyond" if self.differs else "within"
        return (f"different cells, {what} the evaluation noise ({self.metric} differs by "
                f"{abs(self.z):.1f} σ)")

    def as_dict(self) -> dict[str, Any]:
        return {"metric": self.metric, "rms_optimum": self.rms_cell.as_dict(),
                "metric_optimum": self.metric_cell.as_dict(),
                "median_rms_nm": self.rms_at, self.metric: self.metric_at,
                "metric_difference": self.metric_diff, "metric_se": self.metric_se,
                "rms_difference_nm": self.rms_diff, "rms_se_nm": self.rms_se,
                "z": self.z, "same": self.same, "differs": self.differs,
                "hold_metric_ratio": self.hold_metric_ratio,
                "bootstrap": {"block_frames": self.block, "draws": self.draws},
                "verdict": self.verdict()}


def compare_optima(space: Any, rms_series: dict[Any, np.ndarray],
                   metric_series: dict[Any, np.ndarray], metric: str,
                   hold_metric: dict[int, float] | None = None, block: int = 500,
                   draws: int = 1000, seed: int = 0) -> OptimaComparison:
    """Compare the cell of lowest median RMS with the cell of best long-exposure metric.

    Parameters
    ----------
    space : SearchSpace
    rms_series, metric_series : dict of Cell -> (E,) per-frame series
        Per-frame RMS (nm) and per-frame metric (dark-zone contrast, or ``1 − S`` for Strehl:
        lower is better, the long-exposure value is the mean) of every cell.
    metric : "contrast" or "strehl"
    hold_metric : dict of l -> the hold's long-exposure metric on that l's evaluation frames
        (how much the frames alone change the metric between the two cells).
    block, draws, seed : moving-block bootstrap parameters.
    """
    if metric not in ("contrast", "strehl"):
        raise TTError(f"metric must be contrast or strehl, got {metric!r}")
    cells = space.cells()
    med = {c: float(np.median(rms_series[c])) for c in cells}
    mean = {c: float(np.mean(metric_series[c])) for c in cells}
    c_rms = min(cells, key=lambda c: med[c])
    c_met = min(cells, key=lambda c: mean[c])
    paired = c_rms.l == c_met.l
    md, mse = bootstrap_difference(metric_series[c_rms], metric_series[c_met], np.mean, paired,
                                   block, draws, seed)
    rd, rse = bootstrap_difference(rms_series[c_met], rms_series[c_rms], np.median, paired,
                                   block, draws, seed + 1)

    def shown(c: Any) -> float:  # 1 − S back to S for the report
        return 1.0 - mean[c] if metric == "strehl" else mean[c]

    # For Strehl the series are 1 − S, so md = S(metric cell) − S(rms cell): the same sign.
    ratio = float("nan")
    if hold_metric:
        ratio = float(hold_metric[int(c_rms.l)] / hold_metric[int(c_met.l)])
    return OptimaComparison(c_rms, c_met, metric, {"rms_optimum": med[c_rms],
                                                   "metric_optimum": med[c_met]},
                            {"rms_optimum": shown(c_rms), "metric_optimum": shown(c_met)},
                            md, mse, rd, rse, ratio, int(block), int(draws))


def ranking_disagreements(cells: list[Any], rms_series: dict[Any, np.ndarray],
                          metric_series: dict[Any, np.ndarray], block: int = 500,
                          draws: int = 1000, seed: int = 0) -> list[dict[str, Any]]:
    """Pairs of cells that the two scores rank in opposite order, with both differences in
    bootstrap standard errors (paired when the cells share their evaluation frames).

    For a pair ``(a, b)`` listed with ``a`` better by RMS: ``z_rms`` = (median RMS of ``b`` −
    of ``a``) / SE > 0 and ``z_metric`` = (mean metric of ``a`` − of ``b``) / SE > 0 (``b``
    better by the metric). Both above 2: the scores really disagree on that pair.
    """
    out = []
    for i, a in enumerate(cells):
        for b in cells[i + 1:]:
            dr = float(np.median(rms_series[a]) - np.median(rms_series[b]))
            dm = float(np.mean(metric_series[a]) - np.mean(metric_series[b]))
            if dr == 0 or dm == 0 or (dr < 0) == (dm < 0):
                continue
            x, y = (b, a) if dr > 0 else (a, b)  # x: better by RMS, y: better by the metric
            paired = x.l == y.l
            r, rse = bootstrap_difference(rms_series[y], rms_series[x], np.median, paired,
                                          block, draws, seed)
            m, mse = bootstrap_difference(metric_series[x], metric_series[y], np.mean, paired,
                                          block, draws, seed + 1)
            out.append({"rms_better": x.as_dict(), "metric_better": y.as_dict(),
                        "rms_difference_nm": r, "z_rms": r / rse if rse else float("inf"),
                        "metric_difference": m, "z_metric": m / mse if mse else float("inf"),
                        "paired": paired})
    return out


def cell_intervals(space: Any, cells: list[Any], series: list[np.ndarray], level: float = 0.95,
                   draws: int = 1000, seed: int = 0) -> dict[str, np.ndarray]:
    """Confidence intervals on every cell's median and its difference from the best cell.

    Each cell's median gets a circular-block-bootstrap percentile interval with its own block
    length (:func:`telemetry_tools.control.bootstrap.block_length`) and its own random stream
    (``default_rng([seed, flat index of the cell in space])``, so a cell gets the same interval
    in a grid and in a walk). The difference ``median(cell) − median(best)`` is bootstrapped
    **paired** when the two cells share their evaluation frames (same ``l``: both resampled
    with the same blocks, so the frames' common fluctuation cancels); cells of another ``l``
    are scored on other frames, and their difference gets the normal interval ``d ± z σ``
    with ``σ² = σ_cell² + σ_best²`` from the two cells' own intervals (``σ`` = half-width /
    ``z``). A cell is *indistinguishable* from the best when its interval contains 0 (the best
    cell itself is).

    Returns
    -------
    dict of (len(cells),) arrays: ``median_lo_nm``, ``median_hi_nm``, ``ci_block``,
    ``vs_best_lo_nm``, ``vs_best_hi_nm``, ``vs_best_paired``, ``indistinguishable``.
    """
    from statistics import NormalDist

    from telemetry_tools.control.bootstrap import median_ci, median_difference

    k = len(cells)
    xs = [np.asarray(s, dtype=np.float64).ravel() for s in series]
    flat = [int(np.ravel_multi_index(space.index_of(c), space.shape)) for c in cells]
    cis = [median_ci(x, level, draws, [seed, f]) for x, f in zip(xs, flat, strict=True)]
    med = np.array([c.median for c in cis])
    j = int(np.argmin(med))  # the first in cell order on ties, as GridResult.optimum
    z = NormalDist().inv_cdf(0.5 + level / 2.0)
    sig = np.array([(c.high - c.low) / (2.0 * z) for c in cis])
    out = {"median_lo_nm": np.array([c.low for c in cis]),
           "median_hi_nm": np.array([c.high for c in cis]),
           "ci_block": np.array([c.block for c in cis], dtype=np.int64),
           "vs_best_lo_nm": np.zeros(k), "vs_best_hi_nm": np.zeros(k),
           "vs_best_paired": np.zeros(k, dtype=bool),
           "indistinguishable": np.zeros(k, dtype=bool)}
    out["vs_best_paired"][j] = True
    out["indistinguishable"][j] = True
    for i in range(k):
        if i == j:
            continue
        d = med[i] - med[j]
        paired = int(cells[i].l) == int(cells[j].l) and xs[i].size == xs[j].size
        if paired:
            dc = median_difference(xs[i], xs[j], True, level, draws, [seed, flat[i], flat[j]],
                                   max(cis[i].block, cis[j].block))
            lo, hi = dc.low, dc.high
        else:
            h = z * float(np.hypot(sig[i], sig[j]))
            lo, hi = d - h, d + h
        out["vs_best_lo_nm"][i], out["vs_best_hi_nm"][i] = lo, hi
        out["vs_best_paired"][i] = paired
        out["indistinguishable"][i] = lo <= 0.0
    return out
