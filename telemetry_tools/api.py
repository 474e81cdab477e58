"""The Python API: keyword-only functions that notebooks and the command line both call.

Typical use::

    import telemetry_tools as tt

    tel = tt.load("telemetry.mcap")                # or tt.Telemetry.from_array(frames, ...)
    res = tt.replay(tel, l=60_000, n=5)            # EOF against the baselines
    res.summary()                                  # median / mean / p90 per controller
    g = tt.grid(tel, l=[10_000, 30_000, 60_000], n=range(1, 6))
    g.to_pandas(); g.plot()
    a = tt.anneal(g, steps=100, seed=0)            # on a finished grid, or on telemetry

Every function checks its arguments and raises :class:`~telemetry_tools.errors.TTError` (a
``ValueError``) whose message names the Python argument (``exc.params`` lists them); the
command line renders those names as its flags. Nothing here writes a file unless asked
(``rrd=``, ``out=``, :func:`ingest`); heavy libraries are imported inside the functions, so
``import telemetry_tools`` stays light.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from telemetry_tools.errors import TTError

if TYPE_CHECKING:  # pragma: no cover
    from telemetry_tools.playback.engine import ReplayResult
    from telemetry_tools.playback.telemetry import Telemetry
    from telemetry_tools.search.anneal import AnnealResult
    from telemetry_tools.search.grid import GridResult

PathLike = str | os.PathLike

DEFAULT_L = "5000:60000:12"
DEFAULT_N = "1:10"


def load(path: PathLike, *, channel: str | None = None, space: str = "actuator",
         stop: int | None = None, truth: bool = False, progress: Any = None) -> Telemetry:
    """Read one stream of an MCAP log into memory for replay and search.

    Parameters
    ----------
    path : a log written by :func:`ingest` (or ``tt ingest``).
    channel : the stream (default ``/wfs/phase``, else ``/pol/commands``).
    space : ``"actuator"`` or ``"modal"`` for DM vectors (both scored in nm on the pupil).
    stop : read only the first ``stop`` frames.
    truth : also read what was there (``/truth/phase`` of a noisy simulated log,
        ``/truth/dm_projection`` of a bench log) into ``.truth``, for ``score="truth"``.
    progress : None (silent), a callable ``f(k)`` of frames done, or a Reporter (e.g.
        :class:`telemetry_tools.progress.Bar`, a tqdm bar on stderr).

    Returns
    -------
    Telemetry
        ``.X`` (frames × valid points, float32), ``.frames``, ``.mask``, ``.rate``, ``.units``,
        ``.lag`` (the log's), ``.metadata``.
    """
    from telemetry_tools.log.reader import LogReader
    from telemetry_tools.playback.telemetry import load as _load

    _check_log(path)
    reader = LogReader(path)
    if truth:  # fail before reading the frames
        from telemetry_tools.playback.telemetry import default_channel, require_truth_channel

        require_truth_channel(reader, channel or default_channel(reader))
    tel = _load(reader, channel, stop=stop, progress=progress, space=space)
    if truth:
        from telemetry_tools.playback.telemetry import load_truth

        load_truth(reader, tel, progress=progress)
    return tel


def _check_score(score: str) -> None:
    if score not in ("measured", "truth"):
        raise TTError(f"score must be measured or truth (got {score!r})", params=("score",))


def _check_log(path: PathLike) -> None:
    if not Path(path).exists():
        raise TTError(f"log {path} does not exist; create one with tt ingest or give a path")


def _telemetry(obj: Any, channel: str | None, space: str, progress: Any,
               truth: bool = False) -> Telemetry:
    from telemetry_tools.playback.telemetry import Telemetry

    if isinstance(obj, Telemetry):
        return obj
    if isinstance(obj, (str, os.PathLike)):
        return load(obj, channel=channel, space=space, truth=truth, progress=progress)
    raise TTError(f"telemetry must be a Telemetry (tt.load, tt.Telemetry.from_array) or a log "
                  f"path, got {type(obj).__name__}", params=("telemetry",))


def _load_for_replay(path: PathLike, channel: str | None, space: str, progress: Any,
                     l: int, n: int, lag: int | None, start: int | None,  # noqa: E741
                     eval_frames: int | None, truth: bool = False) -> Telemetry:
    """Read only the leading frames a replay uses: positions ``[0, start + l + eval + lag)``.

    Why a prefix and not the window alone: the integrator baseline runs its loop from the
    first frame (a flat mirror at position 0), so its residuals depend on every earlier frame;
    a prefix keeps every number bit-equal to a full read. With ``eval_frames`` None the
    evaluation takes all that remain, and everything is read.
    """
    from telemetry_tools.log.reader import LogReader
    from telemetry_tools.playback.split import split
    from telemetry_tools.playback.telemetry import default_channel, log_lag
    from telemetry_tools.playback.telemetry import load as _load

    _check_log(path)
    reader = LogReader(path)
    stop = None
    ch = channel or default_channel(reader)
    if eval_frames is not None and ch in reader.channels:
        count = int(reader.channels[ch].count)
        lag_ = log_lag(reader.metadata) if lag is None else int(lag)
        try:
            sp = split(count, l, n, lag_, start, eval_frames)
        except TTError:
            sp = None  # the replay raises the same error on the frames read in full
        if sp is not None:
            stop = sp.eval_t[1] + lag_
    if truth:  # fail before reading the frames
        from telemetry_tools.playback.telemetry import require_truth_channel

        require_truth_channel(reader, ch)
    tel = _load(reader, channel, stop=stop, progress=progress, space=space)
    if truth:
        from telemetry_tools.playback.telemetry import load_truth

        load_truth(reader, tel, progress=progress)
    return tel


def _lag(tel: Telemetry, lag: int | None) -> int:
    if lag is not None:
        return int(lag)
    if tel.lag is None:  # unreadable lag_frames metadata: say so
        from telemetry_tools.playback.telemetry import log_lag

        return log_lag(tel.metadata)
    return int(tel.lag)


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
    res = _replay(tel, l=l, n=n, alpha=alpha, lag=lag, start=start, eval_frames=eval_frames,
                  target=target, baselines=tuple(baselines), gain=gain, leak=leak,
                  gain_scan=gain_scan, map_every=map_every, progress=progress, focal=cfg,
                  ci_draws=ci_draws, ci_seed=ci_seed, score=score, rolling=rolling)
    res.metric = metric
    if tel.warnings:  # what from_array assumed comes first
        res.warnings[:0] = [w for w in tel.warnings if w not in res.warnings]
    if bench_log and closed_loop != "off":
        from telemetry_tools.experiments.closed_loop import closed_loop_check_for_log

        res.closed_loop = closed_loop_check_for_log(
            tel.metadata, l=l, n=n, alpha=float(res.eof_info["alpha_abs"]), lag=lag,
            eval_frames=closed_loop_eval, progress=progress, **_handover(tel, res, target))
    from telemetry_tools.sinks.outputs import write_replay_outputs

    write_replay_outputs(res, rrd=rrd, figures=figures, force=force)
    if focal_skipped:
        res.warnings.append(focal_skipped)
    return res


def _handover(tel: Telemetry, res: Any, target: str) -> dict[str, Any]:
    """What the closed-loop check can reuse from a replay of a bench log: the filter just
    trained and the POL latency it was trained at, when that filter is one the loop can run
    (state target, actuator-space ``/pol/commands``); else nothing (the check trains its own)."""
    latency = tel.metadata.get("pol", {}).get("latency_frames", "")
    if (tel.channel != "/pol/commands" or tel.space != "actuator" or target != "state"
            or res.model is None or not latency):
        return {}
    try:
        return {"model": res.model, "latency": float(latency),
                "trained_on": res.frame_range(res.split.train_frames)}
    except ValueError:
        return {}


def focal_config(*, wavelength_nm: float = 1650.0, pad: float = 4.0,
                 dark_zone: str | tuple[float, float] | None = None) -> Any:
    """The :class:`~telemetry_tools.playback.focal.FocalConfig` of the focal-plane metrics."""
    from telemetry_tools.optics.focal import parse_dark_zone
    from telemetry_tools.playback.focal import FocalConfig

    dz = dark_zone
    if isinstance(dz, str):
        dz = parse_dark_zone(dz) if dz else None
    if not (isinstance(wavelength_nm, (int, float)) and wavelength_nm > 0):
        raise TTError(f"wavelength_nm must be a positive number of nm, got {wavelength_nm}",
                      params=("wavelength_nm",))
    return FocalConfig(wavelength_nm=float(wavelength_nm), pad=float(pad), dark_zone=dz)


def _axis(values: Any, name: str, integer: bool = True, minimum: float = 1,
          linear: bool = False) -> tuple:
    """An axis from a range string (``"5000:60000:12"``), a number or a sequence."""
    from telemetry_tools.search.grid import parse_range

    if isinstance(values, str):
        return parse_range(values, integer, name, minimum=minimum, linear=linear)
    if isinstance(values, (int, float)):
        values = [values]
    try:
        items = list(values)
    except TypeError:
        raise TTError(f"{name} must be a range string, a number or a sequence of numbers "
                      f"(got {type(values).__name__})", params=(name,)) from None
    text = ",".join(repr(int(v)) if integer and float(v) == int(v) else repr(float(v))
                    for v in items)
    return parse_range(text, integer, name, minimum=minimum,  # one set of rules for both
                       linear=linear)


def rolling_axes(retrain_every: Any, blend: Any) -> tuple[tuple, tuple]:
    """The ``every`` and ``blend`` axes of a rolling EOF search (``((), ())``: static EOF)."""
    if retrain_every is None:
        if blend is not None:
            raise TTError("blend is an axis of a rolling EOF search: give retrain_every too",
                          params=("blend", "retrain_every"))
        return (), ()
    ks = _axis(retrain_every, "retrain_every")
    bs = (0.0,) if blend is None else _axis(blend, "blend", integer=False, minimum=0.0,
                                            linear=True)
    if bs[-1] > 1.0:
        raise TTError(f"blend goes above 1 ({bs[-1]:g}); every value must lie in [0, 1]",
                      params=("blend",))
    return ks, bs


def grid_alpha(alpha: Any, units: str = "nm") -> tuple[float, ...]:
    """The alpha axis of a grid (default replay's 1 rad² at 500 nm in nm²); absolute only."""
    from telemetry_tools.playback.telemetry import default_alpha

    if alpha is None:
        a = default_alpha(units)
        if isinstance(a, str):
            raise TTError(f"the data are in {units}, not nm: give alpha in {units}² "
                          "(a grid shares one Cholesky factor per alpha, so alpha is absolute)",
                          params=("alpha",))
        return (float(a),)
    if isinstance(alpha, str) and "rel" in alpha:
        raise TTError("the grid takes absolute alpha values (data units squared, e.g. 6333 "
                      "nm²): a relative alpha differs between n and would need one "
                      "factorisation per cell")
    return _axis(alpha, "alpha", integer=False, minimum=0.0)


def scorer(telemetry: Telemetry | PathLike, *, l: Any = DEFAULT_L,  # noqa: E741
           n: Any = DEFAULT_N, alpha: Any = None, lag: int | None = None,
           eval_frames: int | None = None, start: int | None = None,
           channel: str | None = None, space: str = "actuator", keep_series: bool = True,
           metric: str = "rms", focal: Any = None, score: str = "measured",
           retrain_every: Any = None, blend: Any = None, progress: Any = None) -> Any:
    """The :class:`~telemetry_tools.search.scorers.EOFScorer` that :func:`grid` and
    :func:`anneal` use: every cell scored as :func:`replay` scores it with ``start = n_max-1``
    (``score="truth"``: against what was there, as ``replay(score="truth")``). With
    ``retrain_every`` (and ``blend``) axes it is a
    :class:`~telemetry_tools.search.scorers.RollingScorer`: every cell a rolling EOF.

    A log path is read only as far as the largest cell needs (its split is checked on the
    frame count first). ``metric`` ``strehl`` / ``contrast`` scores each frame in the focal
    plane (``focal``: a :func:`focal_config`).
    """
    from telemetry_tools.playback.split import contiguous_runs, grid_split
    from telemetry_tools.playback.telemetry import Telemetry
    from telemetry_tools.search.scorers import EOFScorer
    from telemetry_tools.search.space import SearchSpace

    _check_score(score)
    ls, ns = _axis(l, "l"), _axis(n, "n")
    ks, bs = rolling_axes(retrain_every, blend)
    if ks and metric != "rms":
        raise TTError(f"a rolling EOF search scores the RMS only; drop metric {metric} or "
                      "retrain_every", params=("metric", "retrain_every"))
    if isinstance(telemetry, Telemetry):
        tel = telemetry
        lag = _lag(tel, lag)
        sspace = SearchSpace(ls, ns, grid_alpha(alpha, tel.units), ks, bs)
        sp = grid_split(len(tel.X), sspace, lag, eval_frames, start)
        where = "telemetry"
    elif isinstance(telemetry, (str, os.PathLike)):
        from telemetry_tools.log.reader import LogReader
        from telemetry_tools.playback.telemetry import default_channel, log_lag
        from telemetry_tools.playback.telemetry import load as _load

        _check_log(telemetry)
        reader = LogReader(telemetry)
        meta = reader.metadata.get("telemetry_tools", {})
        lag = log_lag(reader.metadata) if lag is None else lag
        ch = channel or default_channel(reader)
        if ch not in reader.channels:
            raise TTError(f"channel {ch} is not in {telemetry} "
                          f"(channels: {', '.join(sorted(reader.channels))})",
                          params=("channel",))
        units = reader.channels[ch].units or meta.get("units") or "nm"  # as load() does
        sspace = SearchSpace(ls, ns, grid_alpha(alpha, units), ks, bs)
        # Check the fit on the frame count before reading any frame.
        sp = grid_split(int(reader.channels[ch].count), sspace, lag, eval_frames, start)
        if score == "truth":  # fail before reading the frames
            from telemetry_tools.playback.telemetry import require_truth_channel

            require_truth_channel(reader, ch)
        tel = _load(reader, ch, stop=sp.last_frame(max(sspace.l)), progress=progress, space=space)
        if score == "truth":
            from telemetry_tools.playback.telemetry import load_truth

            load_truth(reader, tel, progress=progress)
        where = "log"
    else:
        raise TTError(f"telemetry must be a Telemetry, a log path or a grid result, got "
                      f"{type(telemetry).__name__}", params=("telemetry",))
    first = sp.start - max(sspace.n) + 1
    runs = contiguous_runs(tel.frames[first:sp.last_frame(max(sspace.l))])
    if len(runs) > 1:
        raise TTError(f"the {where} has {len(runs) - 1} gap(s) inside the grid's frames; search "
                      "a gap-free stretch (see tt info) or record the log again")
    targets = None
    if score == "truth":
        if tel.truth is None:
            raise TTError(f"score truth needs what was there: {tel.path} was loaded without a "
                          "truth channel (tt.load(..., truth=True), Telemetry.from_array(..., "
                          "truth=...))", params=("score",))
        targets = tel.truth
    info = {"log": str(telemetry) if where == "log" else tel.path, "channel": tel.channel,
            "units": tel.units, "rate_hz": tel.rate, "space": tel.space, "score": score}
    if score == "truth":
        info["truth_channel"] = tel.truth_channel
    rms_fn = tel.rms_fn
    if metric != "rms":
        # Each frame scored by its focal-plane metric (lower is better); the mean over the
        # evaluation frames is the long-exposure value tt replay reports.
        from telemetry_tools.playback.focal import frame_metric

        rms_fn, minfo = frame_metric(tel, metric, focal or focal_config())
        info.update(minfo)
    if ks:
        from telemetry_tools.search.scorers import RollingScorer as EOFScorer  # noqa: N814
    sc = EOFScorer(tel.X, sspace, lag=lag, eval_frames=sp.eval, start=sp.start,
                   keep_series=keep_series, progress=progress, info=info, rms_fn=rms_fn,
                   targets=targets)
    sc.telemetry_warnings = list(tel.warnings)
    return sc


def grid(telemetry: Telemetry | PathLike, *, l: Any = DEFAULT_L,  # noqa: E741
         n: Any = DEFAULT_N, alpha: Any = None, lag: int | None = None,
         eval_frames: int | None = None, start: int | None = None, channel: str | None = None,
         space: str = "actuator", metric: str = "rms", wavelength_nm: float = 1650.0,
         pad: float = 4.0, dark_zone: str | tuple[float, float] | None = None,
         score: str = "measured", retrain_every: Any = None, blend: Any = None,
         out: PathLike | None = None, png: PathLike | None = None, rrd: PathLike | None = None,
         series: bool = True, force: bool = False, progress: Any = None,
         ci_draws: int = 1000, ci_seed: int = 0) -> GridResult:
    """Score every cell of an ``l × n (× alpha)`` grid in one streaming pass.

    Parameters
    ----------
    telemetry : a :class:`Telemetry` or a log path.
    l, n, alpha : sequences of values or range strings (``"5000:60000:12"``, ``"1:10"``,
        ``"a,b,c"``); alpha absolute (data units squared), default 1 rad² at 500 nm.
    lag, eval_frames, start : as :func:`replay`; one split shared by every cell.
    metric : ``rms`` (default), or ``strehl`` / ``contrast`` per frame in the focal plane
        (then a :class:`~telemetry_tools.playback.focal.MetricGrid` is returned).
    score : ``"measured"`` or ``"truth"`` (as :func:`replay`; recorded in the params).
    retrain_every, blend : axes of rolling EOF filters (``"500,1000,2000"``, ``"0:1:3"``, evenly
        spaced): every cell is then a rolling EOF retrained every ``K`` frames on its latest
        ``l`` histories, blended by ``b`` (columns ``every``, ``blend``; the heat map is the
        optimum's ``K``, ``b``).
    out : prefix of ``PREFIX.csv``, ``.parquet``, ``.png``, ``.rrd`` to write (None: nothing);
        ``png`` / ``rrd`` replace one path (``""`` for none); ``series`` keeps the per-frame RMS
        of every cell in the recording.
    ci_draws, ci_seed : block-bootstrap resamples (0: none) for a 95 % interval on every
        cell's median and the cells indistinguishable from the optimum (columns
        ``median_lo_nm … indistinguishable``; ``params["bootstrap"]`` says how).

    Returns
    -------
    GridResult
        ``.to_pandas()``, ``.plot(ax=None)``, ``.optimum``, ``.array(column)``, ``.to_dict()``
        (what ``tt grid --json`` prints).
    """
    from telemetry_tools.search.grid import run_grid
    from telemetry_tools.sinks import outputs as sink

    if metric not in ("rms", "strehl", "contrast"):
        raise TTError(f"metric must be rms, strehl or contrast (got {metric!r})",
                      params=("metric",))
    _check_score(score)
    l, n = _axis(l, "l"), _axis(n, "n")  # noqa: E741  (cheap checks before the outputs')
    rolling_axes(retrain_every, blend)
    if retrain_every is not None and metric != "rms":
        raise TTError(f"a rolling EOF search scores the RMS only; drop metric {metric} or "
                      "retrain_every", params=("metric", "retrain_every"))
    if alpha is not None:
        alpha = grid_alpha(alpha)
    outs: dict[str, Path] = {}
    if out is not None:
        outs = sink.output_paths(out, sink.GRID_OUTPUTS, force, {"png": png, "rrd": rrd})
    if metric != "rms":
        from telemetry_tools.playback.focal import metric_grid

        cfg = focal_config(wavelength_nm=wavelength_nm, pad=pad, dark_zone=dark_zone)
        sc = scorer(telemetry, l=l, n=n, alpha=alpha, lag=lag, eval_frames=eval_frames,
                    start=start, channel=channel, space=space, keep_series=False,
                    metric=metric, focal=cfg, score=score, progress=progress)
        mg = metric_grid(run_grid(sc), sc, metric)
        _add_warnings(mg.params, sc)
        if outs:
            sink.write_metric_grid_outputs(mg, outs, force)
        return mg
    from telemetry_tools.control.bootstrap import check_draws

    check_draws(ci_draws)
    # The intervals need every cell's per-frame series (E float64 per cell: 80 kB at 10 000
    # frames); ``series`` only decides whether the recording shows them.
    sc = scorer(telemetry, l=l, n=n, alpha=alpha, lag=lag, eval_frames=eval_frames,
                start=start, channel=channel, space=space,
                keep_series=bool(ci_draws) or (series and "rrd" in outs), score=score,
                retrain_every=retrain_every, blend=blend, progress=progress)
    result = run_grid(sc, ci_draws=ci_draws, ci_seed=ci_seed)
    _add_warnings(result.params, sc)
    if outs:
        sink.write_grid_outputs(result, outs, force, series=series)
    return result


def _add_warnings(params: dict[str, Any], sc: Any) -> None:
    extra = getattr(sc, "telemetry_warnings", [])
    if extra:
        params["warnings"] = [*extra, *params.get("warnings", [])]


def _start_cell(value: Any, space: Any) -> Any:
    from telemetry_tools.search.space import Cell

    parts = [t.strip() for t in value.split(",")] if isinstance(value, str) else list(value)
    try:
        if len(parts) == 2:
            cell = Cell(int(parts[0]), int(parts[1]), space.alpha[0])
        elif len(parts) == 3:
            cell = Cell(int(parts[0]), int(parts[1]), float(parts[2]))
        elif len(parts) == 5:  # a rolling search: L,N,ALPHA,K,B
            cell = Cell(int(parts[0]), int(parts[1]), float(parts[2]), int(parts[3]),
                        float(parts[4]))
        else:
            raise ValueError
    except (ValueError, TypeError):
        raise TTError(f"start_cell {value!r} is not L,N or L,N,ALPHA (e.g. 30000,4)",
                      params=("start_cell",)) from None
    space.index_of(cell)
    return cell


def search_scorer(source: Any, *, l: Any = None, n: Any = None, alpha: Any = None,  # noqa: E741
                  lag: int | None = None, eval_frames: int | None = None,
                  start: int | None = None, channel: str | None = None,
                  space: str = "actuator", metric: str = "rms", wavelength_nm: float = 1650.0,
                  pad: float = 4.0, dark_zone: str | tuple[float, float] | None = None,
                  score: str = "measured", retrain_every: Any = None, blend: Any = None,
                  progress: Any = None) -> tuple[Any, bool, str | None]:
    """The scorer a search walks, whether it knows the whole grid, and the grid table's name.

    ``source``: a :class:`~telemetry_tools.search.grid.GridResult` or a grid table path
    (``.csv`` / ``.parquet``: every cell a lookup), else telemetry or a log (cells built).
    ``metric`` ``strehl`` / ``contrast``: the score is log10 of the focal-plane metric (see
    :mod:`~telemetry_tools.search.objectives`; a table must come from ``grid(metric=...)``).
    """
    from telemetry_tools.search.grid import GridResult
    from telemetry_tools.search.objectives import metric_scorer, objective

    objective(metric)  # an unknown metric fails before any work
    _check_score(score)

    table = None
    if isinstance(source, GridResult):
        table = (source.frame, source.params)
    elif isinstance(source, (str, os.PathLike)) and str(source).lower().endswith(
            (".csv", ".parquet", ".pq")):
        from telemetry_tools.sinks.tables import read_table

        table = read_table(source)
    if table is not None:
        if any(v is not None for v in (l, n, alpha, retrain_every, blend)):
            raise TTError("a grid gives the l, n and alpha (and every, blend) axes; drop l / n / "
                          "alpha / retrain_every / blend (or search the log instead)",
                          params=("l", "n", "alpha", "retrain_every", "blend"))
        scored = table[1].get("score", "measured")
        if score != "measured" and scored != score:
            raise TTError(f"the grid was scored against the {scored} frames; score {score} "
                          "needs a grid computed with it (tt grid --score truth), or search "
                          "the log", params=("score",))
        name = "<GridResult>" if isinstance(source, GridResult) else str(source)
        return metric_scorer(None, metric, (table[0], {"grid_params": table[1]})), True, name
    focal = None if metric == "rms" else focal_config(wavelength_nm=wavelength_nm, pad=pad,
                                                      dark_zone=dark_zone)
    # Only an absent axis takes the default: an empty l "" is an error, as in grid().
    sc = scorer(source, l=DEFAULT_L if l is None else l, n=DEFAULT_N if n is None else n,
                alpha=alpha, lag=lag, eval_frames=eval_frames, start=start, channel=channel,
                space=space, keep_series=metric == "rms", metric=metric, focal=focal,
                score=score, retrain_every=retrain_every, blend=blend,
                progress=progress)  # the series: the best cell's confidence interval
    return metric_scorer(sc, metric), False, None


def anneal(source: Any, *, l: Any = None, n: Any = None, alpha: Any = None,  # noqa: E741
           steps: int = 400, temp: float | None = None, step_size: int = 5, seed: int = 0,
           runs: int = 1, start_cell: Any = None, tol: float | None = None,
           lag: int | None = None, eval_frames: int | None = None, start: int | None = None,
           channel: str | None = None, space: str = "actuator", metric: str = "rms",
           wavelength_nm: float = 1650.0, pad: float = 4.0,
           dark_zone: str | tuple[float, float] | None = None, score: str = "measured",
           retrain_every: Any = None, blend: Any = None, out: PathLike | None = None,
           png: PathLike | None = None, rrd: PathLike | None = None, force: bool = False,
           progress: Any = None, ci_draws: int = 1000, ci_seed: int = 0) -> AnnealResult:
    """Simulated annealing over the grid (the paper's Appendix A).

    Parameters
    ----------
    source : telemetry or a log path (cells built on demand, each once), a finished
        :class:`~telemetry_tools.search.grid.GridResult`, or the path of a grid table
        (CSV / Parquet from ``tt grid``) given as ``grid=...``-style ``Path`` ending in
        ``.csv`` / ``.parquet`` (cells looked up).
    l, n, alpha : the axes (default ``5000:60000:12`` × ``1:10`` × replay's alpha); a grid
        source gives its own.
    steps, temp, step_size : the walk; run ``r`` of ``runs`` uses seed ``seed + r``; ``temp``
        in the score's units (default 119 nm for rms, 1 decade for strehl / contrast).
    start_cell : ``(l, n[, alpha])`` or ``"L,N[,ALPHA]"`` (default a random cell per run).
    tol : tolerance of the convergence statistics in the score's units (default 0.1 nm for
        rms, 0.01 decade for strehl / contrast).
    metric : ``rms`` (median residual RMS), or ``strehl`` / ``contrast``: the walk minimises
        log10(1 - Strehl) / log10(contrast), each cell scored as ``grid(metric=...)`` does
        (``wavelength_nm``, ``pad``, ``dark_zone`` as there).
    score : ``"measured"`` or ``"truth"`` (as :func:`replay`).
    retrain_every, blend : rolling EOF axes, as :func:`grid` (the walk moves along them too).
    out : prefix of the walk / convergence tables, PNGs and recording (None: nothing).
    ci_draws, ci_seed : the best cell's 95 % confidence interval (median RMS walks on a log;
        the same resamples as that cell's in ``grid``), 0 for none.
    """
    from telemetry_tools.control.bootstrap import check_draws
    from telemetry_tools.search.anneal import AnnealResult, anneal_runs, check_anneal_params

    check_draws(ci_draws)
    from telemetry_tools.search.objectives import objective, objective_defaults
    from telemetry_tools.search.scorers import CachingScorer
    from telemetry_tools.sinks import outputs as sink

    temp, tol = objective_defaults(metric, temp, tol)
    check_anneal_params(steps=steps, temp=temp, step_size=step_size, runs=runs, seed=seed)
    if not (math.isfinite(tol) and tol >= 0):
        raise TTError(f"tol must be >= 0 {objective(metric).units} (got {tol})",
                      params=("tol",))
    outs: dict[str, Path] = {}
    if out is not None:
        outs = sink.output_paths(out, sink.anneal_output_names(runs), force,
                                 {"png": png, "rrd": rrd})
        if "png" not in outs:  # png '' turns every PNG off
            outs.pop("best_png", None)
            outs.pop("convergence_png", None)
    inner, known, grid_table = search_scorer(
        source, l=l, n=n, alpha=alpha, lag=lag, eval_frames=eval_frames, start=start,
        channel=channel, space=space, metric=metric, wavelength_nm=wavelength_nm, pad=pad,
        dark_zone=dark_zone, score=score, retrain_every=retrain_every, blend=blend,
        progress=progress)
    sspace = inner.space
    cell = _start_cell(start_cell, sspace) if start_cell is not None else None
    cache = CachingScorer(inner)
    multi = anneal_runs(cache, runs=runs, steps=steps, temp=temp, step_size=step_size,
                        seed=seed, start=cell, progress=progress)
    sc_text = start_cell if isinstance(start_cell, str) or start_cell is None else \
        ",".join(str(v) for v in start_cell)
    params = {**inner.describe(), "steps": steps, "temp": temp, "step_size": step_size,
              "seed": seed, "runs": runs, "start_cell": sc_text or "random",
              "space": sspace.as_dict(), "grid_table": grid_table}
    conv = multi.convergence(tol=tol) if runs > 1 else None
    res = AnnealResult(multi, cache, params, tol, conv, known=known)
    res.set_best_interval(ci_draws, ci_seed)
    if outs:
        sink.write_anneal_outputs(res, outs, force)
    return res


def ingest(source: PathLike | None = None, out: PathLike = "telemetry.mcap", *,
           force: bool = False, compression: str = "zstd", rate: float | None = None,
           units: str | None = None, wavelength_nm: float | None = None,
           mask: PathLike | None = None, topic: str | None = None,
           progress: Any = None, note: Any = None) -> dict[str, Any]:
    """Turn a source into an MCAP log: a scenario TOML (frozen flow or bench), an ESO AOT FITS
    file or an array file (``rate``, ``units``, ``wavelength_nm``, ``mask``, ``topic`` for
    arrays only). ``source=None`` simulates the shipped default scenario. Returns the report
    ``tt ingest --json`` prints (output, bytes, frames per channel, source, rate). Never
    overwrites ``out`` unless ``force``; the log appears only when complete. ``note``: a
    callable ``f(line)`` for what an importer assumed (AOT files)."""
    from telemetry_tools.importers.dispatch import ingest_source

    return ingest_source(source, out, force=force, compression=compression, rate=rate,
                         units=units, wavelength_nm=wavelength_nm, mask=mask, topic=topic,
                         progress=progress, note=note)
