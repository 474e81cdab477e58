"""Simulated annealing over the discrete ``l × n (× alpha)`` grid (the paper's Appendix A).

For iteration ``i = 0, 1, …`` (step ``i + 1``; step 0 is the start cell):

- candidate = current + an integer move, each component in ``[-step_size, step_size]`` on the axes
  that have more than one value, not all zero, clipped to the grid. A move that clipping maps back
  onto the current cell is redrawn, so every step samples a cell other than the current one;
- the best cell is kept (strictly lower median RMS replaces it);
- ``diff = score(candidate) - score(current)``, ``t = temp / (i + 1)``; the candidate becomes the
  current cell if ``diff < 0`` or ``u < exp(-diff / t)`` with ``u`` a uniform draw in ``[0, 1)``
  (one draw every step, so the random stream does not depend on the scores).

Each distinct cell is evaluated once (:class:`~telemetry_tools.search.scorers.CachingScorer`); the
walk records how many distinct filter builds it needed. :func:`anneal_runs` repeats from seeds
``seed, seed + 1, …`` (run ``r`` is exactly a single run with seed ``seed + r``) and
:func:`convergence` reports per step the fraction of runs within a tolerance of the optimum.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.progress import ProgressArg
from telemetry_tools.search.objectives import OBJECTIVES, Objective, objective_of
from telemetry_tools.search.scorers import CachingScorer, Scorer, TableScorer
from telemetry_tools.search.space import AXES, Cell, SearchSpace

CONVERGENCE_STEPS = (1, 2, 5, 10, 20, 50, 100, 200, 400)


def check_anneal_params(steps: int | None = None, temp: float | None = None,
                        step_size: int | None = None, runs: int | None = None,
                        seed: int | None = None) -> None:
    """TTError (one line) for parameters the algorithm cannot use."""
    # numpy's default_rng takes seeds >= 0 only (and raises a ValueError otherwise)
    if seed is not None and (isinstance(seed, bool) or int(seed) != seed or seed < 0):
        raise TTError(f"seed must be a whole number >= 0 (got {seed})", params=("seed",))
    if steps is not None and (int(steps) != steps or steps < 1):
        raise TTError(f"steps must be a positive integer (got {steps}); e.g. steps=400",
                      params=("steps",))
    if temp is not None and not (math.isfinite(temp) and temp > 0):
        raise TTError(f"temp must be a positive number (got {temp}); the paper uses temp=119",
                      params=("temp",))
    if step_size is not None and (int(step_size) != step_size or step_size < 1):
        raise TTError(f"step_size must be a positive integer number of grid steps "
                      f"(got {step_size}); e.g. step_size=5", params=("step_size",))
    if runs is not None and (int(runs) != runs or runs < 1):
        raise TTError(f"runs must be a positive integer (got {runs})", params=("runs",))


def accept(diff: float, t: float, u: float) -> tuple[bool, float]:
    """The Metropolis rule: ``(diff < 0 or u < exp(-diff / t), exp(-diff / t) capped at 1)``.

    ``diff`` is candidate minus current score (nm), ``t`` the cooled temperature, ``u`` a uniform
    draw in ``[0, 1)``. A tie (``diff == 0``) is always accepted.
    """
    metropolis = 1.0 if diff <= 0 else math.exp(-diff / t)
    return bool(diff < 0 or u < metropolis), metropolis


@dataclass(frozen=True)
class WalkStep:
    """One sampled point of a walk and the state after it."""

    step: int
    index: tuple[int, int, int]
    cell: Cell
    score: float
    accepted: bool
    diff: float
    temperature: float
    metropolis: float
    u: float
    current: Cell
    current_score: float
    best: Cell
    best_score: float
    new_build: bool
    builds: int


class Annealer:
    """Explicit stepping simulated annealing on a scorer's grid.

    Parameters
    ----------
    scorer : Scorer
        Wrapped in a :class:`CachingScorer` unless it already is one (share one cache between
        annealers by passing the same ``CachingScorer``).
    temp : float
        Initial temperature ``T`` in the scores' units (nm of median RMS, or decades for a
        focal-plane objective, see :mod:`~telemetry_tools.search.objectives`); the cooled
        temperature is ``T / (i + 1)``.
    step_size : int
        Largest move per axis, in grid steps.
    seed : int
        Seed of ``numpy.random.default_rng``.
    start : Cell, optional
        Preset start cell (must be on the grid); default a uniformly random cell.

    Examples
    --------
    >>> a = Annealer(scorer, temp=119, step_size=5, seed=1)   # doctest: +SKIP
    >>> walk = a.run(400); walk.best, walk.best_score          # doctest: +SKIP
    """

    def __init__(self, scorer: Scorer, temp: float = 119.0, step_size: int = 5, seed: int = 0,
                 start: Cell | None = None) -> None:
        check_anneal_params(temp=temp, step_size=step_size, seed=seed)
        self.scorer = scorer if isinstance(scorer, CachingScorer) else CachingScorer(scorer)
        self.space: SearchSpace = self.scorer.space
        if self.space.size < 2:
            raise TTError("the grid has a single cell; give --l or --n ranges with several values "
                          "to anneal over")
        self.temp = float(temp)
        self.step_size = int(step_size)
        self.seed = int(seed)
        self.start = start
        self._free_list = list(self.space.free_axes)
        self._upper_list = [k - 1 for k in self.space.shape]
        self._cells: dict[tuple[int, int, int], Cell] = {}
        inner = self.scorer.inner
        self._table = inner.median if isinstance(inner, TableScorer) else None
        self.reset()

    # -- state ----------------------------------------------------------------------------------
    def reset(self) -> WalkStep:
        """Back to step 0: draw (or take) the start cell and evaluate it."""
        self.rng = np.random.default_rng(self.seed)
        if self.start is None:
            idx = tuple(int(self.rng.integers(0, s)) for s in self.space.shape)
        else:
            idx = self.space.index_of(self.start)
        self.i = 0
        self.visited: set[tuple[int, int, int]] = set()
        self.walk: list[WalkStep] = []
        score = self._score(idx)
        cell = self._cell(idx)
        self.current, self.current_score = idx, score
        self.best, self.best_score = idx, score
        first = WalkStep(0, idx, cell, score, True, math.nan, self.temp, 1.0, math.nan,
                         cell, score, cell, score, True, len(self.visited))
        self.walk.append(first)
        return first

    def _cell(self, idx: tuple[int, int, int]) -> Cell:
        c = self._cells.get(idx)
        if c is None:
            c = self._cells[idx] = self.space.cell_at(idx)
        return c

    def _score(self, idx: tuple[int, int, int]) -> float:
        self.visited.add(idx)
        if self._table is not None:
            # A known grid: a lookup, no scorer call (the fast path for many-run statistics).
            return float(self._table[idx])
        return float(self.scorer.evaluate([self._cell(idx)])[0].median)

    def propose(self) -> tuple[int, int, int]:
        """Draw a candidate index: a non-zero integer move of at most ``step_size`` per free
        axis, clipped to the grid, different from the current cell."""
        cur = self.current
        s = self.step_size
        free, upper = self._free_list, self._upper_list
        for _ in range(10_000):
            move = self.rng.integers(-s, s + 1, size=len(free)).tolist()
            if not any(move):
                continue
            cand = list(cur)
            for a, d in zip(free, move, strict=True):
                cand[a] = min(max(cand[a] + d, 0), upper[a])
            out = tuple(cand)
            if out != cur:
                return out
        raise RuntimeError("no admissible move found")  # pragma: no cover - needs a 1-cell grid

    def step(self) -> WalkStep:
        """One iteration: propose, score, keep the best, Metropolis acceptance."""
        i = self.i
        idx = self.propose()
        u = float(self.rng.random())
        new = idx not in self.visited  # a build this walk would need on its own
        score = self._score(idx)
        if score < self.best_score:
            self.best, self.best_score = idx, score
        diff = score - self.current_score
        t = self.temp / (i + 1)
        accepted, metropolis = accept(diff, t, u)
        if accepted:
            self.current, self.current_score = idx, score
        self.i += 1
        rec = WalkStep(i + 1, idx, self._cell(idx), score, accepted, diff, t, metropolis, u,
                       self._cell(self.current), self.current_score, self._cell(self.best),
                       self.best_score, new, len(self.visited))
        self.walk.append(rec)
        return rec

    def run(self, steps: int) -> AnnealRun:
        """Iterate ``steps`` times from the current state; return the whole walk so far."""
        check_anneal_params(steps=steps)
        for _ in range(int(steps)):
            self.step()
        return AnnealRun(list(self.walk), self.seed, self.temp, self.step_size, self.space,
                         objective_of(self.scorer))


@dataclass
class AnnealRun:
    """A finished walk: every sampled point (step 0 = the start) and the state after it."""

    walk: list[WalkStep]
    seed: int
    temp: float
    step_size: int
    space: SearchSpace
    objective: Objective = OBJECTIVES["rms"]
    """What the scores are (median RMS nm, or log10 of a focal-plane metric) and their units."""

    @property
    def steps(self) -> int:
        return len(self.walk) - 1

    @property
    def best(self) -> Cell:
        return self.walk[-1].best

    @property
    def best_score(self) -> float:
        return self.walk[-1].best_score

    @property
    def builds(self) -> int:
        """Distinct cells this walk sampled (filter builds it needed on its own)."""
        return self.walk[-1].builds

    @property
    def best_so_far(self) -> np.ndarray:
        return np.array([w.best_score for w in self.walk])

    def builds_so_far(self) -> np.ndarray:
        return np.array([w.builds for w in self.walk])

    def frame(self) -> Any:
        """The walk as a pandas DataFrame, one row per sampled point.

        Score columns are named after the objective: ``median_nm, diff_nm, current_nm,
        best_nm`` for RMS; e.g. ``log10_contrast, diff_dex, current_log10_contrast,
        best_log10_contrast`` plus the metric itself (``contrast, best_contrast``) otherwise.
        """
        import pandas as pd

        o = self.objective
        rms = o.metric == "rms"
        score, diff = o.column, f"diff_{o.units}"
        current, best = ("current_nm", "best_nm") if rms else (f"current_{o.column}",
                                                                f"best_{o.column}")
        rows = []
        for w in self.walk:
            r: dict[str, Any] = {"step": w.step}
            for name, c in (("", w.cell), ("current_", w.current), ("best_", w.best)):
                r.update({f"{name}{a}": v for a, v in zip(AXES, (c.l, c.n, c.alpha), strict=True)})
                if c.every is not None:  # a rolling EOF search
                    r.update({f"{name}every": c.every, f"{name}blend": c.blend})
                if name == "":
                    r.update({"i_l": w.index[0], "i_n": w.index[1], "i_alpha": w.index[2],
                              score: w.score})
                    if not rms:
                        r[o.value] = o.metric_value(w.score)
                    r.update({"accepted": w.accepted, diff: w.diff,
                              "temperature": w.temperature, "metropolis": w.metropolis,
                              "u": w.u, "new_build": w.new_build})
                elif name == "current_":
                    r[current] = w.current_score
                else:
                    r[best] = w.best_score
                    if not rms:
                        r[f"best_{o.value}"] = o.metric_value(w.best_score)
            r["builds"] = w.builds
            rows.append(r)
        df = pd.DataFrame(rows)
        df.attrs["objective"] = o.label
        df.attrs["units"] = o.units
        return df


def anneal(scorer: Scorer, steps: int = 400, temp: float = 119.0, step_size: int = 5,
           seed: int = 0, start: Cell | None = None) -> AnnealRun:
    """One annealing walk of ``steps`` iterations (see :class:`Annealer`)."""
    check_anneal_params(steps=steps, temp=temp, step_size=step_size)
    return Annealer(scorer, temp, step_size, seed, start).run(steps)


@dataclass
class MultiAnneal:
    """``R`` walks from seeds ``seed … seed + R - 1`` sharing one cache.

    ``distinct_builds`` is the number of distinct cells all walks together sampled.
    """

    runs: list[AnnealRun]
    optimum: Cell
    optimum_score: float
    optimum_known: bool
    distinct_builds: int
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def best_so_far(self) -> np.ndarray:
        """(R, steps + 1) best median RMS after each step."""
        return np.stack([r.best_so_far for r in self.runs])

    @property
    def builds_so_far(self) -> np.ndarray:
        return np.stack([r.builds_so_far() for r in self.runs])

    def convergence(self, tol: float = 0.1, at: Sequence[int] = CONVERGENCE_STEPS) -> Any:
        """Per step: fraction of runs within ``tol`` nm of the optimum, fraction at it exactly."""
        return convergence(self.best_so_far, self.optimum_score, tol, at, self.builds_so_far)

    def first_within(self, tol: float = 0.1) -> np.ndarray:
        """Per run, the first step at which the best is within ``tol`` nm (-1 if never)."""
        ok = self.best_so_far <= self.optimum_score + tol + _eps(self.optimum_score)
        first = np.argmax(ok, axis=1)
        return np.where(ok.any(axis=1), first, -1)


def _eps(x: float) -> float:
    return 1e-9 * max(abs(x), 1e-300)


def convergence(best_so_far: np.ndarray, optimum_score: float, tol: float = 0.1,
                at: Sequence[int] = CONVERGENCE_STEPS,
                builds_so_far: np.ndarray | None = None) -> Any:
    """Convergence table from an ``(R, steps + 1)`` array of best-so-far scores.

    Columns: ``step``, ``within_tol`` (fraction of runs with best ≤ optimum + tol),
    ``exact`` (fraction at the optimum score), and ``mean_builds`` when builds are given.
    Steps beyond the walks are left out.
    """
    import pandas as pd

    b = np.asarray(best_so_far, dtype=np.float64)
    eps = _eps(optimum_score)
    steps = [int(s) for s in at if 0 <= s < b.shape[1]]
    rows = []
    for s in steps:
        r = {"step": s,
             "within_tol": float(np.mean(b[:, s] <= optimum_score + tol + eps)),
             "exact": float(np.mean(b[:, s] <= optimum_score + eps))}
        if builds_so_far is not None:
            r["mean_builds"] = float(np.mean(builds_so_far[:, s]))
        rows.append(r)
    df = pd.DataFrame(rows)
    df.attrs["tol_nm"] = tol
    return df


def anneal_runs(scorer: Scorer, runs: int, steps: int = 400, temp: float = 119.0,
                step_size: int = 5, seed: int = 0, start: Cell | None = None,
                optimum: tuple[Cell, float] | None = None, progress: ProgressArg = None) -> MultiAnneal:
    """``runs`` annealing walks sharing one cache (a grid table makes every step a lookup).

    The optimum for the statistics is, in order: ``optimum`` if given, the table's minimum when
    the scorer is a :class:`~telemetry_tools.search.scorers.TableScorer`, else the best cell any run
    sampled (then ``optimum_known`` is False).
    """
    from telemetry_tools.progress import track

    check_anneal_params(steps=steps, temp=temp, step_size=step_size, runs=runs)
    cache = scorer if isinstance(scorer, CachingScorer) else CachingScorer(scorer)
    out: list[AnnealRun] = []
    with track(progress, runs, "anneal", "runs") as bar:
        for r in range(int(runs)):
            out.append(Annealer(cache, temp, step_size, seed + r, start).run(steps))
            bar.update()
    known = True
    if optimum is None:
        inner = cache.inner
        if isinstance(inner, TableScorer):
            optimum = inner.optimum()
        else:
            known = False
            best = min(out, key=lambda a: a.best_score)
            optimum = (best.best, best.best_score)
    params = {"runs": int(runs), "steps": int(steps), "temp": float(temp),
              "step_size": int(step_size), "seed": int(seed)}
    distinct = len({w.index for r in out for w in r.walk})
    return MultiAnneal(out, optimum[0], float(optimum[1]), known, distinct, params)


@dataclass
class AnnealResult:
    """Simulated-annealing runs over a grid: the walks, the best cells, the convergence."""

    multi: Any
    """:class:`~telemetry_tools.search.anneal.MultiAnneal`: ``.runs``, ``.optimum``, …"""
    cache: Any
    """The :class:`~telemetry_tools.search.scorers.CachingScorer` every run shared."""
    params: dict[str, Any]
    tol: float
    convergence: Any = None
    """Fractions of runs within ``tol`` of the optimum per step (several runs only)."""
    known: bool = False
    """Whether the whole grid is known (annealing on a table)."""
    outputs: dict[str, Any] = field(default_factory=dict)
    best_ci: Any = None
    """:class:`~telemetry_tools.control.bootstrap.MedianCI` of the first run's best cell, when
    its per-frame series is known (median RMS walks on a log)."""

    @property
    def runs(self) -> list[Any]:
        return self.multi.runs

    def set_best_interval(self, draws: int = 1000, seed: int = 0) -> None:
        """The best cell's confidence interval from its per-frame series (the stream of that
        cell in a grid, so both report the same interval); recorded in ``params``."""
        if not draws or self.objective.metric != "rms":
            return
        from telemetry_tools.control import bootstrap as bs

        cell = self.multi.runs[0].best
        key = self.cache._key(cell) if hasattr(self.cache, "_key") else cell
        got = getattr(self.cache, "cache", {}).get(key)
        if got is None or got.rms is None:
            return
        space = self.multi.runs[0].space
        flat = int(np.ravel_multi_index(space.index_of(cell), space.shape))
        self.best_ci = bs.median_ci(got.rms, draws=draws, seed=[seed, flat])
        self.params["bootstrap"] = {"method": bs.METHOD, "level": self.best_ci.level,
                                    "draws": draws, "seed": seed, "block_rule": bs.BLOCK_RULE,
                                    "block_frames": self.best_ci.block,
                                    "streams": "default_rng([seed, flat cell index])"}

    @property
    def objective(self) -> Objective:
        """What the scores are (median RMS, or log10 of a focal-plane metric)."""
        return objective_of(self.cache)

    def scored(self, score: float) -> dict[str, float]:
        """A score under its objective's column (and the metric itself for strehl / contrast)."""
        o = self.objective
        return {o.column: score} | ({o.value: o.metric_value(score)} if o.value else {})

    @property
    def best(self) -> dict[str, Any]:
        """The best cell of the first run and its score."""
        first = self.multi.runs[0]
        out = first.best.as_dict() | self.scored(first.best_score)
        if self.best_ci is not None:
            out["median_ci_nm"] = [self.best_ci.low, self.best_ci.high]
        return out

    def walk(self) -> Any:
        """The first run's walk as a DataFrame."""
        return self.multi.runs[0].frame()

    def summary(self) -> dict[str, Any]:
        first = self.multi.runs[0]
        m = self.multi
        return {"best": self.best, "builds": first.builds, "cells": first.space.size,
                "optimum": m.optimum.as_dict() | self.scored(m.optimum_score)
                | {"known": m.optimum_known},
                "distinct_builds_all_runs": m.distinct_builds}

    def to_dict(self) -> dict[str, Any]:
        """What ``tt anneal --json`` prints."""
        from telemetry_tools.serialize import jsonable

        out = {"params": self.params, **self.summary(),
               "walk": self.walk().to_dict(orient="records"),
               "outputs": {k: str(v) for k, v in self.outputs.items()}}
        if len(self.multi.runs) > 1:
            fw = self.multi.first_within(self.tol)
            out["runs"] = [{"seed": r.seed, "best": r.best.as_dict(),
                            f"best_{self.objective.entity}": r.best_score,
                            "builds": r.builds, "first_within_tol": int(f)}
                           for r, f in zip(self.multi.runs, fw, strict=True)]
            out["convergence"] = self.convergence.to_dict(orient="records")
        return jsonable(out)
