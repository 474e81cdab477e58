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

The pupil sees the screen translated by ``v t`` (Taylor's frozen flow); pupil pixel values are
bilinear interpolations of the screen, so motion is continuous (sub-pixel).  Frames are rendered
in blocks: all interpolation for ``k`` frames is one set of array operations.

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
    """

    r0: float | None = None
    weight: float | None = None
    L0: float = math.inf  # noqa: N815
    speed: float = 10.0
    direction: float = 0.0
    altitude: float = 0.0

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
                 full_rows: int = 2) -> None:
        self.n = n_pix
        self.r0_px = r0 / dx          # r0 in pixels: all distances below are in pixels
        self.L0_px = L0 / dx
        self.kolmogorov = math.isinf(L0)
        self.e = speed * dt / dx      # screen rows crossed per frame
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
        self.c0 = np.clip(np.floor(col), 0, self.W - 2).astype(np.intp)
        self.g = col - self.c0                                  # cross-wind weight, fixed in time
        self.umax, self.umin = float(u.max()), float(u.min())

        # Stencil: offsets (depth back from the new row, column).
        p = full_rows
        depths_full = list(range(1, p + 1))
        self.far_depths = []
        d = 2 * p
        while True:
            self.far_depths.append(d)
            if d >= 2 * max(self.W, n_pix):
                break
            d *= 2
        self.depth_max = self.far_depths[-1]
        sd, sc = [], []
        for d in depths_full:
            sd += [d] * self.W
            sc += list(range(self.W))
        for d in self.far_depths:
            step = max(1, d // _FAR_SPACING)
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
        self.a_off = self.row0 + self.umax
        base = self.a_off - u
        self.ib = np.floor(base).astype(np.intp)
        self.fb = base - self.ib
        self.ib_min, self.ib_max = int(self.ib.min()), int(self.ib.max())
        self._pix = np.arange(n_pix * n_pix, dtype=np.intp)
        self.rr = None
        if self.axis_aligned:
            # u_p are then whole or half pixels: umax - u_p is an integer row offset.
            self.rr = np.rint(self.umax - u).astype(np.intp)
            self.cc = self.c0 + np.rint(self.g).astype(np.intp)
            self._view = self._axis_view()
        window = int(math.ceil(self.umax - self.umin)) + 2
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
        key = (self.W, self.st_d.tobytes(), self.st_c.tobytes(), depth, self.r0_px, self.L0_px)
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

    def render(self, f0: int, k: int, out: np.ndarray, add: bool) -> None:
        """Write (or add) frames ``f0 .. f0+k-1`` into ``out`` (k, n, n), rad at 500 nm."""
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
                 seed: int | np.random.SeedSequence = 0) -> None:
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
        with _one_blas_thread():
            self._screens = [
                _ExtrudedScreen(self.n_pix, dx, r0, ly.L0, ly.speed, ly.direction,
                                1.0 / self.rate, child)
                for ly, r0, child in zip(self.layers, self.r0_layers_, children, strict=True)]
        self._kmax = min(s.kmax for s in self._screens)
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
                for i, s in enumerate(self._screens):
                    s.render(self.frame + done, kk, view, add=i > 0)
                done += kk
        self.frame += k
        return out
