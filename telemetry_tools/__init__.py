"""telemetry_tools: offline tuning of predictive wavefront control on AO telemetry.

The Python API (keyword-only; see :mod:`telemetry_tools.api`)::

    import telemetry_tools as tt

    tel = tt.load("telemetry.mcap")            # or tt.Telemetry.from_array(frames, mask=...)
    res = tt.replay(tel, l=60_000, n=5)
    g = tt.grid(tel, l="5000:60000:12", n="1:10")
    a = tt.anneal(g, steps=400, seed=0)
    tt.ingest("scenario.toml", "telemetry.mcap")

Data flow, one folder per stage: ``scenarios/`` and ``sim/`` (simulated sources),
``importers/`` + ``io/`` -> ``log/`` (MCAP) -> ``playback/`` + ``control/`` -> ``search/`` ->
``sinks/``; ``api.py`` and ``cli/`` at the top. The numerical core (``optics``, ``control``,
``search``) is pure numpy/scipy; files, rerun and the command line live at the edges.
Importing this package stays light: heavy libraries are imported inside the functions that use
them, and the result types below are imported on first use.
"""

from __future__ import annotations

from typing import Any

from telemetry_tools._version import __version__
from telemetry_tools.api import anneal, grid, ingest, load, replay, scorer  # noqa: E402
from telemetry_tools.errors import TTError  # noqa: E402

# Result types, imported when first asked for (they pull numpy).
_LAZY = {
    "Telemetry": "telemetry_tools.playback.telemetry",
    "ReplayResult": "telemetry_tools.playback.engine",
    "GridResult": "telemetry_tools.search.grid",
    "AnnealResult": "telemetry_tools.search.anneal",
}

__all__ = ["AnnealResult", "GridResult", "ReplayResult", "TTError", "Telemetry", "__version__",
           "anneal", "grid", "ingest", "load", "replay", "scorer"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'telemetry_tools' has no attribute {name!r}")
