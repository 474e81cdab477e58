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

# One module per stage; this package is their public face (and the CLI's).
from telemetry_tools.api._ingest import ingest
from telemetry_tools.api._inputs import (
    PathLike,
    _axis,
    _check_log,
    _check_score,
    _lag,
    _load_for_replay,
    _telemetry,
    focal_config,
    grid_alpha,
    load,
    rolling_axes,
)
from telemetry_tools.api._replay import _handover, replay
from telemetry_tools.api._search import (
    DEFAULT_L,
    DEFAULT_N,
    anneal,
    grid,
    scorer,
    search_scorer,
)

__all__ = ["DEFAULT_L", "DEFAULT_N", "PathLike", "anneal", "focal_config", "grid", "grid_alpha",
           "ingest", "load", "replay", "rolling_axes", "scorer", "search_scorer"]
# (the private names above are imported by the CLI and tests: _axis, _load_for_replay, …)
_PRIVATE = (_axis, _check_log, _check_score, _handover, _lag, _load_for_replay, _telemetry)
