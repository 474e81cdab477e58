"""What a replay reads: frames, mask, rate, units and the per-frame metric, from a log."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.progress import ProgressArg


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
    lag: int | None = 2
    """Frames between measurement and correction: the log's ``lag_frames`` (or the argument of
    :meth:`from_array`); replay and search use it unless given another."""
    warnings: list[str] = field(default_factory=list)
    """What was assumed because the input did not say (e.g. no mask: every pixel)."""
    truth: np.ndarray | None = None
    """``(T, m)`` what was there at each frame of ``X`` (a noisy log's ``/truth/phase``, a bench
    log's ``/truth/dm_projection``), prepared as ``X`` is; None unless read (:func:`load_truth`,
    ``from_array(truth=...)``). Scoring against it: ``replay(score="truth")``."""
    truth_channel: str | None = None

    @classmethod
    def from_array(cls, frames: Any, *, mask: Any = None, rate: float | None = None,
                   units: str = "nm", lag: int = 2, influence_functions: Any = None,
                   pupil_mask: Any = None, space: str = "actuator",
                   channel: str | None = None, frame_numbers: Any = None,
                   wavelength_nm: float | None = None, truth: Any = None) -> Telemetry:
        """Telemetry from an in-memory array, scored exactly as a log holding the same data.

        Parameters
        ----------
        frames : ``(T, ny, nx)`` pupil maps (with ``mask``) or ``(T, m)`` vectors.
        mask : ``(ny, nx)`` bool pupil of the maps (default: every pixel, stated in
            ``warnings``).
        rate : frame rate in Hz (default 1000, stated in ``warnings``).
        units : ``nm``, ``um``, ``m``, ``rad@1650nm`` (converted to nm), or a label such as
            ``V`` or ``counts`` (kept, every score is then in those units).
        lag : frames between measurement and correction.
        influence_functions : ``(m, ny, nx)`` (or ``(m, p)``) DM influence functions in nm per
            command unit: vectors are then DM commands, scored in nm on the pupil (``pupil_mask``,
            default the support of the influence functions), as a bench log's ``/pol/commands``.
        space : ``"actuator"`` or ``"modal"`` for DM vectors, as :func:`load`.
        frame_numbers : ``(T,)`` frame numbers (gaps are dropped frames); default ``0 … T-1``.
        truth : what was there, the same shape and units as ``frames`` (e.g. the noise-free
            frames of a noisy measurement), prepared the same way; scored against with
            ``replay(score="truth")``.
        """
        from telemetry_tools.quantities import check_rate_hz, parse_units

        if space not in ("actuator", "modal"):
            raise TTError(f"space must be 'actuator' or 'modal', got {space!r}")
        notes: list[str] = []
        a = np.asarray(frames)
        if a.ndim not in (2, 3) or a.shape[0] < 1:
            raise TTError(f"frames must be (T, ny, nx) maps or (T, m) vectors, got shape "
                          f"{a.shape}")
        if not np.issubdtype(a.dtype, np.number) or np.iscomplexobj(a):
            raise TTError(f"frames must hold real numbers, got dtype {a.dtype}")
        u = parse_units(units, wavelength_nm)
        if rate is None:
            rate = 1000.0
            notes.append("no rate given: assumed 1000 Hz (pass rate=...; it sets the time "
                         "axis of PSDs and recordings, not the RMS)")
        rate = float(check_rate_hz(rate, "rate"))
        if not isinstance(lag, (int, np.integer)) or isinstance(lag, bool) or lag < 1:
            raise TTError(f"lag must be a whole number of frames >= 1 (got {lag!r})")
        T = a.shape[0]  # noqa: N806
        if frame_numbers is None:
            fr = np.arange(T, dtype=np.int64)
        else:
            fr = np.asarray(frame_numbers, dtype=np.int64)
            if fr.shape != (T,) or np.any(np.diff(fr) <= 0):
                raise TTError(f"frame_numbers must be {T} strictly increasing integers")
        times = np.round(fr * (1e9 / rate)).astype(np.int64)
        m_mask = None
        pupil: dict[str, Any] = {}
        if a.ndim == 3:
            if influence_functions is not None:
                raise TTError("influence_functions apply to (T, m) DM command vectors, not to "
                              "(T, ny, nx) maps")
            if mask is None:
                m_mask = np.ones(a.shape[1:], dtype=bool)
                notes.append(f"no mask given: every one of the {m_mask.size} pixels is a pupil "
                             "point (pass mask=... to score the pupil only)")
                src = "all points (no mask given)"
            else:
                m_mask = np.asarray(mask).astype(bool)
                if m_mask.shape != a.shape[1:]:
                    raise TTError(f"mask has shape {m_mask.shape}, the maps {a.shape[1:]}")
                if not m_mask.any():
                    raise TTError("mask selects no pixel; give a pupil with True inside")
                src = "mask argument"
            # C order as load() fills it: the BLAS sums (and so the last bits) follow the layout
            X = np.ascontiguousarray(a[:, m_mask], dtype=np.float32)  # noqa: N806
            pupil = {"source": src, "points": int(m_mask.sum()), "grid_points": int(m_mask.size)}
        else:
            if mask is not None:
                raise TTError("mask applies to (T, ny, nx) maps; vectors take "
                              "influence_functions (and pupil_mask) instead")
            X = np.array(a, dtype=np.float32, order="C")  # noqa: N806  (a copy: see above)
        if u.to_nm is not None and u.to_nm != 1.0:
            X *= np.float32(u.to_nm)  # noqa: N806
        if not np.all(np.isfinite(X)):
            raise TTError("frames hold NaN or inf values inside the pupil; mask them out "
                          "(mask=...) or fill them")
        Y = None  # noqa: N806
        if truth is not None:
            t_ = np.asarray(truth)
            if t_.shape != a.shape or not np.issubdtype(t_.dtype, np.number):
                raise TTError(f"truth must be numbers of the frames' shape {a.shape}, got "
                              f"{t_.dtype} {t_.shape}", params=("truth",))
            Y = np.ascontiguousarray(t_[:, m_mask] if a.ndim == 3 else t_,  # noqa: N806
                                     dtype=np.float32)
            if u.to_nm is not None and u.to_nm != 1.0:
                Y *= np.float32(u.to_nm)  # noqa: N806
            if not np.all(np.isfinite(Y)):
                raise TTError("truth holds NaN or inf values inside the pupil",
                              params=("truth",))
        rms_fn, kind, map_fn = None, "pupil", None
        if influence_functions is not None:
            IF = np.asarray(influence_functions)  # noqa: N806
            if IF.shape[0] != X.shape[1]:
                raise TTError(f"influence_functions have {IF.shape[0]} actuators, the vectors "
                              f"{X.shape[1]} values")
            pm, pupil = dm_pupil_from(None if pupil_mask is None
                                      else np.asarray(pupil_mask).astype(bool), IF,
                                      "pupil_mask argument", "no pupil_mask given")
            if Y is not None:
                Y = dm_scoring(Y, IF, pm, space)[0]  # noqa: N806
            X, rms_fn, map_fn = dm_scoring(X, IF, pm, space)  # noqa: N806
            kind = space
        elif space == "modal":
            raise TTError("space='modal' needs DM vectors with influence_functions")
        if rms_fn is None:
            remove_piston_rows(X)  # as load(): see there
            if Y is not None:
                remove_piston_rows(Y)
        return cls(X=X, frames=fr, times_ns=times, mask=m_mask, rate=rate, units=u.label,
                   channel=channel or ("/wfs/phase" if a.ndim == 3 else "/pol/commands"),
                   path="<array>", metadata={}, rms_fn=rms_fn, space=kind, map_fn=map_fn,
                   pupil=pupil, lag=int(lag), warnings=notes, truth=Y,
                   truth_channel=None if Y is None else "truth argument")

    def rms(self, rows: np.ndarray) -> np.ndarray:
        """Per-frame residual RMS in nm (through the influence functions for DM vectors)."""
        from telemetry_tools.control import metrics

        return metrics.rms(rows) if self.rms_fn is None else self.rms_fn(rows)

    def to_map(self, rows: np.ndarray) -> np.ndarray:
        """Put valid-point rows ``(k, m)`` back on the pupil grid ``(k, ny, nx)`` (NaN outside)."""
        return _to_map(self.mask, self.map_fn, rows)

    def map_maker(self) -> Callable[[np.ndarray], np.ndarray]:
        """:meth:`to_map` as a function that does not hold the telemetry (and its frames)."""
        import functools

        return functools.partial(_to_map, self.mask, self.map_fn)


def _to_map(mask: np.ndarray | None, map_fn: Callable[[np.ndarray], np.ndarray] | None,
            rows: np.ndarray) -> np.ndarray:
    if mask is None:
        return rows if map_fn is None else map_fn(rows)
    out = np.full((rows.shape[0], *mask.shape), np.nan, dtype=np.float32)
    out[:, mask] = rows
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
         progress: ProgressArg = None, space: str = "actuator") -> Telemetry:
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
    from telemetry_tools.progress import track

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
        # column indices, not a boolean mask: np.take of 4 060 of 5 184 columns (72 px) is ~14x
        # faster than boolean indexing (0.30 s against 4.3 s per 4 096 frames, under load)
        keep = np.flatnonzero(mask.ravel())
        m = int(keep.size)
    else:
        keep = None
        m = int(np.prod(info.shape))
    X = np.empty((total, m), dtype=np.float32)
    frames = np.empty(total, dtype=np.int64)
    times = np.empty(total, dtype=np.int64)
    pos = 0
    with track(progress, total, f"read {channel}") as bar:
        # count=: the chunks after the one holding frame `total` are never read
        for block in reader.iter_blocks(channel, count=total):
            k = min(len(block.frames), total - pos)
            data = block.data[:k]
            if keep is not None:
                np.take(data, keep, axis=1, out=X[pos:pos + k])
            else:
                X[pos:pos + k] = data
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
            pm, pupil = dm_pupil(reader, IF)
            X, rms_fn, map_fn = dm_scoring(X, IF, pm, space)  # noqa: N806
            kind = space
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
                     metadata=meta, rms_fn=rms_fn, space=kind, map_fn=map_fn, pupil=pupil,
                     lag=_recorded_lag(meta))


#: The channel that holds what was there for each replayable channel.
TRUTH_CHANNELS = {"/wfs/phase": "/truth/phase", "/pol/commands": "/truth/dm_projection"}


def truth_channel(reader: Any, channel: str) -> str | None:
    """The truth channel of ``channel`` in the log (:data:`TRUTH_CHANNELS`), or None."""
    topic = TRUTH_CHANNELS.get(channel)
    return topic if topic is not None and topic in reader.channels else None


def require_truth_channel(reader: Any, channel: str) -> str:
    """:func:`truth_channel`, or a TTError (naming ``score``) saying the log has none."""
    topic = truth_channel(reader, channel)
    if topic is None:
        want = TRUTH_CHANNELS.get(channel)
        raise TTError(f"{reader.path} has no truth channel for {channel} "
                      f"({want + ' is missing' if want else 'only ' + ' and '.join(TRUTH_CHANNELS) + ' have one'})"
                      " to score against: use score measured, or ingest a scenario with "
                      "[noise] truth = true (or a bench log)", params=("score",))
    return topic


def load_truth(reader: Any, tel: Telemetry, progress: ProgressArg = None) -> Telemetry:
    """Read the truth channel of ``tel.channel`` into ``tel.truth`` (prepared as ``tel.X``:
    the same pupil points, piston removal or DM modes) at the frames of ``tel``; returns ``tel``.

    Raises TTError (naming ``score``) when the log has none or it lacks some of the frames.
    """
    from telemetry_tools.progress import track

    topic = require_truth_channel(reader, tel.channel)
    info = reader.channels[topic]
    keep = None if tel.mask is None else tel.mask.ravel()
    width = int(np.prod(info.shape)) if keep is None else keep.size
    if int(np.prod(info.shape)) != width:
        raise TTError(f"{topic} has frames of shape {info.shape}, {tel.channel} of "
                      f"{tel.mask.shape if tel.mask is not None else width}: they cannot be "
                      "compared", params=("score",))
    Y = np.empty((len(tel.frames), int(keep.sum()) if keep is not None else width),  # noqa: N806
                 dtype=np.float32)
    seen = np.zeros(len(tel.frames), dtype=bool)
    first, last = int(tel.frames[0]), int(tel.frames[-1]) + 1
    with track(progress, len(tel.frames), f"read {topic}") as bar:
        for block in reader.iter_blocks(topic, start=first, stop=last):
            pos = np.searchsorted(tel.frames, block.frames)
            ok = (pos < len(tel.frames)) & (tel.frames[np.minimum(pos, len(tel.frames) - 1)]
                                            == block.frames)
            data = block.data[ok]
            Y[pos[ok]] = data[:, keep] if keep is not None else data
            seen[pos[ok]] = True
            bar.update(int(ok.sum()))
    if not seen.all():
        miss = int(tel.frames[np.flatnonzero(~seen)[0]])
        raise TTError(f"{topic} of {reader.path} lacks {int((~seen).sum())} of the frames of "
                      f"{tel.channel} (first: frame {miss}); it cannot score them",
                      params=("score",))
    if not np.all(np.isfinite(Y)):
        raise TTError(f"{topic} of {reader.path} holds NaN or inf values inside the pupil")
    if tel.space == "modal":
        IF = reader.array_attachment("influence_functions.npy")  # noqa: N806
        Y = dm_scoring(Y, IF, dm_pupil(reader, IF)[0], "modal")[0]  # noqa: N806
    elif tel.rms_fn is None:
        remove_piston_rows(Y)  # as X (see load)
    tel.truth, tel.truth_channel = Y, topic
    return tel


def _recorded_lag(meta: dict[str, dict[str, str]]) -> int | None:
    """The log's lag, or None when its metadata is unreadable (an explicit lag still works;
    :func:`log_lag` raises the one-line error when none is given)."""
    try:
        return log_lag(meta)
    except TTError:
        return None


def dm_scoring(X: np.ndarray, IF: np.ndarray, pm: np.ndarray, space: str  # noqa: N803
               ) -> tuple[np.ndarray, Any, Any]:
    """DM command rows ``X`` scored in nm on the pupil ``pm`` through the influence functions:
    ``(X, rms_fn, map_fn)``, ``X`` turned into modal coefficients for ``space="modal"``."""
    from telemetry_tools.optics.dm import DMMetric, MirrorSurfaces

    metric = DMMetric(IF, pm)
    if space == "modal":
        return metric.to_modes(X).astype(np.float32), _modal_rms, None
    return X, metric.rms_nm, (MirrorSurfaces(IF, pm) if IF.ndim == 3 else None)


def remove_piston_rows(X: np.ndarray, block: int = 8192) -> np.ndarray:
    """Subtract each row's mean (piston) in place, the mean taken in float64; returns ``X``."""
    for a in range(0, X.shape[0], block):
        rows = X[a:a + block]
        rows -= rows.mean(axis=1, dtype=np.float64, keepdims=True)
    return X


def dm_pupil(reader: Any, influence_functions: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
    """The pupil DM vectors are scored on, and how it was chosen.

    The log's ``pupil_mask.npy`` when it has one; otherwise the support of the influence
    functions (:func:`telemetry_tools.optics.dm.influence_support`), never the whole grid,
    whose points no actuator reaches would lower every RMS by ``sqrt(support / grid)``.
    """
    pm = (reader.array_attachment("pupil_mask.npy").astype(bool)
          if "pupil_mask.npy" in reader.attachment_names else None)
    return dm_pupil_from(pm, influence_functions)


def dm_pupil_from(pm: np.ndarray | None, influence_functions: np.ndarray,
                  given: str = "pupil_mask.npy", missing: str = "the log has no pupil_mask.npy"
                  ) -> tuple[np.ndarray, dict[str, Any]]:
    """:func:`dm_pupil` for a pupil mask ``pm`` (None: the influence functions' support)."""
    from telemetry_tools.optics.dm import SUPPORT_REL, influence_support

    grid = int(np.prod(np.asarray(influence_functions).shape[1:]))
    if pm is not None:
        return pm, {"source": given, "points": int(pm.sum()), "grid_points": grid}
    pm = influence_support(influence_functions)
    return pm, {"source": f"support of the influence functions (|IF| >= {SUPPORT_REL:g} of its "
                          f"peak; {missing})",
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
