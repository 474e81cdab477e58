"""Shared rerun plumbing: a recording stream that lands in an ``.rrd`` file atomically.

Users open the result with ``rerun FILE.rrd``. Adapters that log content take an open
``rerun.RecordingStream`` so tests can use any sink.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from telemetry_tools.fileio import atomic_output


def recording_id(params: dict[str, Any]) -> str:
    """A stable id from the parameters that made a recording (same inputs, same id)."""
    text = json.dumps(params, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


@contextlib.contextmanager
def rrd_recording(path: str | Path, app_id: str, params: dict[str, Any], force: bool = False,
                  blueprint: Any = None) -> Iterator[Any]:
    """Yield a ``rerun.RecordingStream``; when the body completes its encoded bytes land in
    ``path`` through :func:`~telemetry_tools.fileio.atomic_output`.

    Nothing appears under ``path`` unless the body completes; an existing file is kept unless
    ``force``. The stream is encoded in memory and written by us rather than by rerun's file
    sink: that sink writes from a background thread and, on a full disk, only logs the error
    (a write that fails near the end leaves a truncated recording and no exception).
    """
    import rerun as rr

    with atomic_output(path, force=force) as fh:
        rec = rr.RecordingStream(app_id, recording_id=recording_id(params))
        stream = rec.binary_stream()
        data = None
        try:
            if blueprint is not None:  # what ``save(path, default_blueprint=...)`` sends
                rec.send_blueprint(blueprint, make_active=False, make_default=True)
            yield rec
            data = stream.read(flush=True)
        finally:
            if data is None:
                # Interrupted or failed: drain the stream, or rerun warns on stderr ("Dropping
                # data in BinaryStreamStorage") under tt's one-line message when it is dropped.
                with contextlib.suppress(BaseException):
                    stream.read(flush=True)
            rec.disconnect()
        fh.write(data or b"")


def params_markdown(title: str, params: dict[str, Any]) -> str:
    """The run's inputs and hyper-parameters as a Markdown table for a ``TextDocument``."""
    rows = "\n".join(f"| {k} | {v} |" for k, v in params.items() if not k.startswith("_"))
    return f"# {title}\n\n| parameter | value |\n|---|---|\n{rows}\n"


def whole_axis(timeline: str, first: int | None = None, last: int | None = None
               ) -> dict[str, Any]:
    """``TimeSeriesView`` keywords that show a whole sequence axis, not ±1 000 around the cursor.

    ``time_ranges`` makes the view query every sample; ``axis_x`` (where this rerun has it) zooms
    the x axis to ``[first, last]``.
    """
    import rerun as rr
    import rerun.blueprint as rrb

    inf = rrb.TimeRangeBoundary.infinite()
    out: dict[str, Any] = {"time_ranges": rrb.VisibleTimeRange(timeline, start=inf, end=inf)}
    if first is not None and last is not None and hasattr(rrb, "TimeAxis"):
        out["axis_x"] = rrb.TimeAxis(view_range=rr.TimeRange(
            start=rrb.TimeRangeBoundary.absolute(seq=int(first)),
            end=rrb.TimeRangeBoundary.absolute(seq=int(last))))
    return out
