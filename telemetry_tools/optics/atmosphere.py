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

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.optics.screens import (
    MOTIONS,
    _ExtrudedScreen,
    _one_blas_thread,
    generator_state,
    set_generator_state,
)
from telemetry_tools.optics.turbulence import (
    Layer,
    _positive,
    resolve_r0,
    schedule_integral,
    schedule_values,
)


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
    def block_frames(self) -> int:
        """Frames rendered per internal sub-block: :meth:`step` of at most this many frames
        works within the screens' kept rows (a caller rendering into its own small buffer
        steps this many at a time)."""
        return self._kmax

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

    def state(self) -> dict[str, np.ndarray]:
        """Everything that changes while stepping, as plain arrays keyed ``frame``,
        ``screen{i}.*`` and ``boil{i}.*``: :meth:`set_state` on a flow built with the same
        arguments continues with the same bytes."""
        out: dict[str, np.ndarray] = {"frame": np.array(self.frame, dtype=np.int64)}
        for i, s in enumerate(self._screens):
            out.update({f"screen{i}.{k}": v for k, v in s.state().items()})
        for i, ex in enumerate(self._extra):
            if ex["boil"] is not None:
                out[f"boil{i}.theta"] = np.array(ex["boil"]["theta"], dtype=np.float64)
                out[f"boil{i}.rng"] = generator_state(ex["boil"]["rng"])
        return out

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        """Continue from :meth:`state` (of a flow with the same layers, seed and geometry)."""
        boils = {i for i, ex in enumerate(self._extra) if ex["boil"] is not None}
        want = {"frame"} | {f"boil{i}.{k}" for i in boils for k in ("theta", "rng")}
        have = {k for k in state if not k.startswith("screen")}
        screens = {k.split(".", 1)[0] for k in state if k.startswith("screen")}
        if have != want or screens != {f"screen{i}" for i in range(len(self._screens))}:
            raise TTError("frozen-flow checkpoint does not match this flow's layers (it has "
                          f"{len(screens)} screens and {sorted(have)}, this flow "
                          f"{len(self._screens)} screens and {sorted(want)})")
        for i, s in enumerate(self._screens):
            p = f"screen{i}."
            s.set_state({k[len(p):]: v for k, v in state.items() if k.startswith(p)})
        for i in boils:
            b = self._extra[i]["boil"]
            b["theta"] = float(np.asarray(state[f"boil{i}.theta"]))
            set_generator_state(b["rng"], state[f"boil{i}.rng"])
        frame = np.asarray(state["frame"])
        if frame.shape != () or frame.dtype.kind not in "iu" or int(frame) < 0:
            raise TTError(f"frozen-flow checkpoint frame must be an integer >= 0, got {frame!r}")
        self.frame = int(frame)

    def _scratch(self, k: int) -> np.ndarray:
        n = self.n_pix
        if self._tmp is None or self._tmp.shape[0] < k:
            self._tmp = np.empty((self._kmax, n, n))
        return self._tmp[:k]
