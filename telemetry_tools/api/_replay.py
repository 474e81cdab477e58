"""``replay``: one EOF filter against the baselines (and the bench's closed-loop check)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from telemetry_tools.api._inputs import (
    PathLike,
    _check_score,
    _lag,
    _load_for_replay,
    _telemetry,
    focal_config,
)
from telemetry_tools.errors import TTError

if TYPE_CHECKING:  # pragma: no cover
    from telemetry_tools.playback.engine import ReplayResult
    from telemetry_tools.playback.telemetry import Telemetry


def replay(telemetry: Telemetry | PathLike, *, l: int = 60000, n: int = 5,  # noqa: E741
           alpha: float | str | None = None, lag: int | None = None, start: int | None = None,
           eval_frames: int | None = None, target: str = "state",
           baselines: Sequence[str] = ("no_prediction", "integrator"), gain: float = 0.2,
           leak: float = 0.0, gain_scan: bool = False, map_every: int = 100,
           focal: bool = True, metric: str = "rms", wavelength_nm: float = 1650.0,
           pad: float = 4.0, dark_zone: str | tuple[float, float] | None = None,
           closed_loop: str = "auto", closed_loop_eval: int = 10000,
           channel: str | None = None, space: str = "actuator", score: str = "measured",
           retrain_every: int | None = None, blend: float | None = None,
           window: int | None = None,
           rrd: PathLike | None = None, figures: PathLike | None = None, force: bool = False,
           progress: Any = None, ci_draws: int = 1000, ci_seed: int = 0) -> ReplayResult:
    """Train one EOF filter on the first ``l`` histories and score it next to the baselines.

    Parameters
    ----------
    telemetry : a :class:`Telemetry` or a log path (read with ``channel``, ``space``).
    l, n : training length (histories) and history length (frames).
    alpha : regularisation in data units squared, or ``"1e-6rel"`` (relative to the mean
        eigenvalue of ``D Dᵀ``); default 1 rad² at 500 nm for nm data, ``1e-6rel`` otherwise.
    lag : frames between measurement and correction (default the telemetry's ``lag``).
    start, eval_frames : first training prediction time (default ``n - 1``) and number of
        evaluation frames (default all that remain).
    target : ``"state"`` or ``"increment"``.
    baselines : any of ``"no_prediction"``, ``"integrator"`` (with ``gain``, ``leak``;
        ``gain_scan`` picks the best gain).
    focal : also compute the focal-plane and temporal metrics (at ``wavelength_nm``, ``pad``
        samples per λ/D, ``dark_zone`` ``"inner:outer"`` in λ/D); skipped with a warning when the
        data are not pupil maps or DM vectors. ``metric`` ranks the controllers.
    closed_loop : ``"auto"`` (bench logs), ``"on"`` or ``"off"``: EOF inside the emulated loop
        on ``closed_loop_eval`` frames.
    score : ``"measured"`` (default): residual = measured frame ``t + lag`` − prediction;
        ``"truth"``: every controller trained on and driven by the measurement, its prediction
        scored against what was there (the log's ``/truth/phase`` or ``/truth/dm_projection``,
        a Telemetry's ``truth``).
    retrain_every, blend, window : also run a rolling EOF (controller ``rolling_eof``)
        retrained every ``retrain_every`` frames on the latest ``window`` histories (default
        ``l``), blended ``F ← blend·F_old + (1 − blend)·F_new`` (default 0).
    rrd, figures : a rerun recording and a folder of PNG figures to write (never overwriting
        without ``force``).
    ci_draws, ci_seed : a 95 % confidence interval on every controller's median from a
        circular block bootstrap of its per-frame RMS (``ci_draws`` resamples, 0 for none).

    Returns
    -------
    ReplayResult
        ``.controllers`` (per-frame RMS and summaries), ``.summary()``, ``.warnings``,
        ``.to_dict()`` (what ``tt replay --json`` prints).
    """
    from telemetry_tools.control.filters import parse_alpha
    from telemetry_tools.playback.engine import replay as _replay
    from telemetry_tools.playback.telemetry import default_alpha

    if alpha is not None:
        value, relative = parse_alpha(alpha)  # raises a one-line error for bad values
        alpha = alpha if relative else value
    if map_every < 1:
        raise TTError(f"map_every must be at least 1 (got {map_every})", params=("map_every",))
    from telemetry_tools.control.bootstrap import check_draws

    check_draws(ci_draws)
    if metric not in ("rms", "strehl", "contrast"):
        raise TTError(f"metric must be rms, strehl or contrast (got {metric!r})",
                      params=("metric",))
    if closed_loop not in ("auto", "on", "off"):
        raise TTError(f"closed_loop must be auto, on or off (got {closed_loop!r})",
                      params=("closed_loop",))
    if rrd:
        from telemetry_tools.fileio import check_output

        check_output(rrd, force)  # fail before the work, not after it
    cfg = focal_config(wavelength_nm=wavelength_nm, pad=pad, dark_zone=dark_zone) \
        if focal else None
    if cfg is None and metric != "rms":
        raise TTError(f"metric {metric} needs the focal-plane metrics; drop focal=False "
                      "(--no-focal)", params=("metric",))
    _check_score(score)
    if retrain_every is None and (blend is not None or window is not None):
        raise TTError("blend and window set the rolling EOF: give retrain_every too",
                      params=("blend", "window", "retrain_every"))
    rolling = None if retrain_every is None else \
        {"every": retrain_every, "blend": blend, "window": window}
    if isinstance(telemetry, (str, os.PathLike)):
        tel = _load_for_replay(telemetry, channel, space, progress, l, n, lag, start,
                               eval_frames, truth=score == "truth")
    else:
        tel = _telemetry(telemetry, channel, space, progress)
    lag = _lag(tel, lag)
    bench_log = tel.metadata.get("telemetry_tools", {}).get("source") == "bench"
    if closed_loop == "on" and not bench_log:
        raise TTError(f"closed_loop on needs a bench log (tt ingest of a type = \"bench\" "
                      f"scenario); {tel.path} is not one", params=("closed_loop",))
    if closed_loop_eval < 1:
        raise TTError(f"closed_loop_eval must be at least 1 (got {closed_loop_eval})",
                      params=("closed_loop_eval",))
    if alpha is None:
        alpha = default_alpha(tel.units)
    focal_skipped = None
    if cfg is not None and metric == "rms":
        from telemetry_tools.playback.focal import pupil_geometry

        try:
            pupil_geometry(tel)
        except TTError as exc:  # RMS still works; say why the focal plane is missing
            cfg, focal_skipped = None, f"no focal-plane metrics: {exc}"
    check: _Background | None = None

    def start_check(model: Any, sp: Any) -> None:
        # The check needs only the trained filter: it runs on another thread while the replay
        # evaluates, scores the baselines and forms the focal plane.
        nonlocal check
        from telemetry_tools.experiments.closed_loop import closed_loop_check_for_log

        kw = dict(l=l, n=n, alpha=float(getattr(model, "alpha_", float("nan"))), lag=lag,
                  eval_frames=closed_loop_eval,
                  **_handover(tel, model, tel.frames, sp.train_frames, target))
        check = _Background(lambda p: closed_loop_check_for_log(
            tel.metadata, path=getattr(tel, "path", None), progress=p, **kw))

    run_check = bench_log and closed_loop != "off"
    from telemetry_tools.sinks.outputs import write_replay_outputs

    try:
        res = _replay(tel, l=l, n=n, alpha=alpha, lag=lag, start=start, eval_frames=eval_frames,
                      target=target, baselines=tuple(baselines), gain=gain, leak=leak,
                      gain_scan=gain_scan, map_every=map_every, progress=progress, focal=cfg,
                      ci_draws=ci_draws, ci_seed=ci_seed, score=score, rolling=rolling,
                      on_fit=start_check if run_check else None)
        res.metric = metric
        if tel.warnings:  # what from_array assumed comes first
            res.warnings[:0] = [w for w in tel.warnings if w not in res.warnings]
        # The recording and the figures do not show the check: written while it runs.
        write_replay_outputs(res, rrd=rrd, figures=figures, force=force)
        if check is not None:
            res.closed_loop = check.wait(progress)
    finally:
        if check is not None:
            check.release()
    if focal_skipped:
        res.warnings.append(focal_skipped)
    return res


def _handover(tel: Telemetry, model: Any, frames: Any, train: tuple[int, int], target: str
              ) -> dict[str, Any]:
    """What the closed-loop check can reuse from a replay of a bench log: the filter just
    trained and the POL latency it was trained at, when that filter is one the loop can run
    (state target, actuator-space ``/pol/commands``); else nothing (the check trains its own).
    ``frames``: the frame number of every position; ``train``: the training positions."""
    latency = tel.metadata.get("pol", {}).get("latency_frames", "")
    if (tel.channel != "/pol/commands" or tel.space != "actuator" or target != "state"
            or model is None or not latency):
        return {}
    try:
        return {"model": model, "latency": float(latency),
                "trained_on": (int(frames[train[0]]), int(frames[train[1] - 1]) + 1)}
    except ValueError:
        return {}


class _Reported:
    """A progress reporter that only records (the check's, while it runs on its own thread;
    the caller's bar shows it once the replay's own bars are done)."""

    def __init__(self) -> None:
        self.total: int | None = None
        self.label, self.unit, self.done = "", "frames", 0

    def start(self, total: int, label: str = "", unit: str = "frames") -> None:
        self.total, self.label, self.unit, self.done = int(total), label, unit, 0

    def update(self, k: int) -> None:
        self.done += int(k)

    def close(self) -> None:
        pass


class _Background:
    """``fn(progress)`` on a daemon thread, the process's BLAS on one thread meanwhile.

    The check's per-frame loop runs on one BLAS thread (waking a second one every frame made
    it 5-10x slower) and the focal plane's blocks run one per thread, both under
    ``threadpool_limits``, which is process-wide: with the two on different threads, one
    leaving its limit would hand the other two BLAS threads. One limit held around both
    (every inner one then restores 1) gives each core one job. Daemon: an interrupted
    ``tt replay`` does not wait for it.
    """

    def __init__(self, fn: Any) -> None:
        import threading

        from threadpoolctl import threadpool_limits

        self._limits = threadpool_limits(limits=1, user_api="blas")
        self._seen = _Reported()
        self._result: Any = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(fn,), daemon=True,
                                        name="tt-closed-loop-check")
        self._thread.start()

    def _run(self, fn: Any) -> None:
        try:
            self._result = fn(self._seen)
        except BaseException as exc:  # re-raised on the caller's thread by wait()
            self._error = exc

    def wait(self, progress: Any) -> Any:
        """The result (or the job's exception), showing its progress on ``progress``."""
        from telemetry_tools.progress import track

        t = self._thread
        while t.is_alive() and self._seen.total is None:
            t.join(0.05)
        if t.is_alive():
            seen = self._seen
            with track(progress, seen.total or 0, seen.label, seen.unit) as bar:
                shown = 0
                while True:
                    alive = t.is_alive()
                    done = seen.done
                    if done > shown:
                        bar.update(done - shown)
                        shown = done
                    if not alive:
                        break
                    t.join(0.1)
        if self._error is not None:
            raise self._error
        return self._result

    def release(self) -> None:
        """Give the process its BLAS threads back."""
        self._limits.restore_original_limits()
