"""Names, keys and time conversions shared by the AOT reader and writer."""

from __future__ import annotations

from typing import Any

import numpy as np

#: The primary-header keyword every AOT file carries (the standard's version).
AOT_KEYWORD = "AOT-VERS"


SLOPES, COMMANDS = "/wfs/slopes", "/dm/commands"


_NS = 1_000_000_000


def seconds_to_ns(ts: np.ndarray) -> np.ndarray:
    """Unix seconds (float64) to int64 ns, rounded to the nearest ns without losing digits."""
    ts = np.asarray(ts, dtype=np.float64)
    sec = np.floor(ts)
    frac = ts - sec                     # exact: both are close in magnitude
    return sec.astype(np.int64) * _NS + np.round(frac * 1e9).astype(np.int64)


def ns_to_seconds(ns: np.ndarray) -> np.ndarray:
    """Inverse of :func:`seconds_to_ns`: gives back the very float64 for present-day Unix times
    (their float64 step, ~240 ns, is far above the 0.5 ns rounding)."""
    ns = np.asarray(ns, dtype=np.int64)
    return (ns // _NS).astype(np.float64) + (ns % _NS) / 1e9


def _floats(v: Any) -> list[float]:
    return [float(x) if x is not None else float("nan") for x in (v or [])]


#: Metadata key ↔ aotpy AtmosphericParameters attribute, read and exported alike (so the round
#: trip cannot drift): per-time series (lists) and per-layer arrays (images).
_ATM_SERIES = (("r0_m", "r0"), ("seeing_arcsec", "seeing"), ("tau0_s", "tau0"),
               ("theta0_rad", "theta0"))


_ATM_LAYERS = (("layer_weights", "layers_relative_weight"), ("layer_heights_m", "layers_height"),
               ("L0_m", "layers_l0"), ("wind_speed_ms", "layers_wind_speed"),
               ("wind_direction_deg", "layers_wind_direction"))


def _subaperture_map(mask: np.ndarray, sv: int) -> np.ndarray | None:
    mask = np.asarray(mask, bool)
    if mask.ndim != 2 or int(mask.sum()) != sv:
        return None
    out = np.full(mask.shape, -1, dtype=np.int32)
    out[mask] = np.arange(sv, dtype=np.int32)
    return out
