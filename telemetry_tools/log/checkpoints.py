"""Bench emulator checkpoints in a log: the attachment format and reading them back.

``tt ingest`` of a bench stores :meth:`telemetry_tools.sim.bench.Bench.state` at every block
boundary as an ``.npz`` attachment of plain arrays (never a pickle: logs come from other
people); the closed-loop check of a replay restores the latest one before the frames it reads.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError

#: Media type of a bench checkpoint attachment: an ``.npz`` of plain arrays (never pickles).
CHECKPOINT_MEDIA_TYPE = "application/x-npz"
_CHECKPOINT_PREFIX = "bench_checkpoint_"


def checkpoint_name(frame: int) -> str:
    """Attachment name of the checkpoint taken before ``frame``."""
    return f"{_CHECKPOINT_PREFIX}{int(frame):09d}.npz"


def checkpoint_frame(name: str) -> int | None:
    """The frame of a :func:`checkpoint_name`, or None for any other attachment."""
    if not (name.startswith(_CHECKPOINT_PREFIX) and name.endswith(".npz")):
        return None
    digits = name[len(_CHECKPOINT_PREFIX):-4]
    return int(digits) if digits.isdigit() else None


def encode_checkpoint(state: dict[str, np.ndarray], *, scenario_sha256: str,
                      version: str) -> bytes:
    """:meth:`Bench.state` as ``.npz`` bytes (stored, fixed timestamps: the same state gives the
    same bytes), with the scenario hash and the writing version beside the arrays."""
    import io
    import zipfile

    arrays = dict(state)
    arrays["meta.scenario_sha256"] = np.array(str(scenario_sha256))
    arrays["meta.version"] = np.array(str(version))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as z:
        for key in sorted(arrays):
            a = np.asarray(arrays[key])
            if a.dtype.kind not in "biufU":
                raise TTError(f"checkpoint array {key} has dtype {a.dtype}: plain arrays only")
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with z.open(info, "w", force_zip64=True) as f:
                # (ascontiguousarray would turn a 0-d array into 1-d)
                np.lib.format.write_array(f, a if a.flags.c_contiguous else a.copy(),
                                          allow_pickle=False)
    return buf.getvalue()


def decode_checkpoint(data: bytes) -> tuple[dict[str, str], dict[str, np.ndarray]]:
    """``(meta, state)`` from :func:`encode_checkpoint` bytes; TTError if they are not one (no
    pickle is ever loaded)."""
    import io

    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:  # a zip or .npy that does not parse, or an object array
        raise TTError(f"not a bench checkpoint ({type(exc).__name__}: {exc})") from None
    meta = {}
    for key in ("scenario_sha256", "version"):
        a = arrays.pop(f"meta.{key}", None)
        if a is None or a.dtype.kind != "U" or a.shape != ():
            raise TTError(f"bench checkpoint without its {key}")
        meta[key] = str(a)
    bad = [k for k, a in arrays.items() if a.dtype.kind not in "biuf"]
    if bad:
        raise TTError(f"bench checkpoint arrays of unexpected type: {', '.join(bad)}")
    return meta, arrays


#: ``checkpoints(first, block) -> (frame, state)`` or ``(None, reason)``
CheckpointSource = Callable[[int, int], tuple[Any, Any]]


def log_checkpoints(path: str | os.PathLike[str], scenario_toml: str) -> CheckpointSource:
    """The bench checkpoints of the log at ``path`` (attachments written by ``tt ingest``) as a
    :data:`CheckpointSource`: the latest one at a block boundary at or before the frame asked
    for, checked against its CRC, the scenario's hash and this version; else the reason none
    is used (no checkpoints: a log from before them; another scenario or version; damage)."""
    import hashlib

    from telemetry_tools._version import __version__
    from telemetry_tools.log.reader import LogReader

    sha = hashlib.sha256(scenario_toml.encode()).hexdigest()

    def latest(first: int, block: int) -> tuple[Any, Any]:
        try:
            reader = LogReader(path)
        except (TTError, OSError) as exc:      # LogError, DamagedLog
            return None, f"cannot read the log's checkpoints ({exc})"
        with reader:
            frames = sorted(f for f in map(checkpoint_frame, reader.attachment_names)
                            if f is not None)
            if not frames:
                return None, "the log has no emulator checkpoints (ingested before they existed)"
            usable = [f for f in frames if 0 < f <= first and f % block == 0]
            if not usable:
                return None, (f"no checkpoint at a {block}-frame block boundary at or before "
                              f"frame {first} (the log has {len(frames)}, from frame {frames[0]})")
            frame = usable[-1]
            try:
                meta, state = decode_checkpoint(reader.attachment(checkpoint_name(frame)))
            except TTError as exc:   # DamagedLog (a CRC), LogError, a malformed checkpoint
                return None, f"the log's checkpoint at frame {frame} is unreadable ({exc})"
        if meta["scenario_sha256"] != sha:
            return None, (f"the log's checkpoint at frame {frame} is of another scenario "
                          f"(sha256 {meta['scenario_sha256'][:16]}…, the log's scenario "
                          f"{sha[:16]}…)")
        if meta["version"] != __version__:
            return None, (f"the log's checkpoint at frame {frame} was written by "
                          f"telemetry_tools {meta['version']}, this is {__version__}")
        return frame, state

    return latest
