"""What a replay reads: frames, mask, rate, units and the per-frame metric, from a log."""

from __future__ import annotations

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

    def rms(self, rows: np.ndarray) -> np.ndarray:
        """Per-frame residual RMS in nm (through the influence functions for DM vectors)."""
        from telemetry_tools.control import metrics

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
        keep = mask.ravel()
        m = int(keep.sum())
    else:
        keep = None
        m = int(np.prod(info.shape))
    X = np.empty((total, m), dtype=np.float32)
    frames = np.empty(total, dtype=np.int64)
    times = np.empty(total, dtype=np.int64)
    pos = 0
    with track(progress, total, f"read {channel}") as bar:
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
            from telemetry_tools.optics.dm import DMMetric, MirrorSurfaces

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
    functions (:func:`telemetry_tools.optics.dm.influence_support`), never the whole grid,
    whose points no actuator reaches would lower every RMS by ``sqrt(support / grid)``.
    """
    from telemetry_tools.optics.dm import SUPPORT_REL, influence_support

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
