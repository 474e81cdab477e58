"""The replay engine: recorded stream -> controllers -> per-frame residuals -> summary.

The chronological split (the one definition that replay, grid and annealing share):

* ``start`` is the first training *prediction time* ``t`` (the newest frame of the first training
  history); the default is ``n - 1``, the first time with a full history.
* training uses the prediction times ``[start, start + l)``, i.e. frames
  ``[start - n + 1, start + l + lag)``;
* evaluation uses the prediction times ``[start + l, start + l + E)``; the scored (target) frames
  are ``[start + l + lag, start + l + lag + E)``, all after every training frame.

Positions here index the loaded frames; with dropped frames, histories never straddle a gap.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError


@dataclass(frozen=True)
class Split:
    """Where training and evaluation sit in a stream of ``total`` frames (positions)."""

    total: int
    l: int  # noqa: E741 - the paper's name
    n: int
    lag: int
    start: int
    eval: int

    @property
    def train_t(self) -> tuple[int, int]:
        """Training prediction times ``[a, b)``."""
        return self.start, self.start + self.l

    @property
    def eval_t(self) -> tuple[int, int]:
        """Evaluation prediction times ``[a, b)``."""
        a = self.start + self.l
        return a, a + self.eval

    @property
    def train_frames(self) -> tuple[int, int]:
        """Frames the training reads, ``[a, b)``."""
        return self.start - self.n + 1, self.start + self.l + self.lag

    @property
    def eval_frames(self) -> tuple[int, int]:
        """Scored (target) frames, ``[a, b)``."""
        a, b = self.eval_t
        return a + self.lag, b + self.lag


def split(total: int, l: int, n: int, lag: int, start: int | None = None,  # noqa: E741
          eval: int | None = None) -> Split:
    """Validate hyper-parameters against the frames available and place the windows.

    Raises
    ------
    TTError
        With one line that says what does not fit and what would.
    """
    if total < 1:
        raise TTError("the log has no frames; ingest some telemetry first (tt ingest)")
    if n < 1:
        raise TTError(f"history length n must be at least 1 (got {n})")
    if lag < 1:
        raise TTError(f"lag must be at least 1 frame (got {lag})")
    if l < 1:
        raise TTError(f"training length l must be at least 1 (got {l})")
    if start is None:
        start = n - 1
    if start < n - 1:
        raise TTError(f"--start {start} leaves no room for a history of n = {n} frames; "
                      f"use --start {n - 1} or more")
    room = total - (start + l + lag)
    if room < 1:
        largest = total - start - lag - 1
        hint = f"the largest l that fits is {largest}" if largest >= 1 else "no l fits"
        raise TTError(f"l + n + lag = {l + n + lag} does not fit the {total} frames available "
                      f"(start {start}); {hint}")
    if eval is None:
        eval = room
    if eval < 1:
        raise TTError(f"--eval must be at least 1 frame (got {eval})")
    if eval > room:
        raise TTError(f"--eval {eval} is more than the {room} frames after the training window; "
                      f"use --eval {room} or a smaller l")
    return Split(total, l, n, lag, start, eval)


@dataclass
class Telemetry:
    """A stream loaded for replay: valid points only, in the log's units (nm unless the log
    says otherwise, e.g. V or counts; every score is then in those units)."""

    X: np.ndarray  # (T, m) float32
    frames: np.ndarray  # (T,) int64 frame numbers
    times_ns: np.ndarray  # (T,) int64
    mask: np.ndarray | None  # (ny, nx) bool for maps; None for vectors
    rate: float
    units: str
    channel: str
    path: str
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    rms_fn: Any = None
    """Per-frame RMS in nm of residual rows ``(k, m) -> (k,)``; None: ``metrics.rms``."""
    space: str = "pupil"
    """What a row holds: ``pupil`` points, ``actuator`` commands or ``modal`` coefficients."""
    map_fn: Any = None
    """Rows ``(k, m) -> (k, ny, nx)`` pupil maps for vectors (DM commands through the influence
    functions); None: vectors stay vectors."""
    pupil: dict[str, Any] = field(default_factory=dict)
    """How the scored points were chosen: ``source``, ``points``, ``grid_points`` (empty for
    vectors scored as they are)."""

    def rms(self, rows: np.ndarray) -> np.ndarray:
        """Per-frame residual RMS in nm (through the influence functions for DM vectors)."""
        from telemetry_tools import metrics

        return metrics.rms(rows) if self.rms_fn is None else self.rms_fn(rows)

    def to_map(self, rows: np.ndarray) -> np.ndarray:
        """Put valid-point rows ``(k, m)`` back on the pupil grid ``(k, ny, nx)`` (NaN outside)."""
        if self.mask is None:
            return rows if self.map_fn is None else self.map_fn(rows)
        out = np.full((rows.shape[0], *self.mask.shape), np.nan, dtype=np.float32)
        out[:, self.mask] = rows
        return out


def default_channel(reader: Any) -> str:
    """The stream to replay: the pupil maps if present, else pseudo-open-loop or DM commands."""
    for topic in ("/wfs/phase", "/pol/commands", "/truth/phase"):
        if topic in reader.channels:
            return topic
    raise TTError(f"{reader.path} has no phase or POL channel "
                  f"(channels: {', '.join(sorted(reader.channels)) or 'none'}); "
                  "pass --channel")


def load(reader: Any, channel: str | None = None, stop: int | None = None,
         quiet: bool = True, space: str = "actuator") -> Telemetry:
    """Read ``channel`` of an open :class:`~telemetry_tools.log.reader.LogReader` into memory.

    Only the valid pupil points are kept (the mask attachment), as float32 ``(T, m)``.
    ``stop`` limits reading to the first ``stop`` frames (positions). DM vectors (a channel
    with as many values as the ``influence_functions.npy`` attachment has actuators, e.g. a bench
    log's ``/pol/commands``) are scored in nm on the pupil through the influence functions;
    ``space="modal"`` also turns them into modal coefficients (orthonormal DM modes over the
    pupil, in nm) before the replay.
    """
    if space not in ("actuator", "modal"):
        raise TTError(f"space must be 'actuator' or 'modal', got {space!r}")
    from telemetry_tools.progress import Progress

    channel = channel or default_channel(reader)
    if channel not in reader.channels:
        raise TTError(f"channel {channel} is not in {reader.path} "
                      f"(channels: {', '.join(sorted(reader.channels))})")
    info = reader.channels[channel]
    total = int(info.count) if stop is None else min(int(info.count), int(stop))
    if total < 1:
        raise TTError(f"{reader.path} has no frames on {channel}; ingest some telemetry first")
    meta = reader.metadata
    tt_meta = meta.get("telemetry_tools", {})
    mask = None
    if info.kind == "image":
        if "pupil_mask.npy" in reader.attachment_names:
            mask = reader.array_attachment("pupil_mask.npy").astype(bool)
        else:
            mask = np.ones(info.shape, dtype=bool)
        keep = mask.ravel()
        m = int(keep.sum())
    else:
        keep = None
        m = int(np.prod(info.shape))
    X = np.empty((total, m), dtype=np.float32)
    frames = np.empty(total, dtype=np.int64)
    times = np.empty(total, dtype=np.int64)
    pos = 0
    with Progress(total, f"read {channel}", quiet=quiet) as bar:
        for block in reader.iter_blocks(channel):
            k = min(len(block.frames), total - pos)
            if k <= 0:
                break
            data = block.data[:k]
            X[pos:pos + k] = data[:, keep] if keep is not None else data
            frames[pos:pos + k] = block.frames[:k]
            times[pos:pos + k] = block.times_ns[:k]
            pos += k
            bar.update(k)
    if pos < total:
        X, frames, times = X[:pos], frames[:pos], times[:pos]
    if not np.all(np.isfinite(X[: min(pos, 1000)])):
        raise TTError(f"{channel} of {reader.path} holds NaN or inf values inside the pupil")
    rate = float(tt_meta.get("rate_hz", "nan"))
    if not np.isfinite(rate) and len(times) > 1:
        rate = 1e9 / float(np.median(np.diff(times)))
    rms_fn, kind, map_fn = None, "pupil", None
    pupil: dict[str, Any] = {}
    if mask is not None:
        pupil = {"source": "pupil_mask.npy" if "pupil_mask.npy" in reader.attachment_names
                 else "all points (the log has no pupil_mask.npy)",
                 "points": m, "grid_points": int(mask.size)}
    if mask is None and "influence_functions.npy" in reader.attachment_names:
        IF = reader.array_attachment("influence_functions.npy")  # noqa: N806
        if IF.shape[0] == m:
            from telemetry_tools.control.pol import DMMetric, MirrorSurfaces

            pm, pupil = dm_pupil(reader, IF)
            metric = DMMetric(IF, pm)
            kind = space
            if space == "modal":
                X = metric.to_modes(X).astype(np.float32)
                rms_fn = _modal_rms
            else:
                rms_fn = metric.rms_nm
                map_fn = MirrorSurfaces(IF, pm) if IF.ndim == 3 else None
    if space == "modal" and kind != "modal":
        raise TTError(f"--space modal needs DM vectors with an influence_functions.npy "
                      f"attachment of as many actuators; {channel} of {reader.path} is not one")
    if rms_fn is None:
        # The score removes each frame's mean over the points (piston), so the data does too:
        # a piston (even a constant offset) must not steer the EOF fit through the
        # regularisation when it cannot change the score (a constant offset moved EOF by
        # several % before). Modal coefficients are piston-free already; actuator space is
        # scored through the influence functions and is left as recorded.
        remove_piston_rows(X)
    return Telemetry(X=X, frames=frames, times_ns=times, mask=mask, rate=rate,
                     # the channel's own unit first (an AOT log's slopes and commands differ)
                     units=info.units or tt_meta.get("units") or "nm", channel=channel,
                     path=str(reader.path),
                     metadata=meta, rms_fn=rms_fn, space=kind, map_fn=map_fn, pupil=pupil)


def remove_piston_rows(X: np.ndarray, block: int = 8192) -> np.ndarray:
    """Subtract each row's mean (piston) in place, the mean taken in float64; returns ``X``."""
    for a in range(0, X.shape[0], block):
        rows = X[a:a + block]
        rows -= rows.mean(axis=1, dtype=np.float64, keepdims=True)
    return X


def dm_pupil(reader: Any, influence_functions: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
    """The pupil DM vectors are scored on, and how it was chosen.

    The log's ``pupil_mask.npy`` when it has one; otherwise the support of the influence
    functions (:func:`telemetry_tools.control.pol.influence_support`), never the whole grid,
    whose points no actuator reaches would lower every RMS by ``sqrt(support / grid)``.
    """
    from telemetry_tools.control.pol import SUPPORT_REL, influence_support

    grid = int(np.prod(np.asarray(influence_functions).shape[1:]))
    if "pupil_mask.npy" in reader.attachment_names:
        pm = reader.array_attachment("pupil_mask.npy").astype(bool)
        return pm, {"source": "pupil_mask.npy", "points": int(pm.sum()), "grid_points": grid}
    pm = influence_support(influence_functions)
    return pm, {"source": f"support of the influence functions (|IF| >= {SUPPORT_REL:g} of its "
                          "peak; the log has no pupil_mask.npy)",
                "points": int(pm.sum()), "grid_points": grid}


def _modal_rms(rows: np.ndarray) -> np.ndarray:
    """Pupil RMS of orthonormal modal coefficients in nm: their Euclidean norm."""
    r = np.asarray(rows, dtype=np.float64)
    return np.sqrt(np.einsum("ij,ij->i", r, r))


def log_lag(metadata: dict[str, dict[str, str]], default: int = 2) -> int:
    """The lag (frames) a log records, or ``default`` when it records none (array imports)."""
    text = metadata.get("telemetry_tools", {}).get("lag_frames", "")
    try:
        return int(round(float(text))) if text.strip() else default
    except ValueError:
        raise TTError(f"the log's lag_frames metadata {text!r} is not a number; pass --lag") \
            from None


RAD2_500NM_IN_NM2 = (500.0 / (2 * np.pi)) ** 2  # 1 rad² of phase at 500 nm, in nm² of OPD


def default_alpha(units: str) -> float | str:
    """The paper's α = 1 rad² (at 500 nm) for OPD in nm; a relative α for other units."""
    return RAD2_500NM_IN_NM2 if units == "nm" else "1e-6rel"


def contiguous_runs(frames: np.ndarray) -> list[tuple[int, int]]:
    """Positions ``[a, b)`` of the gap-free stretches of a frame-number sequence."""
    if len(frames) == 0:
        return []
    breaks = np.flatnonzero(np.diff(frames) != 1) + 1
    edges = np.concatenate([[0], breaks, [len(frames)]])
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def drop_gap_windows(frames: np.ndarray, n: int, lag: int) -> np.ndarray:
    """Boolean (T,) mask of prediction times whose history and target lie in one gap-free stretch."""
    ok = np.zeros(len(frames), dtype=bool)
    for a, b in contiguous_runs(frames):
        lo, hi = a + n - 1, b - lag
        if hi > lo:
            ok[lo:hi] = True
    return ok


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


@dataclass
class ReplayResult:
    """Everything a replay produced; sinks turn it into tables, JSON and rerun recordings."""

    params: dict[str, Any]
    split: Split
    target_frames: np.ndarray
    controllers: dict[str, ControllerResult]
    eof_info: dict[str, Any]
    maps: dict[str, np.ndarray]
    map_frames: np.ndarray
    spectrum: np.ndarray | None
    timings: dict[str, float]
    warnings: list[str]
    focal: Any = None
    """:class:`~telemetry_tools.focal_replay.FocalResult` when focal metrics were asked for."""

    def to_json(self) -> dict[str, Any]:
        """The machine-readable summary (``tt replay --json``)."""
        ctrl = {k: {kk: (float(vv) if kk != "frames" else int(vv)) for kk, vv in c.summary.items()}
                | {"label": c.label} for k, c in self.controllers.items()}
        out = dict(self.params)
        out.update({
            "train_frames": list(map(int, self.frame_range(self.split.train_frames))),
            "eval_frames": list(map(int, self.frame_range(self.split.eval_frames))),
            "controllers": ctrl,
            "ratios": self.ratios(),
            "eof": self.eof_info,
            "timings_s": {k: round(v, 4) for k, v in self.timings.items()},
            "warnings": self.warnings,
        })
        if self.focal is not None:
            out["focal"] = self.focal.to_json()
        return out

    def frame_range(self, pos: tuple[int, int]) -> tuple[int, int]:
        """Positions to frame numbers (``[first, last + 1)``)."""
        fr = self.params["_frames"]
        return int(fr[pos[0]]), int(fr[pos[1] - 1]) + 1

    def ratios(self) -> dict[str, dict[str, float]]:
        """Median RMS of each baseline over that of each other controller (> 1: it does better)."""
        out: dict[str, dict[str, float]] = {}
        for name, c in self.controllers.items():
            out[name] = {f"vs_{b}": _ratio(self.controllers[b].summary["median_rms_nm"],
                                           c.summary["median_rms_nm"])
                         for b in self.controllers if b != name}
        return out


def replay(tel: Telemetry, l: int, n: int, alpha: float | str = 1.0, lag: int = 2,  # noqa: E741
           start: int | None = None, eval: int | None = None, target: str = "state",
           baselines: tuple[str, ...] = ("no_prediction", "integrator"), gain: float = 0.2,
           leak: float = 0.0, gain_scan: bool = False, map_every: int = 100,
           max_maps: int = 200, quiet: bool = True, focal: Any = None) -> ReplayResult:
    """Train EOF on the training window of ``tel`` and score it and the baselines after it.

    Parameters
    ----------
    tel : Telemetry
        The loaded stream (see :func:`load`).
    l, n, alpha, lag, target
        EOF hyper-parameters; ``alpha`` in data units squared or relative (``"1e-6rel"``).
    start, eval
        Placement of the windows (see :func:`split`).
    baselines : tuple of str
        Any of ``"no_prediction"``, ``"integrator"``.
    map_every : int
        Keep input / prediction / residual maps of every ``map_every``-th evaluation frame.
    focal : FocalConfig, optional
        Also compute the focal-plane and temporal metrics
        (:func:`telemetry_tools.focal_replay.focal_metrics`) of every controller.
    """
    from telemetry_tools import metrics
    from telemetry_tools.control.baselines import Hold, Integrator
    from telemetry_tools.control.baselines import gain_scan as run_gain_scan
    from telemetry_tools.control.eof import EOF

    sp = split(len(tel.X), l, n, lag, start, eval)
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
        _fit_runs(model, tel.X, train_runs, n, lag, 8192, quiet)
    notes.extend(str(w.message) for w in caught)
    timings["train"] = time.perf_counter() - t0

    # Evaluation: histories may reach back into the training frames (they are past measurements).
    t1 = time.perf_counter()
    Xe = tel.X[ea - n + 1: eb + lag]
    pred = model.predict(Xe)[: eb - ea]  # predictions made at t = ea … eb-1 for t + lag
    truth = tel.X[ea + lag: eb + lag]
    resid_eof = truth.astype(np.float64) - pred
    controllers: dict[str, ControllerResult] = {}
    rms = tel.rms(resid_eof)
    controllers["eof"] = ControllerResult(
        "eof", f"EOF (n={n}, l={l})", rms, metrics.summary(rms))
    timings["eof_eval"] = time.perf_counter() - t1

    resid: dict[str, np.ndarray] = {"eof": resid_eof}
    if "no_prediction" in baselines:
        r = Hold(lag=lag).residuals(tel.X, ea, eb)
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
                         f"({min(med):.2f} nm median) over {len(gains)} gains")
        integ = Integrator(gain=g, leak=leak, lag=lag)
        # The loop cannot run through dropped frames: it is closed again (flat mirror) at each
        # gap-free stretch and scored only once settled (baselines.settle_frames).
        r = integ.residuals(tel.X, ea, eb, frames=tel.frames)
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
        truth, pred, target_frames = truth[keep_e], pred[keep_e], target_frames[keep_e]
    # Maps of every k-th evaluation frame for the recording.
    idx = np.arange(0, len(target_frames), max(1, map_every))[:max_maps]
    maps = {"input": tel.to_map(truth[idx])}
    maps["prediction/eof"] = tel.to_map(pred[idx].astype(np.float32))
    for name, r in resid.items():
        maps[f"residual/{name}"] = tel.to_map(r[idx].astype(np.float32))
    focal_res = None
    if focal is not None:
        from telemetry_tools.focal_replay import focal_metrics

        focal_res = focal_metrics(tel, resid, truth, focal, short_index=idx, quiet=quiet)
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
        "_frames": tel.frames, "space": tel.space,
    }
    if tel.pupil:
        params["pupil"] = dict(tel.pupil)
    pol_meta = tel.metadata.get("pol", {})
    if pol_meta.get("latency_frames"):
        params["pol_latency_frames"] = float(pol_meta["latency_frames"])
    timings["total"] = time.perf_counter() - t0
    return ReplayResult(params=params, split=sp, target_frames=target_frames,
                        controllers=controllers, eof_info=eof_info, maps=maps,
                        map_frames=target_frames[idx], spectrum=spectrum, timings=timings,
                        warnings=_dedupe(notes), focal=focal_res)


def _ratio(a: float, b: float) -> float:
    """``a / b`` for medians: 1 when both are 0, inf when only ``b`` is."""
    if b == 0:
        return 1.0 if a == 0 else float("inf")
    return float(a / b)


def _true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[a, b)`` of the runs of True in a boolean array."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    edges = np.flatnonzero(np.diff(m.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _fit_runs(model: Any, X: np.ndarray, runs: list[tuple[int, int]], n: int, lag: int,
              block: int, quiet: bool) -> None:
    """Train ``model`` on the prediction times of one or more gap-free runs ``[a, b)`` (positions).

    Each run streams its own frames ``[a - n + 1, b + lag)`` after :meth:`EOF.break_run`, so no
    history spans a gap.
    """
    from telemetry_tools.progress import Progress

    total = sum(b - a + n - 1 + lag for a, b in runs)
    with Progress(total, "train EOF", quiet=quiet) as bar:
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


def format_table(res: ReplayResult) -> str:
    """A readable summary table for the terminal."""
    p, sp = res.params, res.split
    tr, ev = res.frame_range(sp.train_frames), res.frame_range(sp.eval_frames)
    info = res.eof_info
    lines = [
        f"replay of {p['log']}  {p['channel']}  (m = {info['m']} points, {p['rate_hz']:g} Hz, "
        f"units {p['units']})",
        f"train: frames {tr[0]}–{tr[1]}  (l = {p['l']} histories, n = {p['n']}, lag = {p['lag']}, "
        + (f"alpha = {p['alpha']} = {info['alpha_abs']:.4g} {p['units']}²"
           if isinstance(p["alpha"], str) else f"alpha = {p['alpha']:.6g} {p['units']}²")
        + f", target {p['target']})",
        f"eval:  frames {ev[0]}–{ev[1]}  ({sp.eval} frames)",
    ]
    if p.get("space") in ("actuator", "modal"):
        lat = p.get("pol_latency_frames")
        lines.append(f"DM vectors in {p['space']} space, scored in {p['units']} on the pupil "
                     "through the "
                     "influence functions"
                     + (f"; POL latency {lat:.3f} frames (estimated from the slopes and commands)"
                        if lat is not None else ""))
    if p.get("pupil"):
        pu = p["pupil"]
        lines.append(f"pupil: {pu['points']} of {pu['grid_points']} points, {pu['source']}")
    if info.get("eigenvalue_max") is not None:
        lines.append(f"D Dᵀ: eigenvalues {info['eigenvalue_min']:.3g} … {info['eigenvalue_max']:.3g}"
                     f" {p['units']}², effective rank {info['rank']} of m·n = {info['mn']}")
    names = list(res.controllers)
    base = [b for b in ("no_prediction", "integrator") if b in res.controllers]
    u = p["units"]
    head = f"{'controller':<30}{'median ' + u:>11}{'mean ' + u:>10}{'p90 ' + u:>10}"
    head += "".join(f"{'gain vs ' + ('hold' if b == 'no_prediction' else 'integ.'):>16}"
                    for b in base)
    lines += ["", head, "-" * len(head)]
    for name in names:
        c = res.controllers[name]
        s = c.summary
        row = (f"{c.label:<30}{s['median_rms_nm']:>11.2f}{s['mean_rms_nm']:>10.2f}"
               f"{s['p90_rms_nm']:>10.2f}")
        for b in base:
            row += (f"{'—':>16}" if b == name else
                    f"{_ratio(res.controllers[b].summary['median_rms_nm'], s['median_rms_nm']):>15.2f}×")
        lines.append(row)
    lines.append(f"\n(train {res.timings['train']:.2f} s, total {res.timings['total']:.2f} s)")
    for w in res.warnings:
        lines.append(f"warning: {w}")
    return "\n".join(lines)
