"""Plain JSON values from parameters and results (a leaf module every layer may use)."""

from __future__ import annotations

import math
from typing import Any


def jsonable(obj: Any) -> Any:
    """Parameters as plain JSON types (numpy scalars and arrays, paths, non-finite floats)."""
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.bool_ | bool):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating | float):
        v = float(obj)
        return v if math.isfinite(v) else None
    if obj is None or isinstance(obj, int | str):
        return obj
    return str(obj)
