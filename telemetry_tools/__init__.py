"""telemetry_tools: offline tuning of predictive wavefront control on AO telemetry.

Data flow, one folder per stage::

    sources/  (simulate, bench, arrays, AOT)  ->  log/  (MCAP)  ->  replay.py + control/  ->  sinks/
                                                                       search/ (grid, anneal)

The numerical core (``sources.atmosphere``, ``sources.pupil``, ``control``, ``metrics``,
``search``) is pure numpy/scipy; files, rerun and the command line live at the edges.
Importing this package stays light: heavy libraries are imported inside the functions that use them.
"""

from telemetry_tools._version import __version__
from telemetry_tools.errors import TTError

__all__ = ["TTError", "__version__"]
