"""Full grids over ``l × n (× alpha)`` and the range syntax of the command line.

:func:`run_grid` hands every cell of the space to the scorer in one batch, so a scorer that
shares work (the EOF scorer: one streaming pass, one Cholesky per ``l`` per ``alpha`` for every
``n``) does so across the whole grid. The result is a pandas DataFrame with one row per cell and
the optimum (lowest median residual RMS).

Ranges (``--l``, ``--n``, ``--alpha``):

- ``start:stop:count``: ``count`` evenly spaced values from ``start`` to ``stop`` inclusive,
  rounded to integers for ``l`` and ``n``; geometric spacing for ``alpha`` (a scale parameter);
- ``start:stop`` (integers only): every integer from ``start`` to ``stop``;
- ``a,b,c``: a list, strictly increasing; a single number is a one-value axis.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.search.scorers import CellScore, Scorer
from telemetry_tools.search.space import SearchSpace

COLUMNS = ("l", "n", "alpha", "lag", "start", "eval", "median_nm", "mean_nm", "p90_nm",
           "hold_nm", "seconds")
# Added when the cells' per-frame series are known (search.compare.cell_intervals).
CI_COLUMNS = ("median_lo_nm", "median_hi_nm", "ci_block", "vs_best_lo_nm", "vs_best_hi_nm",
              "vs_best_paired", "indistinguishable")
#: The columns of a rolling EOF grid (``every`` = K frames between retrains, ``blend`` = b).
ROLLING_COLUMNS = COLUMNS[:3] + ("every", "blend") + COLUMNS[3:]


def _number(text: str, integer: bool, flag: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise TTError(f"{flag} value {text!r} is not a number; use start:stop:count or a,b,c"
                      ) from None
    if not math.isfinite(v):
        raise TTError(f"{flag} value {text!r} is not finite")
    if integer and v != int(v):
        raise TTError(f"{flag} value {text!r} must be a whole number of frames")
    return v


def parse_range(text: str, integer: bool = True, name: str = "l",
                minimum: float = 1, linear: bool = False) -> tuple:
    """Parse a range (``start:stop:count``, ``start:stop``, ``a,b,c``) into a strictly
    increasing tuple; errors name the argument ``name`` (the command line shows its flag).
    ``linear``: a real axis spaced evenly (``blend``) rather than geometrically (``alpha``)."""
    try:
        return _parse_range(text, integer, name, minimum, linear)
    except TTError as exc:
        raise TTError(str(exc), params=(name,)) from None


def _parse_range(text: str, integer: bool = True, name: str = "l",
                 minimum: float = 1, linear: bool = False) -> tuple:
    """Parse a range of the command line into a strictly increasing tuple.

    Parameters
    ----------
    text : str
        ``start:stop:count``, ``start:stop`` (integers) or ``a,b,c``.
    integer : bool
        Integer axis (``l``, ``n``: linear spacing, rounded) or real (``alpha``: geometric).
    name : str
        The argument name for messages (the command line renders ``l`` as ``--l``).
    minimum : float
        Smallest allowed value.
    """
    flag = name
    t = (text or "").strip()
    if not t:
        raise TTError(f"{flag} is empty; give start:stop:count (e.g. 5000:60000:12) or a list a,b,c")
    if ":" in t:
        parts = [p.strip() for p in t.split(":")]
        if len(parts) not in (2, 3) or not all(parts):
            raise TTError(f"{flag} {t!r} is not start:stop or start:stop:count")
        a, b = (_number(p, integer, flag) for p in parts[:2])
        if b < a:
            raise TTError(f"{flag} {t!r} is reversed (stop {parts[1]} < start {parts[0]}); "
                          f"write {parts[1]}:{parts[0]}" + (f":{parts[2]}" if len(parts) == 3
                                                            else ""))
        if len(parts) == 2:
            if not integer:
                raise TTError(f"{flag} {t!r} needs a count for a real axis: start:stop:count")
            values = list(range(int(a), int(b) + 1))
        else:
            cnt = _number(parts[2], True, flag)
            if cnt < 1:
                raise TTError(f"{flag} {t!r} asks for {int(cnt)} values; the count must be >= 1")
            cnt = int(cnt)
            if cnt == 1 and a != b:
                raise TTError(f"{flag} {t!r} asks for 1 value between two different ends; "
                              f"give a count >= 2 or a single value")
            if integer:
                raw = np.linspace(a, b, cnt)
                values = [int(v) for v in np.rint(raw)]
                if len(set(values)) != len(values):
                    raise TTError(f"{flag} {t!r} repeats values after rounding to whole frames; "
                                  f"use a count of at most {int(b - a) + 1}")
            elif linear:
                values = [float(v) for v in np.linspace(a, b, cnt)]
                if len(set(values)) != len(values):
                    raise TTError(f"{flag} {t!r} repeats a value; give a count of 1 or "
                                  "different ends")
            else:
                if a <= 0 and cnt > 1:
                    raise TTError(f"{flag} {t!r} is spaced geometrically and needs start > 0; "
                                  "list 0 explicitly (e.g. 0,0.1,1,10)")
                values = [float(v) for v in np.geomspace(a, b, cnt)] if cnt > 1 else [a]
                if len(set(values)) != len(values):
                    raise TTError(f"{flag} {t!r} repeats a value; give a count of 1 or "
                                  "different ends")
    else:
        items = [p.strip() for p in t.split(",")]
        if not all(items):
            raise TTError(f"{flag} {t!r} has an empty item; write a,b,c")
        values = [_number(p, integer, flag) for p in items]
        values = [int(v) for v in values] if integer else [float(v) for v in values]
        for x, y in zip(values, values[1:], strict=False):
            if y <= x:
                raise TTError(f"{flag} {t!r} is not strictly increasing ({y:g} after {x:g}); "
                              "list values in increasing order without repeats")
    if values[0] < minimum:
        raise TTError(f"{flag} {t!r} goes below {minimum:g}; every value must be >= {minimum:g}")
    return tuple(values)


def space_from_args(l_text: str, n_text: str, alpha_text: str = "1") -> SearchSpace:
    """A SearchSpace from the three range strings of the command line."""
    return SearchSpace(parse_range(l_text, True, "l"), parse_range(n_text, True, "n"),
                       parse_range(alpha_text, False, "alpha", minimum=0.0))


@dataclass
class GridResult:
    """A finished grid: one row per cell (``frame``), the optimum, the per-cell scores.

    ``frame`` columns: ``l, n, alpha, lag, start, eval, median_nm, mean_nm, p90_nm`` (the cell's
    per-frame residual RMS statistics), ``hold_nm`` (median RMS of no prediction on the same
    evaluation frames, NaN when the scorer has no data), ``seconds`` (the cell's share of the
    wall time); with the cells' per-frame series (EOF grids), the confidence interval of each
    median ``median_lo_nm, median_hi_nm`` (block length ``ci_block`` frames), the interval of
    the difference from the optimum ``vs_best_lo_nm, vs_best_hi_nm`` (``vs_best_paired``: on
    the same frames), ``indistinguishable`` (that interval contains 0) and the hold's
    ``hold_lo_nm, hold_hi_nm``; ``params["bootstrap"]`` says how
    (:func:`telemetry_tools.search.compare.cell_intervals`).
    """

    frame: Any
    space: SearchSpace
    scores: list[CellScore]
    params: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    outputs: dict[str, Any] = field(default_factory=dict)
    """Files written from this result (``{kind: path}``: csv, parquet, png, rrd)."""

    def to_pandas(self) -> Any:
        """One row per cell (a copy of ``frame``): ``l, n, alpha, …, median_nm, …``."""
        return self.frame.copy()

    def to_dict(self) -> dict[str, Any]:
        """What ``tt grid --json`` prints: params, optimum, cells and outputs (JSON types)."""
        from telemetry_tools.serialize import jsonable

        return jsonable({"params": self.params, "optimum": self.optimum,
                         "cells": self.frame.to_dict(orient="records"),
                         "outputs": {k: str(v) for k, v in self.outputs.items()}})

    def plot(self, ax: Any = None, alpha: float | None = None) -> Any:
        """Heat map of the median RMS (rows ``l``, columns ``n``) for one alpha (default the
        optimum's), the optimum boxed, on ``ax`` (default a new figure). Returns the Axes."""
        from telemetry_tools.sinks.figures import draw_grid_heatmap

        return draw_grid_heatmap(self, ax=ax, alpha=alpha)

    @property
    def optimum(self) -> dict[str, Any]:
        """The row with the lowest median RMS (the first in grid order if several tie), with
        its confidence interval and the count of other cells indistinguishable from it when
        the grid has them."""
        k = int(np.argmin(self.frame["median_nm"].to_numpy()))
        row = self.frame.iloc[k]
        out = {"l": int(row["l"]), "n": int(row["n"]), "alpha": float(row["alpha"])}
        if self.space.rolling:
            out.update(every=int(row["every"]), blend=float(row["blend"]))
        out |= {"median_nm": float(row["median_nm"]), "mean_nm": float(row["mean_nm"]),
                "p90_nm": float(row["p90_nm"])}
        if "median_lo_nm" in self.frame:  # its confidence interval (params["bootstrap"])
            out["median_ci_nm"] = [float(row["median_lo_nm"]), float(row["median_hi_nm"])]
            out["indistinguishable_cells"] = int(self.frame["indistinguishable"].sum()) - 1
        return out

    def median_table(self, alpha: float | None = None) -> Any:
        """``l`` rows × ``n`` columns of median RMS (nm) for one alpha (default the optimum's;
        a rolling grid: at the optimum's ``every`` and ``blend``)."""
        a = self.optimum["alpha"] if alpha is None else float(alpha)
        keep = np.isclose(self.frame["alpha"].to_numpy(), a, rtol=1e-12, atol=0)
        if self.space.rolling:
            o = self.optimum
            keep &= (self.frame["every"].to_numpy() == o["every"]) & \
                (self.frame["blend"].to_numpy() == o["blend"])
        return self.frame[keep].pivot(index="l", columns="n", values="median_nm")

    def array(self, column: str = "median_nm") -> np.ndarray:
        """A column as an array of ``space.shape`` (frame rows are in grid C order)."""
        return self.frame[column].to_numpy(dtype=np.float64).reshape(self.space.shape)

    def slice3(self, column: str = "median_nm") -> np.ndarray:
        """:meth:`array` as ``(l, n, alpha)``: a rolling grid's at the optimum's ``every`` and
        ``blend`` (what the heat maps draw); a plain grid's whole array."""
        v = self.array(column)
        if not self.space.rolling:
            return v
        o = self.optimum
        return v[:, :, :, self.space.every.index(o["every"]),
                 self.space.blend.index(o["blend"])]


def run_grid(scorer: Scorer, space: SearchSpace | None = None, ci_draws: int = 1000,
             ci_seed: int = 0, ci_level: float = 0.95) -> GridResult:
    """Score every cell of ``space`` (default the scorer's) in one batch; see module docs.

    ``ci_draws`` bootstrap resamples (0: none) give each cell's median a confidence interval
    and mark the cells indistinguishable from the optimum, when the scorer keeps the series.
    """
    import pandas as pd

    from telemetry_tools.control.bootstrap import check_draws, check_level

    ci_draws, ci_level = check_draws(ci_draws), check_level(ci_level)

    space = scorer.space if space is None else space
    cells = space.cells()
    t0 = time.perf_counter()
    scores = scorer.evaluate(cells)
    seconds = time.perf_counter() - t0
    params = dict(scorer.describe())
    # The baseline each cell must beat: no prediction on the same evaluation frames.
    hold: dict[int, float] = {}
    hold_series: dict[int, np.ndarray] = {}
    if hasattr(scorer, "hold_rms"):
        hold_series = {int(v): scorer.hold_rms(v) for v in space.l}
        hold = {v: float(np.median(r)) for v, r in hold_series.items()}
    rows = []
    for s in scores:
        rows.append({"l": s.cell.l, "n": s.cell.n, "alpha": s.cell.alpha,
                     "every": s.cell.every, "blend": s.cell.blend,
                     "lag": params.get("lag", np.nan), "start": params.get("start", np.nan),
                     "eval": s.extra.get("frames", params.get("eval", np.nan)),
                     "median_nm": s.median, "mean_nm": s.mean, "p90_nm": s.p90,
                     "hold_nm": hold.get(int(s.cell.l), np.nan), "seconds": s.seconds})
    frame = pd.DataFrame(rows, columns=list(ROLLING_COLUMNS if space.rolling else COLUMNS))
    params["bootstrap"] = _intervals(frame, space, scores, ci_draws, ci_seed, ci_level)
    if hold_series and "median_lo_nm" in frame:
        from telemetry_tools.control.bootstrap import median_ci

        # The baseline's median gets its interval too (its own stream per l).
        hci = {v: median_ci(r, ci_level, ci_draws, [ci_seed, 2**31, v])
               for v, r in hold_series.items()}
        frame["hold_lo_nm"] = [hci[int(v)].low for v in frame["l"]]
        frame["hold_hi_nm"] = [hci[int(v)].high for v in frame["l"]]
    params.update({"grid_seconds": seconds, **{f"space_{k}": v for k, v in
                                                space.as_dict().items()}})
    if getattr(scorer, "warnings_", None):
        params["warnings"] = list(scorer.warnings_)
    if getattr(scorer, "timings_", None):  # seconds per stage (EOFScorer: see its docstring)
        params["timings_s"] = {k: round(float(v), 4) for k, v in scorer.timings_.items()}
    return GridResult(frame, space, scores, params, seconds)


def _intervals(frame: Any, space: SearchSpace, scores: list[CellScore], draws: int, seed: int,
               level: float) -> dict[str, Any]:
    """Add the confidence-interval columns to ``frame``; what was done, for ``params``."""
    from telemetry_tools.control import bootstrap as bs

    if not draws:
        return {"draws": 0, "note": "no confidence intervals (ci_draws = 0)"}
    if any(s.rms is None for s in scores):
        return {"draws": 0, "note": "no confidence intervals: the scorer keeps no per-frame "
                "series"}
    from telemetry_tools.search.compare import cell_intervals

    t0 = time.perf_counter()
    got = cell_intervals(space, [s.cell for s in scores], [s.rms for s in scores], level,
                         draws, seed)
    for c in CI_COLUMNS:
        frame[c] = got[c]
    return {"method": bs.METHOD, "level": level, "draws": draws, "seed": seed,
            "block_rule": bs.BLOCK_RULE + " (per cell: column ci_block)",
            "streams": "default_rng([seed, flat cell index]) per cell",
            "vs_best": "median(cell) - median(optimum): paired block bootstrap (both resampled "
                       "with the same blocks) when the cell shares the optimum's evaluation "
                       "frames (same l); other l: normal interval from the two cells' own "
                       "intervals (independent frames); indistinguishable when the interval "
                       "contains 0",
            "seconds": round(time.perf_counter() - t0, 3)}
