"""Turbulence statistics and layers: von Karman covariance, the structure function, Layer (r0, L0,
wind, schedules, boiling) and r0 bookkeeping.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from telemetry_tools.errors import TTError

#: Wavelength at which r0 is given and phase is returned (nm).
WAVELENGTH_NM = 500.0


#: The Kolmogorov structure-function constant: D(r) = KOLMOGOROV * (r / r0)^(5/3) (= 6.8839).
KOLMOGOROV = 2.0 * (24.0 / 5.0 * math.gamma(6.0 / 5.0)) ** (5.0 / 6.0)


# Von Kármán covariance C(r) = (L0/r0)^(5/3) * _VK * x^(5/6) K_(5/6)(x), x = 2 pi r / L0.
_VK = (math.gamma(11.0 / 6.0) / (2.0 ** (5.0 / 6.0) * math.pi ** (8.0 / 3.0))
       * (24.0 / 5.0 * math.gamma(6.0 / 5.0)) ** (5.0 / 6.0))


# lim_{x->0} x^(5/6) K_(5/6)(x)
_VK0 = 2.0 ** (-1.0 / 6.0) * math.gamma(5.0 / 6.0)


def von_karman_covariance(r: np.ndarray, r0: float, L0: float) -> np.ndarray:  # noqa: N803
    """Phase covariance (rad^2) of von Kármán turbulence at separations ``r`` (m), finite ``L0``."""
    from scipy.special import kv

    r = np.asarray(r, dtype=np.float64)
    x = 2.0 * np.pi * r / L0
    scale = (L0 / r0) ** (5.0 / 3.0) * _VK
    with np.errstate(invalid="ignore", over="ignore"):
        body = np.where(x > 0, x ** (5.0 / 6.0) * kv(5.0 / 6.0, np.where(x > 0, x, 1.0)), _VK0)
    return scale * body


def structure_function(r: np.ndarray, r0: float, L0: float = math.inf) -> np.ndarray:  # noqa: N803
    """Phase structure function ``D(r)`` in rad^2 for Kolmogorov (``L0 = inf``) or von Kármán."""
    r = np.asarray(r, dtype=np.float64)
    if math.isinf(L0):
        return KOLMOGOROV * (np.abs(r) / r0) ** (5.0 / 3.0)
    c0 = (L0 / r0) ** (5.0 / 3.0) * _VK * _VK0
    return 2.0 * (c0 - von_karman_covariance(np.abs(r), r0, L0))


def _positive(name: str, value: object, unit: str, allow_inf: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TTError(f"{name} must be a number ({unit}), got {value!r}")
    v = float(value)
    if math.isnan(v) or v <= 0 or (math.isinf(v) and not allow_inf):
        need = "> 0 (inf allowed)" if allow_inf else "> 0 and finite"
        raise TTError(f"{name} must be {need} ({unit}), got {value!r}")
    return v


#: Physical ranges (outside them the screen statistics overflow or the extrusion cannot keep up):
#: r0 from 0.1 mm (far below any telescope's, ~2 cm at a poor site) to 1 km (no turbulence), and
#: winds up to 1 km/s (jet streams reach ~100 m/s).
R0_RANGE_M = (1e-4, 1e3)


SPEED_MAX_MS = 1e3


def _r0(name: str, value: object) -> float:
    v = _positive(name, value, "m at 500 nm")
    lo, hi = R0_RANGE_M
    if not lo <= v <= hi:
        raise TTError(f"{name} must be between {lo:g} and {hi:g} m (at 500 nm), got {value!r}")
    return v


def _finite(name: str, value: object, unit: str, minimum: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TTError(f"{name} must be a number ({unit}), got {value!r}")
    v = float(value)
    if not math.isfinite(v) or (minimum is not None and v < minimum):
        need = f">= {minimum:g} and finite" if minimum is not None else "finite"
        raise TTError(f"{name} must be {need} ({unit}), got {value!r}")
    return v


@dataclass(frozen=True)
class Layer:
    """One frozen-flow turbulent layer.

    Parameters
    ----------
    r0 : float, optional
        Fried parameter of this layer alone, m at 500 nm.
    weight : float, optional
        Fractional Cn^2 weight of a total r0 given to :class:`FrozenFlow`
        (``r0_i^(-5/3) = weight_i / sum(weights) * r0^(-5/3)``). Give ``r0`` or ``weight``, not
        both; a single layer with neither takes the whole total r0.
    L0 : float
        Outer scale, m; ``inf`` (default) is Kolmogorov turbulence.
    speed : float
        Wind speed, m/s (>= 0).
    direction : float
        Direction the screen moves, degrees counter-clockwise from +x (pixel columns) to +y (rows).
    altitude : float
        Altitude, m (recorded; an on-axis single-pupil simulation does not depend on it).
    speed_schedule : sequence of (t, speed), optional
        Wind speed (m/s) against time (s from the first frame), linear between points, held
        before the first and after the last; two points at one time make a step. Replaces
        ``speed`` (needs ``motion = "box"``).
    direction_schedule : sequence of (t, degrees), optional
        Wind direction against time, interpolated like ``speed_schedule`` (no wrapping: 0 -> 90
        turns counter-clockwise). The flow at each frame moves along that frame's direction;
        the frozen pattern turns with the wind about the pupil centre (a step in direction
        turns the frame at once). Needs ``motion = "box"``.
    r0_schedule : sequence of (t, factor), optional
        This layer's r0 against time as a factor of its r0 (the phase scales as
        ``factor^(-5/6)``), interpolated like ``speed_schedule``.
    boil_time : float, optional
        Decorrelation time of the screen itself (s): the layer is ``cos θ A + sin θ B`` of two
        independent frozen-flow screens, θ a Gaussian random walk, so the frames keep the
        structure function exactly and decorrelate as ``exp(-τ / boil_time)`` in the frame
        moving with the wind. None (default) is pure frozen flow.
    """

    r0: float | None = None
    weight: float | None = None
    L0: float = math.inf  # noqa: N815
    speed: float = 10.0
    direction: float = 0.0
    altitude: float = 0.0
    speed_schedule: tuple[tuple[float, float], ...] | None = None
    direction_schedule: tuple[tuple[float, float], ...] | None = None
    r0_schedule: tuple[tuple[float, float], ...] | None = None
    boil_time: float | None = None

    def __post_init__(self) -> None:
        if self.r0 is not None and self.weight is not None:
            raise TTError(f"a layer takes r0 or weight, not both (got r0={self.r0!r}, "
                          f"weight={self.weight!r})")
        if self.r0 is not None:
            object.__setattr__(self, "r0", _r0("layer r0", self.r0))
        if self.weight is not None:
            object.__setattr__(self, "weight", _positive("layer weight", self.weight,
                                                         "fraction of the total Cn^2"))
        object.__setattr__(self, "L0", _positive("layer L0", self.L0, "m", allow_inf=True))
        object.__setattr__(self, "speed", _finite("layer speed", self.speed, "m/s", minimum=0.0))
        if self.speed > SPEED_MAX_MS:
            raise TTError(f"layer speed must be <= {SPEED_MAX_MS:g} m/s (winds aloft reach ~100 "
                          f"m/s), got {self.speed!r}")
        object.__setattr__(self, "direction", _finite("layer direction", self.direction, "deg"))
        object.__setattr__(self, "altitude", _finite("layer altitude", self.altitude, "m",
                                                     minimum=0.0))
        if self.speed_schedule is not None:
            object.__setattr__(self, "speed_schedule", _schedule(
                "speed_schedule", self.speed_schedule, "m/s", minimum=0.0))
        if self.direction_schedule is not None:
            object.__setattr__(self, "direction_schedule", _schedule(
                "direction_schedule", self.direction_schedule, "deg"))
        if self.r0_schedule is not None:
            object.__setattr__(self, "r0_schedule", _schedule(
                "r0_schedule", self.r0_schedule, "factor of the layer's r0", positive=True))
        if self.boil_time is not None:
            object.__setattr__(self, "boil_time", _positive("layer boil_time", self.boil_time,
                                                            "s, decorrelation time"))

    @property
    def schedule_end(self) -> float:
        """Latest time (s) any schedule of this layer names (0 without schedules)."""
        times = [t for sch in (self.speed_schedule, self.direction_schedule, self.r0_schedule)
                 if sch for t, _ in sch]
        return max(times, default=0.0)

    @property
    def max_speed(self) -> float:
        """The fastest wind this layer has, m/s."""
        if self.speed_schedule:
            return max(v for _, v in self.speed_schedule)
        return self.speed


def _schedule(name: str, value: object, unit: str, minimum: float | None = None,
              positive: bool = False) -> tuple[tuple[float, float], ...]:
    """Validated ((t, value), ...) with times >= 0 and non-decreasing."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
        raise TTError(f"{name} must be a list of [time_s, value] pairs, got {value!r}")
    out = []
    for pair in value:  # type: ignore[union-attr]
        if isinstance(pair, (str, bytes)) or not hasattr(pair, "__len__") or len(pair) != 2:
            raise TTError(f"{name} must be a list of [time_s, value] pairs ({unit}); got "
                          f"the entry {pair!r}")
        t = _finite(f"{name} time", pair[0], "s from the first frame", minimum=0.0)
        v = (_positive(f"{name} value", pair[1], unit) if positive
             else _finite(f"{name} value", pair[1], unit, minimum=minimum))
        out.append((t, v))
    if not out:
        raise TTError(f"{name} needs at least one [time_s, value] pair")
    if any(b[0] < a[0] for a, b in zip(out, out[1:], strict=False)):
        raise TTError(f"{name}: times must not decrease, got {[t for t, _ in out]}")
    return tuple(out)


def schedule_values(schedule: tuple[tuple[float, float], ...], t: np.ndarray) -> np.ndarray:
    """A schedule's value at times ``t`` (s): linear between points, held outside, and at a
    step (two points at one time) the later value from that time on."""
    ts = np.array([p[0] for p in schedule])
    vs = np.array([p[1] for p in schedule])
    t = np.asarray(t, dtype=np.float64)
    i = np.searchsorted(ts, t, side="right")          # points at or before t: ts[:i]
    out = np.empty_like(t)
    before, after = i == 0, i == len(ts)
    out[before] = vs[0]
    out[after] = vs[-1]
    mid = ~(before | after)
    a, b = i[mid] - 1, i[mid]
    span = ts[b] - ts[a]                               # > 0: equal times are never a, a+1 here
    out[mid] = vs[a] + (vs[b] - vs[a]) * (t[mid] - ts[a]) / span
    return out


def schedule_integral(schedule: tuple[tuple[float, float], ...], t: np.ndarray) -> np.ndarray:
    """Integral from 0 to ``t`` of :func:`schedule_values` (exact: trapezoids between points)."""
    ts = np.array([p[0] for p in schedule])
    vs = np.array([p[1] for p in schedule])
    cum = vs[0] * ts[0] + np.concatenate([[0.0], np.cumsum(0.5 * (vs[1:] + vs[:-1])
                                                          * np.diff(ts))])
    t = np.asarray(t, dtype=np.float64)
    a = np.searchsorted(ts, t, side="right") - 1          # last point at or before t
    out = vs[0] * t                                       # before the first point
    on = a >= 0
    ai = a[on]
    # from point a (its own value, the later one of a step) to t, linear in between
    out[on] = cum[ai] + 0.5 * (vs[ai] + schedule_values(schedule, t[on])) * (t[on] - ts[ai])
    return out


def resolve_r0(layers: Iterable[Layer], r0: float | None) -> list[float]:
    """Per-layer r0 (m at 500 nm) from layer r0 values, or from weights of a total ``r0``."""
    layers = list(layers)
    if not layers:
        raise TTError("give at least one turbulent layer")
    explicit = [ly.r0 is not None for ly in layers]
    if all(explicit):
        if r0 is not None:
            raise TTError("every layer has its own r0, so a total r0 is ambiguous; drop one of them")
        return [float(ly.r0) for ly in layers]  # type: ignore[arg-type]
    if any(explicit):
        raise TTError("layers mix r0 and weight; give every layer an r0, or every layer a weight "
                      "and a total r0")
    if r0 is None:
        raise TTError("layers without r0 need a total r0 (m at 500 nm) to share by weight")
    total = _r0("r0", r0)
    weights = [ly.weight for ly in layers]
    if any(w is None for w in weights):
        if len(layers) > 1:
            raise TTError("with several layers and a total r0, give every layer a weight")
        weights = [1.0]
    wsum = float(sum(weights))  # type: ignore[arg-type]
    return [total * (float(w) / wsum) ** (-3.0 / 5.0) for w in weights]  # type: ignore[arg-type]
