"""Reading the telemetry and checking the arguments every API function shares."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from telemetry_tools.errors import TTError

if TYPE_CHECKING:  # pragma: no cover
    from telemetry_tools.playback.telemetry import Telemetry

PathLike = str | os.PathLike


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

    _check_log(path)
    return _read(LogReader(path), channel, stop=stop, space=space, truth=truth,
                 progress=progress)


def _read(reader: Any, channel: str | None, *, stop: int | None, space: str, truth: bool,
          progress: Any) -> Telemetry:
    """The frames ``[0, stop)`` of one channel of an open log, and its truth when asked."""
    from telemetry_tools.playback.telemetry import (
        default_channel,
        load_truth,
        require_truth_channel,
    )
    from telemetry_tools.playback.telemetry import load as _load

    if truth:  # fail before reading the frames
        require_truth_channel(reader, channel or default_channel(reader))
    tel = _load(reader, channel, stop=stop, progress=progress, space=space)
    if truth:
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
    return _read(reader, channel, stop=stop, space=space, truth=truth, progress=progress)


def _lag(tel: Telemetry, lag: int | None) -> int:
    if lag is not None:
        return int(lag)
    if tel.lag is None:  # unreadable lag_frames metadata: say so
        from telemetry_tools.playback.telemetry import log_lag

        return log_lag(tel.metadata)
    return int(tel.lag)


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
