"""Frozen-flow turbulence on an infinitely extruded phase screen (numerical core, no I/O).

Each layer is a phase screen sampled at the pupil pitch ``dx = diameter / n_pix`` on a grid
aligned with its wind: rows run across the wind, and new rows are drawn upwind, one at a time,
conditionally on a *stencil* of rows already drawn (the approach of Assémat, Wilson & Gendron,
Opt. Express 14, 988, 2006).  The stencil holds the last ``full_rows`` rows in full plus sparse
samples of rows at depths ``2 p, 4 p, 8 p, ...`` (``p = full_rows``), reaching back about twice the
screen width, so that large-scale (tip/tilt-like) structure is carried forward.  Only the rows the
stencil and the pupil still need are kept, so memory does not grow with the number of frames.

The conditional draw of a new row ``x`` given the stencil values ``z`` is ``x = A z + B xi``
with ``xi`` standard normal.  For a finite outer scale it is simple kriging with the von Kármán
covariance.  For Kolmogorov turbulence (``L0 = inf``) the covariance does not exist; the screen is
an intrinsic random function defined by its structure function ``D(r) = 6.88 (r / r0)^(5/3)``
and the draw is ordinary kriging (weights summing to one, the generalised covariance
``-D(r) / 2``), which is the limit of simple kriging with ``C(r) = K - D(r)/2`` as ``K -> inf``.

The pupil sees the screen translated by ``v t`` (Taylor's frozen flow).  How sub-pixel motion is
rendered is the layer's ``motion``:

- ``"box"`` (default): rows are *fine* rows ``h = e / j <= 1/8`` pixel apart along the wind
  (``e`` pupil pixels per frame, ``j`` whole), so the screen moves by exactly ``j`` fine rows per
  frame, and each pupil sample is the mean of the ``L = round(1/h)`` fine rows over its pixel
  (what a wavefront-sensor sub-aperture averages), interpolated linearly across the wind with a
  weight fixed in time.  Frame ``F + 1`` is frame ``F`` with every box moved ``j`` rows, so no
  statistic depends on the sub-pixel offset.  Slower than 1/64 px per frame, or under a speed
  schedule, positions are rounded to a fine row.
- ``"bilinear"`` (legacy): rows at the pupil pitch, samples bilinearly interpolated (as HCIPy's
  ``InfiniteAtmosphericLayer``).  Within one pixel period a sample then changes linearly in time:
  the flow is cyclostationary at the pixel-crossing period and a linear predictor is nearly exact
  between crossings and fails at each one.  Kept only to reproduce earlier logs.

Turbulence that changes (per :class:`Layer`): ``speed_schedule`` (ramps and steps; the screen
moves by the schedule's exact integral), ``r0_schedule`` (the phase scaled by
``factor^(-5/6)``), and ``boil_time``: "boiling", the layer being ``cos θ A + sin θ B`` of two
independent frozen-flow screens with ``θ`` a Gaussian random walk of variance ``2 dt / τ`` per
frame, so the structure function is exactly that of one screen at every time and the correlation
in the frame moving with the wind is ``E cos Δθ = exp(-lag / τ)`` (a two-screen form of the
AR(1) boiling of Srinath et al., Opt. Express 23, 33335, 2015; frozen flow plus boiling as
measured by Poyneer, van Dam & Véran, JOSA A 26, 833, 2009).  Limitation: the frames stay
mixtures of two frozen screens (a rotation in that plane, not fresh turbulence every step).

Frames are rendered in blocks: all the gathering for ``k`` frames is one set of array operations.

Coordinates: pixel ``(i, j)`` of the ``n_pix`` square is at ``x = j - (n_pix-1)/2``,
``y = i - (n_pix-1)/2`` (pixels).  A layer's ``direction`` (degrees, counter-clockwise from +x
towards +y) is the direction the screen moves: ``phase(x, t) = screen(x - v t)``.
"""

from __future__ import annotations

import contextlib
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


# Rendering limits: elements per interpolation sub-block (keeps temporaries ~ a few MB and in
# cache) and screen rows drawn per sub-block (bounds memory for very fast winds).
_BLOCK_ELEMENTS = 1 << 18


_BLOCK_ROWS = 2048


_NOISE_ROWS = 64


_FAR_SPACING = 2

#: How a layer's screen moves between frames: ``"box"`` (default; box-averaged fine screen moved
#: by whole fine rows, statistics independent of the sub-pixel offset) or ``"bilinear"`` (legacy:
#: bilinear interpolation of a pixel screen, cyclostationary at the pixel-crossing period).
MOTIONS = ("box", "bilinear")
# Fine-row pitch bounds for "box" motion, pupil pixels: at most 1/8 px (so a box holds >= 8 fine
# rows), at least 1/64 px (slower winds are rounded to that pitch).
_FINE_MAX = 1.0 / 8.0
_FINE_MIN = 1.0 / 64.0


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



_CONTROLLER = None


_MATRICES: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def _one_blas_thread():
    """Context limiting BLAS to one thread: the extrusion is many small matrix-vector products,
    for which OpenBLAS threads cost more than they give (2x slower measured on 2 busy cores)."""
    global _CONTROLLER
    try:
        if _CONTROLLER is None:
            from threadpoolctl import ThreadpoolController

            _CONTROLLER = ThreadpoolController()
        return _CONTROLLER.limit(limits=1, user_api="blas")
    except Exception:  # threadpoolctl missing or unable to inspect: run as is
        return contextlib.nullcontext()


def _snap(v: float) -> float:
    # Exact zeros / ones for axis-aligned winds, so those take the exact fast path.
    for target in (0.0, 1.0, -1.0):
        if abs(v - target) < 1e-12:
            return target
    return v


class _ExtrudedScreen:
    """One layer: the extruded screen and its rendering into pupil frames (internal)."""

    def __init__(self, n_pix: int, dx: float, r0: float, L0: float, speed: float,  # noqa: N803
                 direction: float, dt: float, seed: np.random.SeedSequence,
                 full_rows: int = 2, motion: str = "box",
                 position: object = None, rotation: object = None) -> None:
        if motion not in MOTIONS:
            raise TTError(f"motion must be one of {', '.join(MOTIONS)}, got {motion!r}")
        self.n = n_pix
        self.motion = motion
        self.r0_px = r0 / dx          # r0 in pixels: all distances below are in pixels
        self.L0_px = L0 / dx
        self.kolmogorov = math.isinf(L0)
        e_px = speed * dt / dx        # pupil pixels crossed per frame (the largest, if scheduled)
        # position(frames) -> pupil pixels moved since frame 0 (a speed schedule), or None
        self.position = position
        # rotation(frames) -> wind direction (deg) at those frames (a direction schedule), or None
        self.rotation = rotation
        if (position is not None or rotation is not None) and motion == "bilinear":
            raise TTError('speed and direction schedules need motion = "box"')
        if motion == "bilinear":
            self.h, self.j, self.L = 1.0, 0, 1
        elif e_px == 0.0:
            self.h, self.j, self.L = _FINE_MAX, 0, int(round(1.0 / _FINE_MAX))
        elif e_px >= _FINE_MIN and position is None:
            # Whole fine rows per frame: the motion is then exactly j rows every frame.
            self.j = max(1, int(math.ceil(e_px / _FINE_MAX - 1e-9)))
            self.h = e_px / self.j
            self.L = max(1, int(round(1.0 / self.h)))
        else:
            # Slower than 1/64 px per frame, or a speed schedule: positions are rounded to a
            # fine row (for a schedule, of the pitch the fastest speed would have).
            self.j = max(1, int(math.ceil(e_px / _FINE_MAX - 1e-9)))
            self.h = max(_FINE_MIN, e_px / self.j)
            self.j = 0
            self.L = int(round(1.0 / self.h))
        self.e = e_px / self.h        # screen rows crossed per frame (fine rows for "box")
        main_seed, self._start_seed = seed.spawn(2)
        self.rng = np.random.default_rng(main_seed)

        # Pupil pixel centres in the wind frame (u along the motion, w across), pixels.
        th = math.radians(direction)
        cs, sn = _snap(math.cos(th)), _snap(math.sin(th))
        c = np.arange(n_pix, dtype=np.float64) - (n_pix - 1) / 2.0
        y, x = np.meshgrid(c, c, indexing="ij")
        u = (x * cs + y * sn).ravel()
        w = (-x * sn + y * cs).ravel()
        self.axis_aligned = cs == 0.0 or sn == 0.0
        col = w - w.min()
        self.W = max(int(math.ceil(col.max() - 1e-9)) + 1, 2)   # screen width across the wind
        self.umax, self.umin = float(u.max()), float(u.min())
        if rotation is not None:
            # The pupil turns within the screen as the wind turns: bound it by its circle.
            self._xy = (x.ravel(), y.ravel())
            self.rmax = float(np.hypot(x, y).max())
            col = w + self.rmax
            self.W = int(math.ceil(2 * self.rmax - 1e-9)) + 2
            self.umax, self.umin = self.rmax, -self.rmax
            self.axis_aligned = False
        self.c0 = np.clip(np.floor(col), 0, self.W - 2).astype(np.intp)
        self.g = col - self.c0                                  # cross-wind weight, fixed in time

        # Stencil: offsets (depth back from the new row, column).
        p = full_rows
        depths_full = list(range(1, p + 1))
        self.far_depths = []
        d = 2 * p
        while True:
            self.far_depths.append(d)
            if d * self.h >= 2 * max(self.W, n_pix):
                break
            d *= 2
        self.depth_max = self.far_depths[-1]
        sd, sc = [], []
        for d in depths_full:
            sd += [d] * self.W
            sc += list(range(self.W))
        for d in self.far_depths:
            step = max(1, int(d * self.h + 1e-9) // _FAR_SPACING)
            cols = np.unique(np.round(np.linspace(0, self.W - 1,
                                                  int(math.ceil((self.W - 1) / step)) + 1)))
            sd += [d] * len(cols)
            sc += [int(cc) for cc in cols]
        self.st_d = np.asarray(sd, dtype=np.intp)
        self.st_c = np.asarray(sc, dtype=np.intp)
        self._flat = -self.st_d * self.W + self.st_c   # stencil offsets in the flat buffer
        self._zidx = self._flat + self.depth_max * self.W  # ... from the start of the last dm rows
        self._z = np.empty(len(self.st_d))
        self._mats: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.A, self.B = self._kriging(self.depth_max)

        # Row a(p, F) = F e + a_off - u_p of the screen under pixel p at frame F.  a_off puts the
        # pupil's first rows 2 depth_max rows in, past the start-up transient (exact covariance
        # propagation: rows >= 2 depth_max are within 1 % of the model at every lag).
        self.row0 = 2 * self.depth_max
        if motion == "box":
            # Box of L fine rows for pixel p starts at row R(F) + o_p, R(F) = F j: fixed
            # per-pixel offsets (rounded to a fine row, a fixed sub-h spatial error).
            self.o = np.rint((self.umax - u) / self.h).astype(np.intp)
            self.o_min, self.o_max = int(self.o.min()), int(self.o.max())
            self.o += self.row0 - self.o_min
            self.o_max += self.row0 - self.o_min
            self.o_min = self.row0
            if rotation is not None:
                self.o_max = self.row0 + int(math.ceil(2 * self.rmax / self.h)) + 1
            cols = self.c0 + np.rint(self.g).astype(np.intp) if self.axis_aligned else self.c0
            self._box_idx = ((self.o - self.o_min) * self.W + cols).astype(np.int64)
        self.a_off = self.row0 + self.umax
        base = self.a_off - u
        self.ib = np.floor(base).astype(np.intp)
        self.fb = base - self.ib
        self.ib_min, self.ib_max = int(self.ib.min()), int(self.ib.max())
        self._pix = np.arange(n_pix * n_pix, dtype=np.intp)
        self.rr = None
        if self.axis_aligned and motion == "bilinear":
            # u_p are then whole or half pixels: umax - u_p is an integer row offset.
            self.rr = np.rint(self.umax - u).astype(np.intp)
            self.cc = self.c0 + np.rint(self.g).astype(np.intp)
            self._view = self._axis_view()
        window = int(math.ceil((self.umax - self.umin) / self.h)) + self.L + 2
        P = n_pix * n_pix
        self.kmax = max(1, min(_BLOCK_ELEMENTS // P,
                               int(_BLOCK_ROWS / self.e) if self.e > 0 else 1 << 30))
        rows_per_block = int(math.ceil(self.e * self.kmax)) + 2
        self.cap = 2 * (self.depth_max + window + rows_per_block + 8)
        self.buf = np.zeros((self.cap, self.W))
        self.bs = 0          # global index of buf[0]
        self.Q = 0           # rows drawn so far (global index of the next row)
        self._keep = 0       # oldest row the pupil still needs
        self._noise = np.empty((0, self.W))
        self._ni = 0
        self._start()

    # -- covariances and conditional draws -------------------------------------------------------
    def _cov(self, r: np.ndarray) -> np.ndarray:
        """(Generalised) covariance at separations ``r`` (pixels)."""
        if self.kolmogorov:
            return -0.5 * KOLMOGOROV * (r / self.r0_px) ** (5.0 / 3.0)
        return von_karman_covariance(r, self.r0_px, self.L0_px)

    def _kriging(self, depth: int) -> tuple[np.ndarray, np.ndarray]:
        """A (W, nz) and B (W, W) for a new row given stencil points with depth <= ``depth``."""
        if depth in self._mats:
            return self._mats[depth]
        # Screens of the same geometry and turbulence share their matrices (many seeds, reset()).
        key = (self.W, self.st_d.tobytes(), self.st_c.tobytes(), depth, self.r0_px, self.L0_px,
               self.h)
        if key not in _MATRICES:
            if len(_MATRICES) >= 256:
                _MATRICES.pop(next(iter(_MATRICES)))
            A, B = self._solve_kriging(depth)
            A.flags.writeable = B.flags.writeable = False
            _MATRICES[key] = (A, B)
        self._mats[depth] = _MATRICES[key]
        return self._mats[depth]

    def _solve_kriging(self, depth: int) -> tuple[np.ndarray, np.ndarray]:
        W = self.W
        xc = np.arange(W, dtype=np.float64)
        cxx = self._cov(np.abs(xc[:, None] - xc[None, :]))
        if depth == 0:      # first row: no stencil
            if self.kolmogorov:
                # Intrinsic field: draw the row relative to its mean (rows of P sum to zero).
                P = np.eye(W) - 1.0 / W
                sigma = P @ cxx @ P
            else:
                sigma = cxx
            A = np.zeros((W, 0))
        else:
            sel = self.st_d <= depth
            zd, zc = self.st_d[sel].astype(np.float64), self.st_c[sel].astype(np.float64)
            zd = zd * self.h        # depths in pixels
            czz = self._cov(np.hypot(zd[:, None] - zd[None, :], zc[:, None] - zc[None, :]))
            czx = self._cov(np.hypot(zd[:, None], zc[:, None] - xc[None, :]))
            nz = len(zd)
            if self.kolmogorov:
                # Ordinary kriging: [[Czz, 1], [1', 0]] [L; mu] = [Czx; 1'].
                m = np.zeros((nz + 1, nz + 1))
                m[:nz, :nz] = czz
                m[:nz, nz] = m[nz, :nz] = 1.0
                rhs = np.vstack([czx, np.ones((1, W))])
                A = np.linalg.solve(m, rhs)[:nz].T
                sigma = cxx - A @ czx - czx.T @ A.T + A @ czz @ A.T
            else:
                A = np.linalg.solve(czz, czx).T
                sigma = cxx - A @ czx
        sigma = 0.5 * (sigma + sigma.T)
        lam, vec = np.linalg.eigh(sigma)
        B = vec * np.sqrt(np.clip(lam, 0.0, None))
        return A, B

    # -- drawing rows ----------------------------------------------------------------------------
    def _noise_row(self) -> np.ndarray:
        """B xi for the next full-stencil row. Normals are drawn, and multiplied by B, in fixed
        batches of rows, so the stream does not depend on how frames are blocked."""
        if self._ni >= len(self._noise):
            self._noise = self.rng.standard_normal((_NOISE_ROWS, self.W)) @ self.B.T
            self._ni = 0
        row = self._noise[self._ni]
        self._ni += 1
        return row

    def _make_room(self) -> None:
        # Drop rows neither the stencil nor the pupil will read again (amortised: the buffer is
        # twice what is ever needed at once, so this runs at most every ~cap/2 rows).
        if self.Q - self.bs >= self.cap:
            keep = min(self.Q - self.depth_max, self._keep)
            self.buf[:self.Q - keep] = self.buf[keep - self.bs:self.Q - self.bs]
            self.bs = keep

    def _append(self, row: np.ndarray) -> None:
        self._make_room()
        self.buf[self.Q - self.bs] = row
        self.Q += 1

    def _start(self) -> None:
        # Start-up rows condition on the part of the stencil that exists already; the matrices
        # change only when a new stencil depth becomes available. They draw from their own
        # stream so the main stream's batches line up the same way for every seed.
        rng = np.random.default_rng(self._start_seed)
        levels = sorted(set(self.st_d.tolist()))
        while self.Q < self.depth_max:
            depth = max([d for d in levels if d <= self.Q], default=0)
            A, B = self._kriging(depth)
            row = B @ rng.standard_normal(self.W)
            if depth:
                sel = self.st_d <= depth
                row += A @ self.buf.ravel()[(self.Q - self.bs) * self.W + self._flat[sel]]
            self._append(row)

    def _extrude_to(self, q: int) -> None:
        """Draw rows until global row ``q`` exists: row = A z + B xi, z = stencil values."""
        A, dm, z = self.A, self.depth_max, self._z
        while self.Q <= q:
            self._make_room()
            top = self.Q - self.bs
            # The last depth_max rows are contiguous: a fixed index picks the stencil from them.
            np.take(self.buf[top - dm:top].reshape(-1), self._zidx, out=z)
            row = self.buf[top]
            np.dot(A, z, out=row)
            row += self._noise_row()
            self.Q += 1

    # -- rendering -------------------------------------------------------------------------------
    def _axis_view(self):
        """Index map for axis-aligned winds: frame[i, j] = val[rr, cc] as a transpose/flip."""
        n = self.n
        rr = self.rr.reshape(n, n)
        cc = self.cc.reshape(n, n)
        if n > 1 and rr[1, 0] != rr[0, 0]:           # row offset follows i
            transpose, flip_i, flip_j = False, rr[1, 0] < rr[0, 0], cc[0, 1] < cc[0, 0]
        else:
            transpose, flip_i, flip_j = True, cc[1, 0] < cc[0, 0], rr[0, 1] < rr[0, 0]
        return transpose, flip_i, flip_j

    def box_starts(self, f0: int, k: int) -> np.ndarray:
        """Fine row ``R(F)`` where pixel offsets start, frames ``f0 .. f0+k-1`` ("box")."""
        frames = np.arange(f0, f0 + k, dtype=np.int64)
        if self.j:
            return frames * self.j
        if self.position is not None:
            return np.floor(self.position(frames) / self.h + 1e-9).astype(np.int64)
        return np.floor(frames * self.e).astype(np.int64)

    def _render_box(self, f0: int, k: int, out: np.ndarray, add: bool) -> None:
        W, L = self.W, self.L
        R = self.box_starts(f0, k)
        lo = int(R[0]) + self.o_min
        last = int(R[-1]) + self.o_max           # the last box start this block reads
        self._keep = lo
        self._extrude_to(last + L - 1)
        ns = last - lo + 1
        b = lo - self.bs
        # Box sums of L consecutive fine rows, added in a fixed order for every row (so the
        # bytes do not depend on where a block starts).
        S = self.buf[b:b + ns].copy()
        for t in range(1, L):
            S += self.buf[b + t:b + t + ns]
        S *= 1.0 / L
        flat = S.ravel()
        out2 = out.reshape(k, self.n * self.n)
        if self.rotation is not None:
            # this frame's wind direction: the pupil's coordinates along / across it
            th = np.radians(self.rotation(np.arange(f0, f0 + k)))[:, None]
            x, y = self._xy
            cs, sn = np.cos(th), np.sin(th)
            o = np.rint((self.rmax - (x * cs + y * sn)) / self.h).astype(np.int64)
            col = (y * cs - x * sn) + self.rmax
            c0 = np.clip(np.floor(col), 0, W - 2).astype(np.int64)
            g = col - c0
            idx = ((R - R[0])[:, None] + o) * W + c0
            v = flat.take(idx)
            v1 = flat.take(idx + 1)
            v1 -= v
            v1 *= g
            v += v1
            if add:
                out2 += v
            else:
                out2[...] = v
            return
        idx = ((R - R[0]) * W)[:, None] + self._box_idx      # (k, P)
        if self.axis_aligned:
            v = flat.take(idx)
        else:
            v = flat.take(idx)
            v1 = flat.take(idx + 1)
            v1 -= v
            v1 *= self.g
            v += v1
        if add:
            out2 += v
        else:
            out2[...] = v

    def render(self, f0: int, k: int, out: np.ndarray, add: bool) -> None:
        """Write (or add) frames ``f0 .. f0+k-1`` into ``out`` (k, n, n), rad at 500 nm."""
        if self.motion == "box":
            self._render_box(f0, k, out, add)
            return
        n, e = self.n, self.e
        lo = int(math.floor(f0 * e + self.a_off - self.umax))
        hi = int(math.floor((f0 + k - 1) * e + self.a_off - self.umin)) + 1
        self._keep = lo - 1      # the general path may start one row lower (rounding of fractions)
        self._extrude_to(hi)
        # Frame F sits at screen row F e (+ a fixed offset per pixel): whole rows R, fraction phi.
        fe = (f0 + np.arange(k)) * e
        whole = np.floor(fe)
        phi = fe - whole
        R = whole.astype(np.intp)
        if self.axis_aligned:
            # Every pixel shares the fraction phi: blend whole screen rows, then transpose/flip.
            rows = (R + (self.row0 - self.bs))[:, None] + np.arange(n + 1)
            g = self.buf[rows]                            # (k, n + 1, W = n) whole rows
            val = np.subtract(g[:, 1:], g[:, :n])
            val *= phi[:, None, None]
            val += g[:, :n]                               # (k, rr, cc)
            transpose, flip_i, flip_j = self._view
            if transpose:
                val = val.transpose(0, 2, 1)
            if flip_i:
                val = val[:, ::-1]
            if flip_j:
                val = val[:, :, ::-1]
            if add:
                out += val
            else:
                out[...] = val
            return
        # General direction: pixel p reads row R + ib_p + s at fraction fb_p + phi - s, where
        # s = 1 when the fractions carry over a whole row.
        P = n * n
        t = self.fb + phi[:, None]                        # (k, P)
        s = t >= 1.0
        t -= s
        rmin = int(R[0]) + self.ib_min
        nr = hi + 1 - rmin
        out2 = out.reshape(k, P)
        if nr <= 2 * k:
            # Slow wind: first combine the two screen columns of each pixel (fixed weights), for
            # the few rows this block reads, pixel-major so the next row is the next element.
            strip = self.buf[rmin - self.bs:rmin - self.bs + nr]
            left = strip[:, self.c0]
            comb = (left + self.g * (strip[:, self.c0 + 1] - left)).T.copy()   # (P, nr)
            idx = (R - R[0])[:, None] + (self.ib - self.ib_min + self._pix * nr)
            idx += s
            flat = comb.ravel()
            v0 = flat.take(idx)
            idx += 1
            v1 = flat.take(idx)
        else:
            # Fast wind: each frame reads its own rows; gather the four corners directly.
            W = self.W
            idx = (R - self.bs)[:, None] * W + (self.ib * W + self.c0)
            idx += s * W
            flat = self.buf.ravel()
            a0 = flat.take(idx)
            a1 = flat.take(idx + 1)
            a1 -= a0
            a1 *= self.g
            v0 = a0 + a1
            idx += W
            a0 = flat.take(idx)
            a1 = flat.take(idx + 1)
            a1 -= a0
            a1 *= self.g
            v1 = a0 + a1
        v1 -= v0
        v1 *= t
        if add:
            out2 += v1
            out2 += v0
        else:
            np.add(v1, v0, out=out2)

    @property
    def nbytes(self) -> int:
        arrays = [self.buf, self.A, self.B, self._noise, self._z, self._zidx, self.ib, self.fb, self.c0, self.g, self._pix,
                  self.st_d, self.st_c, self._flat]
        arrays += [m for pair in self._mats.values() for m in pair]
        arrays += [getattr(self, a) for a in ("o", "_box_idx") if hasattr(self, a)]
        return int(sum(a.nbytes for a in arrays))


class FrozenFlow:
    """Multi-layer Taylor frozen-flow turbulence, stepped explicitly (hcipy style).

    Parameters
    ----------
    layers : Layer or sequence of Layer
        The turbulent layers; the phase is their sum.
    r0 : float, optional
        Total Fried parameter (m at 500 nm) shared among layers by ``weight``; leave None when
        every layer has its own ``r0``.
    diameter : float
        Telescope diameter, m; the screen pitch is ``diameter / n_pix``.
    n_pix : int
        Samples across the pupil square.
    rate : float
        Frame rate, Hz.
    seed : int or numpy.random.SeedSequence
        Seed of every random draw (each layer gets an independent child stream).
    motion : str
        ``"box"`` (default): each pupil sample is the average of the screen over its pixel along
        the wind, the screen moving by whole fine rows; ``"bilinear"``: legacy bilinear
        interpolation (statistics depend on the sub-pixel offset; kept for comparison).

    Attributes
    ----------
    frame : int
        Frames produced so far (the next frame's index).
    t : float
        Time of the next frame, s (``frame / rate``).
    r0_layers_ : list of float
        r0 of each layer, m at 500 nm.
    r0_ : float
        Combined r0, ``(sum r0_i^(-5/3))^(-3/5)``.

    Examples
    --------
    >>> flow = FrozenFlow([Layer(r0=0.1, speed=10.0)], diameter=10.0, n_pix=24, rate=1000.0, seed=1)
    >>> flow.step(5).shape
    (5, 24, 24)
    """

    def __init__(self, layers: Layer | Iterable[Layer], r0: float | None = None,
                 diameter: float = 10.0, n_pix: int = 48, rate: float = 1000.0,
                 seed: int | np.random.SeedSequence = 0, motion: str = "box") -> None:
        if motion not in MOTIONS:
            raise TTError(f"motion must be one of {', '.join(MOTIONS)}, got {motion!r}")
        self.motion = motion
        self.layers = (layers,) if isinstance(layers, Layer) else tuple(layers)
        for ly in self.layers:
            if not isinstance(ly, Layer):
                raise TTError(f"layers must be Layer objects, got {type(ly).__name__}")
        self.r0 = r0
        self.diameter = _positive("diameter", diameter, "m")
        if isinstance(n_pix, bool) or int(n_pix) != n_pix or n_pix < 2:
            raise TTError(f"n_pix must be an integer >= 2, got {n_pix!r}")
        self.n_pix = int(n_pix)
        self.rate = _positive("rate", rate, "Hz")
        if isinstance(seed, np.random.SeedSequence):
            self.seed = seed
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0:
            self.seed = int(seed)
        else:
            raise TTError(f"seed must be an integer >= 0, got {seed!r}")
        self.r0_layers_ = resolve_r0(self.layers, r0)
        self.r0_ = float(sum(r ** (-5.0 / 3.0) for r in self.r0_layers_) ** (-3.0 / 5.0))
        self.reset()

    def reset(self) -> None:
        """Start again from frame 0 with the same seed (the same frames follow)."""
        ss = self.seed if isinstance(self.seed, np.random.SeedSequence) \
            else np.random.SeedSequence(self.seed)
        children = ss.spawn(len(self.layers))
        dx = self.diameter / self.n_pix
        dt = 1.0 / self.rate
        self._screens = []
        self._extra: list[dict] = []      # per layer: schedules and boiling state
        with _one_blas_thread():
            for ly, r0, child in zip(self.layers, self.r0_layers_, children, strict=True):
                position = None
                if ly.speed_schedule is not None:
                    sch = ly.speed_schedule

                    def position(frames, sch=sch):
                        return schedule_integral(sch, frames * dt) / dx
                rotation = None
                if ly.direction_schedule is not None:
                    dsch = ly.direction_schedule

                    def rotation(frames, dsch=dsch):
                        return schedule_values(dsch, frames * dt)
                # Boiling layers get a second screen and a mixing-angle stream; the first
                # screen keeps the child seed, so frozen layers draw exactly what they did.
                seeds = [child] + (list(np.random.SeedSequence(
                    child.entropy, spawn_key=(*child.spawn_key, 1 << 30)).spawn(2))
                    if ly.boil_time is not None else [])
                screens = [_ExtrudedScreen(self.n_pix, dx, r0, ly.L0, ly.max_speed,
                                           ly.direction, dt, sd, motion=self.motion,
                                           position=position, rotation=rotation)
                           for sd in seeds[:2]]
                self._screens += screens
                extra = {"screens": screens, "r0_schedule": ly.r0_schedule, "boil": None}
                if ly.boil_time is not None:
                    extra["boil"] = {"rng": np.random.default_rng(seeds[2]), "theta": 0.0,
                                     "step": math.sqrt(2.0 * dt / ly.boil_time)}
                self._extra.append(extra)
        self._kmax = min(s.kmax for s in self._screens)
        self._tmp = None
        self.frame = 0

    @property
    def t(self) -> float:
        """Time of the next frame, s."""
        return self.frame / self.rate

    @property
    def nbytes(self) -> int:
        """Bytes held in the internal arrays (constant while stepping)."""
        return sum(s.nbytes for s in self._screens)

    def step(self, k: int = 1, out: np.ndarray | None = None) -> np.ndarray:
        """The next ``k`` frames: phase in rad at 500 nm, float64 (k, n_pix, n_pix).

        Sum over layers, no pupil mask, no mode removal. Stepping in any block sizes gives the
        same frames as one call.
        """
        if isinstance(k, bool) or int(k) != k or k < 0:
            raise TTError(f"step needs a whole number of frames >= 0, got {k!r}")
        k = int(k)
        n = self.n_pix
        if out is None:
            out = np.empty((k, n, n))
        elif out.shape != (k, n, n) or out.dtype != np.float64:
            raise TTError(f"out must be float64 with shape {(k, n, n)}, got {out.dtype} {out.shape}")
        rows = sum(s.e for s in self._screens) * k
        with _one_blas_thread() if rows > 16 else contextlib.nullcontext():
            done = 0
            while done < k:
                kk = min(self._kmax, k - done)
                view = out[done:done + kk]
                f0 = self.frame + done
                for i, ex in enumerate(self._extra):
                    plain = ex["boil"] is None and ex["r0_schedule"] is None
                    if plain:
                        ex["screens"][0].render(f0, kk, view, add=i > 0)
                        continue
                    tmp = self._scratch(kk)
                    w = np.ones((len(ex["screens"]), kk))
                    if ex["boil"] is not None:
                        b = ex["boil"]
                        # θ(F) = θ(F-1) + sqrt(2 dt / τ) ξ_F: one normal per frame, in order, so
                        # the stream does not depend on the blocking. E cos Δθ = exp(-τ/boil).
                        steps = b["rng"].standard_normal(kk) * b["step"]
                        # (accumulated from the previous angle: the same sums for any blocking)
                        theta = np.add.accumulate(np.concatenate([[b["theta"]], steps]))[1:]
                        b["theta"] = float(theta[-1])
                        w = np.stack([np.cos(theta), np.sin(theta)])
                    if ex["r0_schedule"] is not None:
                        factor = schedule_values(ex["r0_schedule"],
                                                 np.arange(f0, f0 + kk) / self.rate)
                        w = w * factor ** (-5.0 / 6.0)
                    for s, ws in zip(ex["screens"], w, strict=True):
                        s.render(f0, kk, tmp, add=False)
                        tmp *= ws[:, None, None]
                        if i == 0 and s is ex["screens"][0]:
                            view[...] = tmp
                        else:
                            view += tmp
                done += kk
        self.frame += k
        return out

    def _scratch(self, k: int) -> np.ndarray:
        n = self.n_pix
        if self._tmp is None or self._tmp.shape[0] < k:
            self._tmp = np.empty((self._kmax, n, n))
        return self._tmp[:k]
