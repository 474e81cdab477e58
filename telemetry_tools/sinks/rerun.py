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

from telemetry_tools.fileio import atomic_path


def recording_id(params: dict[str, Any]) -> str:
    """A stable id from the parameters that made a recording (same inputs, same id)."""
    text = json.dumps(params, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:32]


@contextlib.contextmanager
def rrd_recording(path: str | Path, app_id: str, params: dict[str, Any], force: bool = False,
                  blueprint: Any = None) -> Iterator[Any]:
    """Yield a ``rerun.RecordingStream`` saving to a temporary file renamed onto ``path``.

    Nothing appears under ``path`` unless the body completes; an existing file is kept unless
    ``force``.
    """
    import rerun as rr

    with atomic_path(path, force=force, suffix=".rrd") as tmp:
        rec = rr.RecordingStream(app_id, recording_id=recording_id(params))
        rec.save(str(tmp), default_blueprint=blueprint)
        try:
            yield rec
        finally:
            rec.flush()
            rec.disconnect()


def params_markdown(title: str, params: dict[str, Any]) -> str:
    """The run's inputs and hyper-parameters as a Markdown table for a ``TextDocument``."""
    rows = "\n".join(f"| {k} | {v} |" for k, v in params.items() if not k.startswith("_"))
    return f"# {title}\n\n| parameter | value |\n|---|---|\n{rows}\n"
