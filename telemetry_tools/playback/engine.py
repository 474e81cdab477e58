"""The replay engine: one EOF filter against the baselines on the evaluation frames."""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.playback.split import (
    Split,
    _true_runs,
    contiguous_runs,
    drop_gap_windows,
    split,
)
from telemetry_tools.playback.telemetry import Telemetry
from telemetry_tools.progress import ProgressArg


@dataclass
class ControllerResult:
    """Per-frame residual RMS of one controller over the evaluation frames."""

    name: str
    label: str
    rms_nm: np.ndarray
    summary: dict[str, float]
    frames: np.ndarray | None = None
    """Target frames of ``rms_nm`` when they are not the result's ``target_frames`` (the
    integrator, scored only where it has settled)."""
    median_ci: Any = None
    """:class:`~telemetry_tools.control.bootstrap.MedianCI` of ``summary["median_rms_nm"]``
    (a circular block bootstrap over ``rms_nm``), None when intervals were not asked for."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Parameters of the controller beyond its label (the rolling EOF's ``every``, ``blend``,
    ``window``, ``retrains``)."""


class LazyMaps(Mapping[str, np.ndarray]):
    """Pupil maps ``(k, ny, nx)`` by name, each made from its valid-point rows on first use."""

    def __init__(self, make: Callable[[np.ndarray], np.ndarray],
                 rows: dict[str, np.ndarray]) -> None:
        self._make, self._rows = make, rows
        self._maps: dict[str, np.ndarray] = {}

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self._maps:
            self._maps[key] = self._make(self._rows[key])
        return self._maps[key]

    def __contains__(self, key: object) -> bool:
        return key in self._rows

    def __iter__(self) -> Iterator[str]:
        return iter(self._rows)

    def __len__(self) -> int:
        return len(self._rows)


@dataclass
class ReplayResult:
    """Everything a replay produced; sinks turn it into tables, JSON and rerun recordings."""

    params: dict[str, Any]
    split: Split
    target_frames: np.ndarray
    controllers: dict[str, ControllerResult]
    eof_info: dict[str, Any]
    maps: Mapping[str, np.ndarray]
    map_frames: np.ndarray
    spectrum: np.ndarray | None
    timings: dict[str, float]
    warnings: list[str]
    focal: Any = None
    """:class:`~telemetry_tools.playback.focal.FocalResult` when focal metrics were asked for."""
    frames: np.ndarray | None = None
    """Frame number of every position of the replayed telemetry (``(T,)`` int64)."""
    closed_loop: Any = None
    """:class:`~telemetry_tools.experiments.closed_loop.ClosedLoopCheck` of a bench log."""
    metric: str = "rms"
    """The score the result is ranked by: ``rms``, ``strehl`` or ``contrast``."""
    outputs: dict[str, Any] = field(default_factory=dict)
    """Files written from this result: ``rrd`` (path or None), ``figures`` (list of paths)."""
    bootstrap: dict[str, Any] = field(default_factory=dict)
    """How the controllers' ``median_ci`` were computed (method, rule, draws, seed, level)."""
    model: Any = field(default=None, repr=False)
    """The fitted :class:`~telemetry_tools.control.eof.EOF` (the closed-loop check reuses it)."""

    def to_dict(self) -> dict[str, Any]:
        """Everything ``tt replay --json`` prints: :meth:`to_json`, the metric and its scores,
        the closed-loop check and the outputs written."""
        from telemetry_tools.playback.focal import scores

        out = self.to_json()
        out["metric"] = self.metric
        out["scores"] = scores(self, self.metric)
        if "figures" in self.outputs:
            out["figures"] = [str(p) for p in self.outputs["figures"]]
        out["rrd"] = self.outputs.get("rrd") or None
        if self.closed_loop is not None:
            out["closed_loop"] = self.closed_loop.as_dict()
        return out

    def summary(self) -> dict[str, dict[str, float]]:
        """Median / mean / p90 residual RMS (and frame count) per controller."""
        return {k: dict(c.summary) for k, c in self.controllers.items()}

    def to_json(self) -> dict[str, Any]:
        """The machine-readable summary (``tt replay --json``)."""
        ctrl = {k: {kk: (float(vv) if kk != "frames" else int(vv)) for kk, vv in c.summary.items()}
                | {"label": c.label} | ({"params": dict(c.extra)} if c.extra else {})
                for k, c in self.controllers.items()}
        for k, c in self.controllers.items():
            if c.median_ci is not None:
                ctrl[k]["median_ci_nm"] = [c.median_ci.low, c.median_ci.high]
                ctrl[k]["ci_block_frames"] = c.median_ci.block
        out = dict(self.params)
        out.update({
            "train_frames": list(map(int, self.frame_range(self.split.train_frames))),
            "eval_frames": list(map(int, self.frame_range(self.split.eval_frames))),
            "controllers": ctrl,
            "ratios": self.ratios(),
            "eof": self.eof_info,
            "timings_s": {k: round(v, 4) for k, v in self.timings.items()},
            "warnings": self.warnings,
            "bootstrap": self.bootstrap,
        })
        if self.focal is not None:
            out["focal"] = self.focal.to_json()
        return out

    def frame_range(self, pos: tuple[int, int]) -> tuple[int, int]:
        """Positions to frame numbers (``[first, last + 1)``)."""
        fr = self.frames
        return int(fr[pos[0]]), int(fr[pos[1] - 1]) + 1

    def ratios(self) -> dict[str, dict[str, float]]:
        """Median RMS of each baseline over that of each other controller (> 1: it does better)."""
        out: dict[str, dict[str, float]] = {}
        for name, c in self.controllers.items():
            out[name] = {f"vs_{b}": _ratio(self.controllers[b].summary["median_rms_nm"],
                                           c.summary["median_rms_nm"])
                         for b in self.controllers if b != name}
        return out



def _eigenvalue_accuracy(model: Any, N: int) -> float:
    from telemetry_tools.control.filters import SPECTRUM_EXACT_MAX
    from telemetry_tools.control.linalg import RANGE_ACCURACY

    if getattr(model, "method_", "") == "eigh" or N <= SPECTRUM_EXACT_MAX:
        return 0.0
    return RANGE_ACCURACY

def replay(tel: Telemetry, l: int, n: int, alpha: float | str = 1.0, lag: int = 2,  # noqa: E741
           start: int | None = None, eval_frames: int | None = None, target: str = "state",
           baselines: tuple[str, ...] = ("no_prediction", "integrator"), gain: float = 0.2,
           leak: float = 0.0, gain_scan: bool = False, map_every: int = 100,
           max_maps: int = 200, progress: ProgressArg = None, focal: Any = None,
           score: str = "measured", rolling: dict[str, Any] | None = None,
           ci_draws: int = 1000, ci_seed: int = 0, ci_level: float = 0.95,
           on_fit: Any = None) -> ReplayResult:
    """Train EOF on the training window of ``tel`` and score it and the baselines after it.

    Parameters
    ----------
    tel : Telemetry
        The loaded stream (see :func:`load`).
    l, n, alpha, lag, target
        EOF hyper-parameters; ``alpha`` in data units squared or relative (``"1e-6rel"``).
    start, eval_frames
        Placement of the windows (see :func:`split`).
    baselines : tuple of str
        Any of ``"no_prediction"``, ``"integrator"``.
    map_every : int
        Keep input / prediction / residual maps of every ``map_every``-th evaluation frame.
    focal : FocalConfig, optional
        Also compute the focal-plane and temporal metrics
        (:func:`telemetry_tools.playback.focal.focal_metrics`) of every controller.
    score : str
        ``"measured"``: residual = measured frame ``t + lag`` − prediction; ``"truth"``: the
        same predictions (every controller trained on and driven by the measurement) scored
        against ``tel.truth`` at ``t + lag``, what was there.
    rolling : dict, optional
        Also run a rolling EOF (:class:`~telemetry_tools.control.rolling.RollingEOF`) with
        ``every`` (K), ``blend`` (b, default 0) and ``window`` (histories, default ``l``):
        controller ``rolling_eof``; its first filter is the static one when ``window = l``.
    ci_draws, ci_seed, ci_level
        Circular block bootstrap of each controller's per-frame RMS: a ``ci_level`` interval
        on its median (``ControllerResult.median_ci``) from ``ci_draws`` resamples (0: none).
    on_fit : callable, optional
        ``on_fit(model, split)`` is called once the filter is trained, before the evaluation
        (``tt replay`` starts the closed-loop check there, next to the rest of the replay).
    """
    from telemetry_tools.control import metrics
    from telemetry_tools.control.baselines import Hold, Integrator
    from telemetry_tools.control.baselines import gain_scan as run_gain_scan
    from telemetry_tools.control.bootstrap import check_draws, check_level
    from telemetry_tools.control.eof import EOF

    check_draws(ci_draws), check_level(ci_level)  # before the work, not after it
    if score not in ("measured", "truth"):
        raise TTError(f"score must be measured or truth (got {score!r})", params=("score",))
    if score == "truth" and tel.truth is None:
        raise TTError(f"score truth needs what was there: {tel.path} was loaded without a truth "
                      "channel (tt.load(..., truth=True), Telemetry.from_array(..., truth=...))",
                      params=("score",))
    sp = split(len(tel.X), l, n, lag, start, eval_frames)
    notes: list[str] = []
    runs = contiguous_runs(tel.frames)
    # Dropped frames: every history window (history + target) must lie inside one gap-free
    # stretch; windows that span a gap are left out of training and evaluation alike.
    train_runs = [sp.train_t]
    keep_e = None
    if len(runs) > 1:
        valid = drop_gap_windows(tel.frames, n, lag)
        a, b = sp.train_t
        ea_, eb_ = sp.eval_t
        if not valid[a:b].all() or not valid[ea_:eb_].all():
            train_runs = [(a + p, a + q) for p, q in _true_runs(valid[a:b])]
            keep_e = valid[ea_:eb_]
            if not train_runs or not keep_e.any():
                raise TTError(f"every {'training' if not train_runs else 'evaluation'} window "
                              f"spans one of the log's {len(runs) - 1} gap(s); see tt info and "
                              "choose --start / --l / --eval inside a gap-free stretch")
            notes.append(f"{int((~valid[a:b]).sum())} training and {int((~keep_e).sum())} "
                         f"evaluation windows span one of the log's {len(runs) - 1} gap(s) of "
                         "dropped frames and were left out")
    ea, eb = sp.eval_t
    if not np.any(tel.X[ea + lag: eb + lag]):
        # Nothing to correct: every score would be 0 and every gain 0 / 0.
        raise TTError(f"every evaluated frame ({eb - ea}) of {tel.channel} in {tel.path} is zero"
                      f"{' once piston is removed' if tel.rms_fn is None else ''}: there is no "
                      "wavefront to correct; check the channel (tt info) and the recording")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    model = EOF(n=n, alpha=alpha, lag=lag, target=target)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _fit_runs(model, tel.X, train_runs, n, lag, 8192, progress)
    notes.extend(str(w.message) for w in caught)
    timings["train"] = time.perf_counter() - t0
    if on_fit is not None:
        on_fit(model, sp)

    # Evaluation: histories may reach back into the training frames (they are past measurements).
    t1 = time.perf_counter()
    Xe = tel.X[ea - n + 1: eb + lag]
    pred = model.predict(Xe)[: eb - ea]  # predictions made at t = ea … eb-1 for t + lag
    # What the residuals are taken against: the measured targets, or what was there. Every
    # controller's truth residual is its measured one minus (measured − truth) at the target.
    truth = (tel.X if score == "measured" else tel.truth)[ea + lag: eb + lag]
    offset = None if score == "measured" else \
        np.asarray(tel.X[ea + lag: eb + lag], np.float64) - truth
    # The maps' prediction rows are kept before the residual is written over the prediction
    # (in place: a float64 copy of the targets and a new (E, m) result are fresh pages).
    keep_pos = np.arange(eb - ea) if keep_e is None else np.flatnonzero(keep_e)
    idx = np.arange(0, len(keep_pos), max(1, map_every))[:max_maps]
    pred_maps = pred[keep_pos[idx]].astype(np.float32)
    resid_eof = np.subtract(truth, pred, out=pred)  # float32 targets: exact in float64
    del pred
    controllers: dict[str, ControllerResult] = {}
    rms = tel.rms(resid_eof)
    controllers["eof"] = ControllerResult(
        "eof", f"EOF (n={n}, l={l})", rms, metrics.summary(rms))
    timings["eof_eval"] = time.perf_counter() - t1

    resid: dict[str, np.ndarray] = {"eof": resid_eof}
    if "no_prediction" in baselines:
        r = Hold(lag=lag).residuals(tel.X, ea, eb)
        if offset is not None:
            r -= offset
        rr_ = tel.rms(r)
        controllers["no_prediction"] = ControllerResult(
            "no_prediction", "no prediction (hold)", rr_, metrics.summary(rr_))
        resid["no_prediction"] = r
    settled = None
    if "integrator" in baselines:
        t2 = time.perf_counter()
        g = gain
        if gain_scan:
            gains, med, best = run_gain_scan(tel.X, ea, eb, leak=leak, lag=lag,
                                             rms_fn=tel.rms_fn, frames=tel.frames)
            g = float(best)
            notes.append(f"integrator gain scan: best gain {g:.3f} "
                         f"({min(med):.2f} nm median"
                         f"{', against the measurement' if offset is not None else ''}) over "
                         f"{len(gains)} gains")
        integ = Integrator(gain=g, leak=leak, lag=lag)
        # The loop cannot run through dropped frames: it is closed again (flat mirror) at each
        # gap-free stretch and scored only once settled (baselines.settle_frames).
        r = integ.residuals(tel.X, ea, eb, frames=tel.frames)
        if offset is not None:  # the loop runs on the measurement; scored on what was there
            r -= offset
        settle = integ.settle_frames()
        if settle is None:
            notes.append(f"the integrator (gain {g:g}, lag {lag}) is unstable or marginal and "
                         f"never settles; it is scored from {lag} frames after the loop closes")
        settled = integ.settled(len(tel.X), ea, eb, frames=tel.frames,
                                settle=lag if settle is None else settle)
        if keep_e is not None:
            settled &= keep_e
        if not settled.any():
            raise TTError(f"no evaluation frame is {settle} frames after a gap, the time the "
                          f"integrator (gain {g:g}) needs to settle after restarting; choose "
                          "--eval / --start inside a longer gap-free stretch or drop "
                          "--baseline integrator")
        left = int((~settled).sum()) - (0 if keep_e is None else int((~keep_e).sum()))
        if left:
            notes.append(f"integrator: restarted at each of the log's {len(runs) - 1} gap(s) "
                         f"and scored from {settle} frames after each restart (settle rule: "
                         f"lag + time for the start-up transient to decay to 0.1 %); {left} "
                         "more evaluation frames left out of its score")
        rr_ = tel.rms(r)
        controllers["integrator"] = ControllerResult(
            "integrator", f"integrator (g={g:.3g}{', leak=' + format(leak, 'g') if leak else ''})",
            rr_, metrics.summary(rr_[settled]))
        resid["integrator"] = r
        timings["integrator"] = time.perf_counter() - t2

    if rolling is not None:
        t3 = time.perf_counter()
        rc, r = _rolling(tel, rolling, l, n, alpha, lag, target, ea, eb, runs, progress)
        if offset is not None:
            r -= offset
        rc.rms_nm = tel.rms(r)
        rc.summary = metrics.summary(rc.rms_nm)
        controllers["rolling_eof"] = rc
        resid["rolling_eof"] = r
        timings["rolling_eof"] = time.perf_counter() - t3

    target_frames = tel.frames[ea + lag: eb + lag]
    if settled is not None:
        c = controllers["integrator"]
        if not settled.all():
            c.frames = target_frames[settled]
        c.rms_nm = c.rms_nm[settled]
    if keep_e is not None:
        # Only the windows inside a gap-free stretch are scored.
        for name, c in controllers.items():
            if name != "integrator":
                c.rms_nm = c.rms_nm[keep_e]
                c.summary = metrics.summary(c.rms_nm)
        resid = {k: r[keep_e] for k, r in resid.items()}
        truth, target_frames = truth[keep_e], target_frames[keep_e]
    # Maps of every k-th evaluation frame for the recording (idx: chosen above).
    # Made on first use: a replay without a recording never needs them (DM vectors: each
    # stack is a product with the influence functions).
    rows = {"input": truth[idx], "prediction/eof": pred_maps}
    for name, r in resid.items():
        rows[f"residual/{name}"] = r[idx].astype(np.float32)
    maps = LazyMaps(tel.map_maker(), rows)
    focal_res = None
    if focal is not None:
        from telemetry_tools.playback.focal import focal_metrics

        focal_res = focal_metrics(tel, resid, truth, focal, short_index=idx, progress=progress)
        notes.extend(focal_res.notes)
        if keep_e is not None:
            notes.append("residual PSDs join the gap-free evaluation windows end to end")
        timings["focal"] = focal_res.seconds

    eof_info = {
        "m": int(tel.X.shape[1]),
        "mn": int(tel.X.shape[1] * n),
        "n_train": int(getattr(model, "n_train_", l)),
        "rank": int(getattr(model, "rank_", -1)),
        "alpha_abs": float(getattr(model, "alpha_", float("nan"))),
        "eigenvalue_min": float(model.eigenvalues_[0]) if hasattr(model, "eigenvalues_") else None,
        "eigenvalue_max": float(model.eigenvalues_[1]) if hasattr(model, "eigenvalues_") else None,
        # 0: exact (eigh, or N up to SPECTRUM_EXACT_MAX); else the stated relative accuracy of
        # the Krylov bounds (linalg.eigenvalue_range)
        "eigenvalue_accuracy": _eigenvalue_accuracy(model, tel.X.shape[1] * n),
    }
    ratio = _ratio(controllers["eof"].summary["median_rms_nm"], controllers.get(
        "no_prediction", controllers["eof"]).summary["median_rms_nm"])
    if "no_prediction" in controllers and ratio > 1:
        notes.append(f"EOF is worse than no prediction here ({ratio:.2f}× its median RMS): "
                     f"l = {l} is too short for m·n = {eof_info['mn']} (EOF needs l of tens of "
                     "times m·n); try a larger l, a smaller n, or --target increment")
    spectrum = getattr(model, "spectrum_", None)
    params = {
        "log": tel.path, "channel": tel.channel, "units": tel.units, "rate_hz": tel.rate,
        "rms_units": tel.units,  # the unit of every *_rms_nm value (named for the usual case)
        "l": l, "n": n, "alpha": alpha if isinstance(alpha, str) else float(alpha), "lag": lag,
        "target": target, "start": sp.start, "eval": sp.eval, "gain": gain, "leak": leak,
        "space": tel.space, "score": score,
    }
    if score == "truth":
        params["truth_channel"] = tel.truth_channel
    if rolling is not None:
        params["rolling"] = dict(controllers["rolling_eof"].extra)
    if tel.pupil:
        params["pupil"] = dict(tel.pupil)
    pol_meta = tel.metadata.get("pol", {})
    if pol_meta.get("latency_frames"):
        params["pol_latency_frames"] = float(pol_meta["latency_frames"])
    t3 = time.perf_counter()
    boot = median_intervals(controllers, ci_draws, ci_seed, ci_level)
    timings["bootstrap"] = time.perf_counter() - t3
    timings["total"] = time.perf_counter() - t0
    return ReplayResult(params=params, split=sp, target_frames=target_frames,
                        controllers=controllers, eof_info=eof_info, maps=maps,
                        map_frames=target_frames[idx], spectrum=spectrum, timings=timings,
                        warnings=_dedupe(notes), focal=focal_res, frames=tel.frames,
                        bootstrap=boot, model=model)


def median_intervals(controllers: dict[str, ControllerResult], draws: int = 1000,
                     seed: int = 0, level: float = 0.95) -> dict[str, Any]:
    """Set every controller's ``median_ci`` (each with the block length its own series asks
    for); returns how, for the result's ``bootstrap``."""
    from telemetry_tools.control import bootstrap as bs

    draws, level = bs.check_draws(draws), bs.check_level(level)
    if not draws:
        return {"draws": 0, "note": "no confidence intervals (ci_draws = 0)"}
    for c in controllers.values():
        c.median_ci = bs.median_ci(c.rms_nm, level, draws, seed)
    return {"method": bs.METHOD, "level": level, "draws": draws, "seed": seed,
            "block_rule": bs.BLOCK_RULE,
            "block_frames": {k: c.median_ci.block for k, c in controllers.items()}}


def _rolling(tel: Telemetry, opts: dict[str, Any], l: int, n: int, alpha: float | str,  # noqa: E741
             lag: int, target: str, ea: int, eb: int, runs: list[tuple[int, int]],
             progress: ProgressArg) -> tuple[ControllerResult, np.ndarray]:
    """The rolling EOF's measured residuals on the evaluation frames and its result row."""
    from telemetry_tools.control.rolling import RollingEOF

    unknown = set(opts) - {"every", "blend", "window"}
    if unknown:
        raise TTError(f"rolling takes every, blend and window, not {', '.join(sorted(unknown))}",
                      params=("rolling",))
    if "every" not in opts or opts["every"] is None:
        raise TTError("rolling needs every, the frames between retrains (--retrain-every K)",
                      params=("retrain_every",))
    every = opts["every"]
    if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1:
        raise TTError(f"retrain_every must be a whole number of frames ≥ 1, got {every!r}",
                      params=("retrain_every",))
    blend = 0.0 if opts.get("blend") is None else opts["blend"]
    if not (isinstance(blend, (int, float, np.floating)) and 0.0 <= float(blend) <= 1.0):
        raise TTError(f"blend must be in [0, 1] (the weight of the old filter at each "
                      f"retrain; 1 keeps the first filter), got {blend!r}", params=("blend",))
    window = l if opts.get("window") is None else opts["window"]
    if isinstance(window, bool) or int(window) != window or window < 1:
        raise TTError(f"window must be a whole number of histories ≥ 1, got {window!r}",
                      params=("window",))
    window = int(window)
    if window > ea - n + 1:
        raise TTError(f"window {window} reaches before the log's first frame: the rolling "
                      f"filter of the first evaluation frame trains on the {window} histories "
                      f"before it; use window ≤ {ea - n + 1}", params=("window",))
    if len(runs) > 1:
        first, last = ea - window - n + 1, eb + lag
        if len(contiguous_runs(tel.frames[first:last])) > 1:
            raise TTError("rolling retraining needs gap-free frames from its first window to "
                          "the last evaluation frame; this stretch has dropped frames (see tt "
                          "info): choose --start / --l / --eval inside a gap-free stretch",
                          params=("rolling",))
    model = RollingEOF(n=n, alpha=alpha, lag=lag, l=window, every=every, blend=blend,
                       target=target)
    r = model.residuals(tel.X, ea, eb, progress=progress)
    label = (f"rolling EOF (n={n}, l={window}, K={int(every)}"
             f"{', b=' + format(float(blend), 'g') if blend else ''})")
    extra = {"every": int(every), "blend": float(blend), "window": window,
             "retrains": len(model.updates_)}
    return ControllerResult("rolling_eof", label, np.empty(0), {}, extra=extra), r


def _ratio(a: float, b: float) -> float:
    """``a / b`` for medians: 1 when both are 0, inf when only ``b`` is."""
    if b == 0:
        return 1.0 if a == 0 else float("inf")
    return float(a / b)


def _fit_runs(model: Any, X: np.ndarray, runs: list[tuple[int, int]], n: int, lag: int,
              block: int, progress: ProgressArg) -> None:
    """Train ``model`` on the prediction times of one or more gap-free runs ``[a, b)`` (positions).

    Each run streams its own frames ``[a - n + 1, b + lag)`` after :meth:`EOF.break_run`, so no
    history spans a gap.
    """
    from telemetry_tools.progress import track

    total = sum(b - a + n - 1 + lag for a, b in runs)
    with track(progress, total, "train EOF") as bar:
        for a, b in runs:
            model.break_run()
            for s in range(a - n + 1, b + lag, block):
                e = min(s + block, b + lag)
                model.partial_fit(X[s:e])
                bar.update(e - s)
    model.finalize(release=True)


def _dedupe(items: list[str]) -> list[str]:
    seen: dict[str, None] = {}
    for it in items:
        seen.setdefault(it, None)
    return list(seen)
