"""Scorers: EOF cells from shared covariances, table lookups, synthetic objectives, caching."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.playback.split import grid_split
from telemetry_tools.progress import ProgressArg
from telemetry_tools.search.space import Cell, SearchSpace
from telemetry_tools.validation import check_points


@dataclass(frozen=True)
class CellScore:
    """The score of one cell: statistics of the per-frame residual RMS (nm) over evaluation.

    ``seconds`` is the wall time attributed to the cell (work shared by several cells is split
    evenly among them). ``rms`` is the per-frame series when the scorer keeps it.
    """

    cell: Cell
    median: float
    mean: float
    p90: float
    seconds: float = 0.0
    rms: np.ndarray | None = field(default=None, repr=False, compare=False)
    extra: dict[str, Any] = field(default_factory=dict, compare=False)

    @property
    def score(self) -> float:
        """The objective: median residual RMS in nm."""
        return self.median


@runtime_checkable
class Scorer(Protocol):
    """What a search needs: a space and a batch evaluation (lower score is better)."""

    space: SearchSpace

    def evaluate(self, cells: Sequence[Cell]) -> list[CellScore]:
        """Scores for ``cells`` in the same order. Implementations may share work in a batch."""
        ...

    def describe(self) -> dict[str, Any]:
        """Parameters that define the scores (lag, eval frames, start, data provenance…)."""
        ...


class CachingScorer:
    """Wraps a scorer: each distinct cell is evaluated once; counts builds and hits.

    Attributes
    ----------
    builds : int
        Distinct cells handed to the inner scorer (= filter builds for an EOF scorer).
    calls : int
        Cells asked for in all (including repeats).
    """

    def __init__(self, scorer: Scorer) -> None:
        self.inner = scorer
        self.space = scorer.space
        self.cache: dict[Cell, CellScore] = {}
        self.builds = 0
        self.calls = 0

    def _key(self, cell: Cell) -> Cell:
        # Normalise through the grid index so 1.0 and 1.0000000000001 share a cache entry.
        return self.space.cell_at(self.space.index_of(cell))

    def evaluate(self, cells: Sequence[Cell]) -> list[CellScore]:
        keys = [self._key(c) for c in cells]
        self.calls += len(keys)
        missing = list(dict.fromkeys(k for k in keys if k not in self.cache))
        if missing:
            for k, s in zip(missing, self.inner.evaluate(missing), strict=True):
                self.cache[k] = s
            self.builds += len(missing)
        return [self.cache[k] for k in keys]

    def score(self, cell: Cell) -> float:
        """Median RMS (nm) of one cell."""
        return self.evaluate([cell])[0].median

    def is_cached(self, cell: Cell) -> bool:
        return self._key(cell) in self.cache

    def describe(self) -> dict[str, Any]:
        return self.inner.describe()


class FunctionScorer:
    """A scorer from a function ``f(cell) -> nm`` (median = mean = p90 = f(cell)).

    ``evaluations`` counts calls of ``f`` so tests can check a cache in front of it.
    """

    def __init__(self, space: SearchSpace, fn: Callable[[Cell], float],
                 name: str = "function") -> None:
        self.space = space
        self.fn = fn
        self.name = name
        self.evaluations = 0

    def evaluate(self, cells: Sequence[Cell]) -> list[CellScore]:
        out = []
        for c in cells:
            t0 = time.perf_counter()
            v = float(self.fn(c))
            self.evaluations += 1
            out.append(CellScore(c, v, v, v, time.perf_counter() - t0))
        return out

    def describe(self) -> dict[str, Any]:
        return {"scorer": self.name}


class TableScorer:
    """Scores looked up in a grid that is already known (every cell present).

    Parameters
    ----------
    space : SearchSpace
    median, mean, p90 : arrays of ``space.shape`` in nm (mean / p90 default to the median).
    params : dict
        What produced the table (kept for :meth:`describe`).
    """

    def __init__(self, space: SearchSpace, median: np.ndarray, mean: np.ndarray | None = None,
                 p90: np.ndarray | None = None, params: dict[str, Any] | None = None) -> None:
        self.space = space
        self.median = np.asarray(median, dtype=np.float64).reshape(space.shape)
        self.mean = self.median if mean is None else np.asarray(mean, float).reshape(space.shape)
        self.p90 = self.median if p90 is None else np.asarray(p90, float).reshape(space.shape)
        if not np.all(np.isfinite(self.median)):
            raise TTError("the grid table has missing or non-finite median values; "
                          "recompute it with tt grid")
        self.params = dict(params or {})

    @classmethod
    def from_frame(cls, df: Any, params: dict[str, Any] | None = None) -> TableScorer:
        """From a grid DataFrame (columns ``l, n, alpha, median_nm`` [, ``mean_nm, p90_nm``])."""
        need = {"l", "n", "median_nm"}
        if not need <= set(df.columns):
            raise TTError(f"grid table lacks columns {sorted(need - set(df.columns))}; "
                          "give a table written by tt grid")
        df = df.copy()
        if "alpha" not in df.columns:
            df["alpha"] = 1.0
        rolling = "every" in df.columns  # a rolling EOF grid (tt grid --retrain-every)
        space = SearchSpace(tuple(sorted(set(int(v) for v in df["l"]))),
                            tuple(sorted(set(int(v) for v in df["n"]))),
                            tuple(sorted(set(float(v) for v in df["alpha"]))),
                            tuple(sorted(set(int(v) for v in df["every"]))) if rolling else (),
                            tuple(sorted(set(float(v) for v in df["blend"]))) if rolling
                            else ())
        arrays = {c: np.full(space.shape, np.nan) for c in ("median_nm", "mean_nm", "p90_nm")}
        seen = np.zeros(space.shape, dtype=bool)
        for row in df.itertuples(index=False):
            idx = space.index_of(Cell(int(row.l), int(row.n), float(row.alpha),
                                      *((int(row.every), float(row.blend)) if rolling else ())))
            if seen[idx]:
                raise TTError(f"grid table has cell l={row.l}, n={row.n}, alpha={row.alpha} "
                              "twice; give one row per cell")
            seen[idx] = True
            for c in arrays:
                if c in df.columns:
                    arrays[c][idx] = getattr(row, c)
        if not seen.all():
            raise TTError(f"grid table covers {int(seen.sum())} of the {space.size} cells of its "
                          "l × n × alpha grid; give a complete grid from tt grid")
        mean = arrays["mean_nm"] if "mean_nm" in df.columns else None
        p90 = arrays["p90_nm"] if "p90_nm" in df.columns else None
        return cls(space, arrays["median_nm"], mean, p90, params)

    def evaluate(self, cells: Sequence[Cell]) -> list[CellScore]:
        out = []
        for c in cells:
            idx = self.space.index_of(c)
            out.append(CellScore(self.space.cell_at(idx), float(self.median[idx]),
                                 float(self.mean[idx]), float(self.p90[idx])))
        return out

    def optimum(self) -> tuple[Cell, float]:
        """The best cell and its median (the first one in C order if several tie)."""
        flat = int(np.argmin(self.median))
        idx = np.unravel_index(flat, self.space.shape)
        return self.space.cell_at(idx), float(self.median[idx])

    def describe(self) -> dict[str, Any]:
        return {"scorer": "table", **self.params}


class EOFScorer:
    """EOF filters scored on a frames array, every cell exactly as ``tt replay`` scores it.

    Training windows of all cells share ``start`` and nest in ``l``, so one streaming pass of
    lag covariances (:mod:`telemetry_tools.control.covariance`) serves the whole grid; for each
    ``(l, alpha)`` one Cholesky factor of the ``n_max`` equations serves every ``n`` and the
    evaluation frames are scored for all ``n`` together.

    Two ways to use it, picked automatically:

    - a batch that spans every ``l`` of the space (a grid) streams once and scores each ``l`` when
      the pass reaches it, keeping one set of sums in memory;
    - anything else (annealing asks for one cell at a time) first accumulates and keeps the sums
      of every ``l`` of the space (``(n_max + lag)·m²`` float64 each), then scores cells on demand.

    Parameters
    ----------
    frames : array (T, m)
        Valid pupil points (or modal coefficients) per frame, nm.
    space : SearchSpace
    lag : int
        Frames between the newest frame of a history and its target.
    eval_frames : int, optional
        Evaluation frames per cell; default what the largest ``l`` leaves.
    start : int, optional
        First training prediction time, shared by every cell; default ``n_max - 1``.
    keep_series : bool
        Keep each cell's per-frame RMS series (``CellScore.rms``).
    progress : callable or Reporter, optional
        Told the work done (see :mod:`telemetry_tools.progress`).
    info : dict, optional
        Provenance to report in :meth:`describe` (log path, channel…).
    rms_fn : callable, optional
        Per-frame score of residual rows ``(k, m) -> (k,)`` (default: RMS over the points,
        piston removed); replay's ``Telemetry.rms_fn`` for DM vectors (nm on the pupil through
        the influence functions), so cells score as ``tt replay`` does.
    targets : array (T, m), optional
        What the predictions are scored against at ``t + lag`` (``replay(score="truth")``:
        trained on ``frames``, scored against what was there); default ``frames``.
    precision : {"float64", "float32"}
        Arithmetic of scoring the evaluation frames
        (:class:`~telemetry_tools.control.filters.FactoredFilters`): the covariances, factors
        and filters are float64 either way; ``"float32"`` halves the evaluate stage's time
        (SGEMM) and moves medians by far less than 1e-4 relative
        (``tests/test_precision.py``); an ``(l, alpha)`` whose float32 check fails (see
        :class:`~telemetry_tools.control.filters.FactoredFilters`) is scored in float64 with a
        warning. Recorded in :meth:`describe` (``precision``, ``float64_fallback``: the
        ``[l, alpha]`` scored in float64 instead).

    Attributes
    ----------
    timings_ : dict
        Seconds spent accumulating covariances (``accumulate``) and scoring (``score``), the
        latter split into ``assemble`` (normal equations from lag sums), ``factor``
        (Cholesky), ``project`` (``G = P Dᵀ L⁻ᵀ``) and ``evaluate`` (scoring the evaluation
        frames for every ``n``). ``timings_by_l_`` holds those four per ``l``.
    warnings_ : list of str
        Distinct numerical warnings raised while scoring (e.g. an eigen-decomposition fallback).
    last_filters_ : FactoredFilters or None
        The filters of the last ``(l, alpha)`` scored (their factor and ``G`` live in the
        buffers the scorer keeps anyway): a benchmark re-scores them in the other precision.
    """

    def __init__(self, frames: np.ndarray, space: SearchSpace, lag: int = 2,
                 eval_frames: int | None = None, start: int | None = None,
                 keep_series: bool = True, progress: ProgressArg = None,
                 info: dict[str, Any] | None = None, rms_fn: Any = None,
                 targets: np.ndarray | None = None, precision: str = "float64") -> None:
        from telemetry_tools.control.filters import check_precision

        self.precision = check_precision(precision)
        x = check_points(frames)
        if targets is not None:
            targets = check_points(targets, "targets")
            if targets.shape != x.shape:
                raise TTError(f"targets have shape {targets.shape}, the frames {x.shape}")
        self.targets = targets
        self.frames = x
        self.space = space
        self.split = grid_split(x.shape[0], space, lag, eval_frames, start)
        self.lag = self.split.lag
        self.keep_series = keep_series
        self.progress = progress
        self.info = dict(info or {})
        self._engine: Any = None
        self.timings_: dict[str, float] = {"accumulate": 0.0, "score": 0.0}
        self.warnings_: list[str] = []
        self.rms_fn = rms_fn
        self._gram_buffer: np.ndarray | None = None
        self._cross_buffer: np.ndarray | None = None
        self._workspace: dict[str, np.ndarray] = {}
        self.timings_by_l_: dict[int, dict[str, float]] = {}
        self.last_filters_: Any = None
        self.float64_fallback_: list[tuple[int, float]] = []

    @property
    def n_max(self) -> int:
        return max(self.space.n)

    def _stored_engine(self) -> Any:
        """Sums of every ``l`` of the space, accumulated once (for cell-by-cell use)."""
        if self._engine is None:
            from telemetry_tools.control.covariance import GridCovariance

            t0 = time.perf_counter()
            self._engine = GridCovariance(self.n_max, self.lag, self.split.start,
                                          self.space.l).fit(self.frames, progress=self.progress)
            self.timings_["accumulate"] += time.perf_counter() - t0
        return self._engine

    def _score_sums(self, sums: Any, l: int, alphas: Sequence[float],  # noqa: E741
                    ns_by_alpha: dict[float, list[int]]) -> dict[tuple[float, int], np.ndarray]:
        """Per-frame RMS of cells ``(l, alpha, n)`` from the lag sums of ``l``."""
        from telemetry_tools.control.filters import FactoredFilters

        out: dict[tuple[float, int], np.ndarray] = {}
        n_top = max(max(v) for v in ns_by_alpha.values())
        t_asm = time.perf_counter()
        # One gram buffer for every l (the factor overwrites it and nothing keeps it after
        # scoring): fresh pages of an N × N array cost seconds to fault in at the paper's size.
        # The same for cross (m × N; the factor's projection G is solved into it) and for the
        # scoring's work arrays: on the 2-core VM fresh pages cost 1-25 s per GB to fault in
        # (freed memory goes back to the host), about 0.7 GB per l at the paper's size.
        N = sums.m * n_top
        buf, cbuf = self._gram_buffer, self._cross_buffer
        if buf is None or buf.shape != (N, N):
            self._gram_buffer = self._cross_buffer = None  # free the old ones first
            buf = np.empty((N, N), order="F")
            cbuf = np.empty((sums.m, N))
        eq = sums.equations(n_top, out=buf, cross_out=cbuf)
        self._gram_buffer, self._cross_buffer = buf, cbuf
        per_l = self.timings_by_l_.setdefault(int(l), {})
        per_l["assemble"] = per_l.get("assemble", 0.0) + time.perf_counter() - t_asm
        t0 = self.split.start + l
        for k, a in enumerate(alphas):
            ns = ns_by_alpha[a]
            # The factorisation may overwrite the assembled equations only for the last alpha.
            last = k == len(alphas) - 1
            e = eq.leading(max(ns)) if last else _copy_equations(eq.leading(max(ns)))
            ff = FactoredFilters(e, a, overwrite=True, rms_fn=self.rms_fn,
                                 workspace=self._workspace, precision=self.precision)
            self.last_filters_ = ff
            for n, r in ff.residual_rms(self.frames, t0, self.split.eval, ns,
                                        targets=self.targets).items():
                out[(a, int(n))] = np.asarray(r, dtype=np.float64)
            if ff.precision_used_ != self.precision:
                self.float64_fallback_.append((int(l), float(a)))
            for stage, sec in ff.timings_.items():  # factor, project, score (per-stage rates)
                key = "evaluate" if stage == "score" else stage
                per_l[key] = per_l.get(key, 0.0) + sec
        for key in ("assemble", "factor", "project", "evaluate"):
            self.timings_[key] = sum(t.get(key, 0.0) for t in self.timings_by_l_.values())
        return out

    def evaluate(self, cells: Sequence[Cell]) -> list[CellScore]:
        cells = list(cells)
        for c in cells:
            self.space.index_of(c)
        if not cells:
            return []
        # (l) -> alpha -> sorted ns wanted
        want: dict[int, dict[float, list[int]]] = {}
        for c in cells:
            want.setdefault(int(c.l), {}).setdefault(float(c.alpha), []).append(int(c.n))
        for per_a in want.values():
            for a in per_a:
                per_a[a] = sorted(set(per_a[a]))
        series: dict[tuple[int, float, int], np.ndarray] = {}
        seconds: dict[tuple[int, float, int], float] = {}
        import warnings

        # Numerical warnings (a factor that fell back to an eigen-decomposition) are collected
        # once each in ``warnings_`` for the caller to report, not printed per cell.
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            if self._engine is None and set(want) == set(self.space.l):
                self._stream_batch(want, series, seconds)
            else:
                engine = self._stored_engine()
                for l, per_a in want.items():  # noqa: E741
                    t0 = time.perf_counter()
                    got = self._score_sums(engine.sums(l), l, sorted(per_a), per_a)
                    dt = time.perf_counter() - t0
                    self.timings_["score"] += dt
                    for (a, n), r in got.items():
                        series[(l, a, n)] = r
                        seconds[(l, a, n)] = dt / len(got)
        for w in caught:
            text = str(w.message)
            if text not in self.warnings_:
                self.warnings_.append(text)
        return [self._cell_score(c, series[(int(c.l), float(c.alpha), int(c.n))],
                                 seconds[(int(c.l), float(c.alpha), int(c.n))]) for c in cells]

    def _stream_batch(self, want: dict[int, dict[float, list[int]]],
                      series: dict[tuple[int, float, int], np.ndarray],
                      seconds: dict[tuple[int, float, int], float]) -> None:
        """One pass; score each ``l`` when the pass reaches it, then drop its sums."""
        from telemetry_tools.control.covariance import LagCovariances
        from telemetry_tools.progress import track

        x = self.frames
        ls = sorted(want)
        # Each snapshot is scored (and dropped) before the next update: no copy of the sums.
        acc = LagCovariances(x.shape[1], self.n_max, self.lag, checkpoints=ls,
                             copy_snapshots=False)
        a = self.split.start - self.n_max + 1
        b = self.split.start + ls[-1] + self.lag
        step = 4096
        # Blocks of `step` frames, split where a checkpoint falls (the accumulator's flushes
        # are the same as without the split, so are its sums).
        cuts = sorted(set(range(a, b, step)) | {a + acc.K + l_ for l_ in ls} | {b})
        t_seg = time.perf_counter()
        with track(self.progress, b - a, "grid") as bar:
            for s, e in zip(cuts[:-1], cuts[1:], strict=True):
                for snap in acc.update(x[s:e]):
                    t1 = time.perf_counter()
                    self.timings_["accumulate"] += t1 - t_seg
                    per_a = want[snap.l]
                    got = self._score_sums(snap, snap.l, sorted(per_a), per_a)
                    t2 = time.perf_counter()
                    self.timings_["score"] += t2 - t1
                    # A cell's share: the pass since the previous l plus this l's scoring.
                    share = (t2 - t_seg) / len(got)
                    for (al, n), r in got.items():
                        series[(snap.l, al, n)] = r
                        seconds[(snap.l, al, n)] = share
                    t_seg = time.perf_counter()
                bar.update(e - s)
        self.timings_["accumulate"] += time.perf_counter() - t_seg

    def _cell_score(self, c: Cell, r: np.ndarray, seconds: float) -> CellScore:
        from telemetry_tools.control.metrics import summary

        s = summary(r)
        return CellScore(c, s["median_rms_nm"], s["mean_rms_nm"], s["p90_rms_nm"], seconds,
                         r if self.keep_series else None, {"frames": s["frames"]})

    def rescored(self, rms_fn: Any, info: dict[str, Any] | None = None) -> EOFScorer:
        """The same cells scored by another per-frame function (e.g. a focal-plane metric),
        sharing this scorer's lag sums: one accumulation pass serves both. The sums of every
        ``l`` are kept in memory (``(n_max + lag)·m²`` float64 each), so both then build cells
        on demand rather than in one streaming pass."""
        import copy

        other = copy.copy(self)
        other._engine = self._stored_engine()
        other.rms_fn = rms_fn
        other.info = {**self.info, **(info or {})}
        other.timings_ = {"accumulate": 0.0, "score": 0.0}
        other.timings_by_l_ = {}
        other.warnings_ = []
        other._gram_buffer = None  # its own: the two may score at the same time
        other._cross_buffer = None
        other._workspace = {}
        other.last_filters_ = None
        other.float64_fallback_ = []
        return other

    def hold_rms(self, l: int) -> np.ndarray:  # noqa: E741
        """Per-frame RMS of "no prediction" (hold the frame measured at ``t`` until ``t + lag``)
        on the evaluation frames of training length ``l``: the baseline a cell must beat."""
        from telemetry_tools.control.metrics import rms

        a = self.split.start + int(l)
        E, lag = self.split.eval, self.lag
        x = self.frames
        y = x if self.targets is None else self.targets
        held = np.asarray(y[a + lag:a + lag + E], np.float64) - x[a:a + E]
        return rms(held) if self.rms_fn is None else self.rms_fn(held)

    def describe(self) -> dict[str, Any]:
        return {"scorer": "eof", "lag": self.lag, "start": self.split.start,
                "eval": self.split.eval, "frames": self.split.frames,
                "points": int(self.frames.shape[1]), "precision": self.precision,
                **({"float64_fallback": [list(v) for v in sorted(set(self.float64_fallback_))]}
                   if self.precision == "float32" else {}), **self.info}


def _copy_equations(eq: Any) -> Any:
    import copy

    out = copy.copy(eq)
    out.gram = np.array(eq.gram, order="F", copy=True)
    out.cross = np.array(eq.cross, copy=True)
    return out


class RollingScorer(EOFScorer):
    """Rolling EOF filters (:class:`~telemetry_tools.control.rolling.RollingEOF`) on the grid
    split: cell ``(l, n, alpha, every, blend)`` serves the evaluation prediction times
    ``[start + l, start + l + eval)`` with filters retrained every ``every`` frames on the
    latest ``l`` histories; its first filter is the :class:`EOFScorer` cell's (so with
    ``every ≥ eval`` the two are equal). The space must have the rolling axes.

    Every ``(l, n, alpha, every)`` runs one retraining schedule; all its ``blend`` values share
    the fresh filters of that schedule (a blend is a recursion over them). Scored in float64
    whatever ``precision`` says (:meth:`describe` records ``"float64"``).
    """

    def __init__(self, frames: np.ndarray, space: SearchSpace, **kw: Any) -> None:
        if not space.rolling:
            raise TTError("a rolling search needs retrain_every values (the every axis)",
                          params=("retrain_every",))
        super().__init__(frames, space, **kw)
        self.precision = "float64"  # RollingEOF and apply_filter are float64

    def evaluate(self, cells: Sequence[Cell]) -> list[CellScore]:
        import warnings

        from telemetry_tools.control.rolling import RollingEOF, apply_filter
        from telemetry_tools.progress import track

        cells = list(cells)
        for c in cells:
            self.space.index_of(c)
        groups: dict[tuple[int, int, float, int], list[float]] = {}
        for c in cells:
            groups.setdefault((int(c.l), int(c.n), float(c.alpha), int(c.every)), []).append(
                float(c.blend))
        x, y = self.frames, (self.frames if self.targets is None else self.targets)
        E, lag = self.split.eval, self.lag
        rms_fn = self.rms_fn
        if rms_fn is None:
            from telemetry_tools.control.metrics import rms as rms_fn
        got: dict[tuple[int, int, float, int, float], tuple[np.ndarray, float]] = {}
        with warnings.catch_warnings(record=True) as caught, \
                track(self.progress, len(groups), "rolling grid", "schedules") as bar:
            warnings.simplefilter("always")
            for (l, n, a, K), blends in groups.items():  # noqa: E741
                t_start = time.perf_counter()
                bl = sorted(set(blends))
                t0 = self.split.start + l
                model = RollingEOF(n=n, alpha=a, lag=lag, l=l, every=K, blend=0.0)
                cur: dict[float, np.ndarray] = {}
                series = {b: np.empty(E) for b in bl}
                for p, q, F_new in model.segments(x, t0, t0 + E):
                    pred = np.empty((q - p, x.shape[1]))
                    for b in bl:
                        F = F_new if b not in cur or b == 0.0 else b * cur[b] + (1 - b) * F_new
                        cur[b] = F
                        apply_filter(x, p, q, F, n, "state", pred)
                        r = np.asarray(y[p + lag:q + lag], np.float64) - pred
                        series[b][p - t0:q - t0] = rms_fn(r)
                dt = (time.perf_counter() - t_start) / len(bl)
                self.timings_["score"] += dt * len(bl)
                for b in bl:
                    got[(l, n, a, K, b)] = (series[b], dt)
                bar.update(1)
        for w in caught:
            text = str(w.message)
            if text not in self.warnings_:
                self.warnings_.append(text)
        out = []
        for c in cells:
            r, dt = got[(int(c.l), int(c.n), float(c.alpha), int(c.every), float(c.blend))]
            out.append(self._cell_score(c, r, dt))
        return out

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "scorer": "rolling_eof"}
