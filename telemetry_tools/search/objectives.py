"""What a search minimises and in which units: median RMS, or a focal-plane metric.

``tt anneal`` and ``tt tune`` minimise a cell's score. For ``--metric rms`` it is the median
per-frame residual RMS (nm, the paper's objective). For the focal-plane metrics the score is a
logarithm, so that the annealing temperature is in decades whatever the contrast level:

- ``contrast``: ``log10`` of the long-exposure mean raw contrast in the dark zone (the mean of
  the per-frame dark-zone contrast over the evaluation frames, the number ``tt replay`` and
  ``tt grid --metric contrast`` print);
- ``strehl``: ``log10(1 − S)`` with ``S`` the long-exposure Strehl (for small residuals
  ``1 − S ≈ σ²``, so one decade is a factor √10 in RMS).

Default temperature for both: ``T = 1`` decade (a candidate 10× worse is accepted with
probability 1/e at the first step; cooled as ``T / (i + 1)``, 0.01 decade = 2.3 % by step 100).
The move (``--step-size``, grid steps) does not depend on the metric: 5 as for RMS. The
tolerance of the convergence statistics defaults to 0.01 decade (2.3 %).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.search.scorers import CellScore, TableScorer
from telemetry_tools.search.space import Cell


@dataclass(frozen=True)
class Objective:
    """A search objective: the walk's score column, its units and the defaults it implies."""

    metric: str
    column: str  # the score's column in walk tables (and its rerun entity)
    units: str
    label: str  # what the score is, for titles and axes
    temp: float  # default initial temperature (in ``units``)
    tol: float  # default tolerance of the convergence statistics (in ``units``)
    value: str | None = None  # the metric's own column next to the score (None for rms)

    def score(self, mean: float) -> float:
        """The score of a cell from the mean of its per-frame values (contrast, or ``1 − S``)."""
        if self.metric == "rms":
            raise TTError("the rms objective is the median RMS itself")
        if not mean > 0:
            # A perfect cell: log10(0) is -inf; the smallest float keeps the comparison total.
            return float(np.log10(np.finfo(np.float64).tiny))
        return float(np.log10(mean))

    def metric_value(self, score: float) -> float:
        """The metric (contrast, or Strehl) from a score."""
        if self.metric == "contrast":
            return float(10.0 ** score)
        if self.metric == "strehl":
            return float(1.0 - 10.0 ** score)
        return float(score)

    def shown(self, scores: np.ndarray) -> np.ndarray:
        """Scores as drawn on heat maps: the metric itself (RMS, contrast, Strehl)."""
        v = np.asarray(scores, dtype=np.float64)
        if self.metric == "contrast":
            return 10.0 ** v
        if self.metric == "strehl":
            return 1.0 - 10.0 ** v
        return v

    @property
    def shown_label(self) -> str | None:
        """Colour-bar label of :meth:`shown` (None: the RMS default, in the log's units)."""
        return {"contrast": "dark-zone raw contrast (long exposure)",
                "strehl": "Strehl ratio (long exposure)"}.get(self.metric)

    @property
    def shown_log(self) -> bool | None:
        """Log colour scale for :meth:`shown` (contrast always; Strehl never; RMS by span)."""
        return {"contrast": True, "strehl": False}.get(self.metric)

    @property
    def entity(self) -> str:
        """Suffix of the score's rerun entities and walk columns: ``nm`` or the column."""
        return "nm" if self.metric == "rms" else self.column


def objective_defaults(metric: str | None, temp: float | None, tol: float | None
                       ) -> tuple[float, float]:
    """``(temp, tol)``: the values given, else the objective's defaults (119 nm / 0.1 nm for
    RMS, 1 / 0.01 decade for the focal-plane metrics)."""
    o = objective(metric)
    return (o.temp if temp is None else float(temp)), (o.tol if tol is None else float(tol))


OBJECTIVES = {
    "rms": Objective("rms", "median_nm", "nm", "median residual RMS", 119.0, 0.1),
    "contrast": Objective("contrast", "log10_contrast", "dex", "log10 dark-zone contrast",
                          1.0, 0.01, "contrast"),
    "strehl": Objective("strehl", "log10_1_minus_strehl", "dex", "log10(1 − Strehl)",
                        1.0, 0.01, "strehl"),
}


def objective(metric: str | None) -> Objective:
    """The :class:`Objective` of ``--metric`` (TTError for an unknown one)."""
    o = OBJECTIVES.get(metric or "rms")
    if o is None:
        raise TTError(f"--metric must be one of {', '.join(OBJECTIVES)}, got {metric!r}")
    return o


def objective_of(scorer: Any) -> Objective:
    """The objective a scorer (or a caching scorer around one) minimises: rms by default."""
    s = getattr(scorer, "inner", scorer)
    o = getattr(s, "objective", None)
    return o if isinstance(o, Objective) else OBJECTIVES["rms"]


class MetricScorer:
    """A scorer whose score is a focal-plane objective of the cells of an EOF scorer.

    ``inner`` must score each frame by the metric (:func:`telemetry_tools.playback.focal.frame_metric`
    as its ``rms_fn``, lower is better), so that a cell's mean over the evaluation frames is the
    long-exposure value ``tt grid --metric`` reports; the score is its log10. ``CellScore.extra``
    keeps the metric itself under its name.
    """

    def __init__(self, inner: Any, metric: str) -> None:
        self.objective = objective(metric)
        if self.objective.metric == "rms":
            raise TTError("MetricScorer is for --metric strehl or contrast")
        self.inner = inner
        self.space = inner.space

    def evaluate(self, cells: Sequence[Cell]) -> list[CellScore]:
        out = []
        o = self.objective
        for s in self.inner.evaluate(cells):
            v = o.score(s.mean)
            out.append(CellScore(s.cell, v, v, v, s.seconds, None,
                                 {**s.extra, o.value: o.metric_value(v)}))
        return out

    def describe(self) -> dict[str, Any]:
        d = dict(self.inner.describe())
        return {**d, "data_units": d.get("units"), "units": self.objective.units,
                "objective": self.objective.column, "objective_label": self.objective.label}


class MetricTableScorer(TableScorer):
    """Lookups in a grid table from ``tt grid --metric strehl|contrast`` (its metric column)."""

    def __init__(self, df: Any, params: dict[str, Any], metric: str) -> None:
        o = objective(metric)
        if o.value not in df.columns:
            raise TTError(f"the grid table has no {o.value} column; give a table written by "
                          f"tt grid --metric {metric}")
        v = df[o.value].to_numpy(dtype=np.float64)
        mean = 1.0 - v if metric == "strehl" else v
        t = TableScorer.from_frame(df.assign(median_nm=[o.score(x) for x in mean]).drop(
            columns=[c for c in ("mean_nm", "p90_nm") if c in df.columns]), params)
        super().__init__(t.space, t.median, params=t.params)
        self.objective = o

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "units": self.objective.units,
                "objective": self.objective.column, "objective_label": self.objective.label}


def metric_scorer(scorer: Any, metric: str | None, table: tuple[Any, dict[str, Any]] | None = None
                  ) -> Any:
    """The scorer a search uses for ``--metric``: ``scorer`` itself for rms, else wrapped.

    ``scorer`` is an EOF scorer built with the metric's per-frame function (``tt grid``'s
    ``load_scorer(..., metric=metric)``); ``table`` a ``(frame, params)`` grid table instead.
    """
    o = objective(metric)
    if table is not None:
        df, params = table
        if o.metric == "rms":
            return TableScorer.from_frame(df, params)
        return MetricTableScorer(df, params, o.metric)
    return scorer if o.metric == "rms" else MetricScorer(scorer, o.metric)
