"""Extruded (infinite) phase screens: exact kriging rows with a stencil, moved by whole fine rows
(box motion) or bilinear interpolation (legacy); bounded memory, seeded.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.optics.turbulence import KOLMOGOROV, von_karman_covariance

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


def generator_state(rng: np.random.Generator) -> np.ndarray:
    """A PCG64 ``Generator``'s exact state as 6 uint64 (state, inc as high/low words, the
    buffered 32 bits): plain numbers for a checkpoint, never a pickle."""
    st = rng.bit_generator.state
    if st.get("bit_generator") != "PCG64":
        raise TTError(f"cannot checkpoint a {st.get('bit_generator')} generator (PCG64 only)")
    mask = (1 << 64) - 1
    s, inc = int(st["state"]["state"]), int(st["state"]["inc"])
    return np.array([s >> 64, s & mask, inc >> 64, inc & mask, int(st["has_uint32"]),
                     int(st["uinteger"])], dtype=np.uint64)


def set_generator_state(rng: np.random.Generator, words: np.ndarray) -> None:
    """Put :func:`generator_state` words back into a PCG64 ``Generator``."""
    w = np.asarray(words)
    if w.shape != (6,) or w.dtype != np.uint64 or rng.bit_generator.state.get(
            "bit_generator") != "PCG64" or int(w[4]) not in (0, 1):
        raise TTError(f"a generator checkpoint is 6 uint64 words of a PCG64 state, got "
                      f"{w.dtype} {w.shape}")
    v = [int(x) for x in w]
    rng.bit_generator.state = {
        "bit_generator": "PCG64",
        "state": {"state": (v[0] << 64) | v[1], "inc": (v[2] << 64) | v[3]},
        "has_uint32": v[4], "uinteger": v[5]}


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
        # Box sums of fine rows, indexed as `buf` (row r of the screen at sbuf[r - bs]): each is
        # formed once, when first needed; consecutive blocks overlap by the pupil's length.
        self.sbuf = np.zeros((self.cap, self.W)) if motion == "box" else np.zeros((0, self.W))
        self.SQ = 0          # box sums formed so far (global index of the next one)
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
    def _make_room(self) -> None:
        # Drop rows neither the stencil nor the pupil will read again (amortised: the buffer is
        # twice what is ever needed at once, so this runs at most every ~cap/2 rows).
        if self.Q - self.bs >= self.cap:
            keep = min(self.Q - self.depth_max, self._keep)
            self.buf[:self.Q - keep] = self.buf[keep - self.bs:self.Q - self.bs]
            if self.SQ > keep:                   # the box sums still to be read move with it
                self.sbuf[:self.SQ - keep] = self.sbuf[keep - self.bs:self.SQ - self.bs]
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
        # The per-row work is three small numpy calls: everything else is kept out of the loop.
        # B xi: normals are drawn, and multiplied by B, in fixed batches of rows, so the stream
        # does not depend on how frames are blocked.
        A, dm, z, zidx, W = self.A, self.depth_max, self._z, self._zidx, self.W
        noise, ni, dot = self._noise, self._ni, np.dot
        buf, flat = self.buf, self.buf.reshape(-1)     # (buf is C-contiguous: flat is a view)
        while self.Q <= q:
            if self.Q - self.bs >= self.cap:
                self._make_room()
            top = self.Q - self.bs
            if ni >= len(noise):
                noise = self.rng.standard_normal((_NOISE_ROWS, W)) @ self.B.T
                ni = 0
            # The last depth_max rows are contiguous: a fixed index picks the stencil from them
            # ("clip": the indices are valid, and it needs no buffered copy of `out`).
            flat[(top - dm) * W:top * W].take(zidx, out=z, mode="clip")
            row = buf[top]
            dot(A, z, out=row)
            row += noise[ni]
            ni += 1
            self.Q += 1
        self._noise, self._ni = noise, ni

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
        b = lo - self.bs
        # Box sums of L consecutive fine rows, added in a fixed order for every row (so the
        # bytes do not depend on where a block starts), formed only for rows not summed before.
        first = max(self.SQ, lo)
        if first <= last:
            fb, nn = first - self.bs, last - first + 1
            S = self.sbuf[fb:fb + nn]
            np.copyto(S, self.buf[fb:fb + nn])
            for t in range(1, L):
                S += self.buf[fb + t:fb + t + nn]
            S *= 1.0 / L
            self.SQ = last + 1
        flat = self.sbuf[b:last - self.bs + 1].reshape(-1)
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

    # -- state -----------------------------------------------------------------------------------
    def state(self) -> dict[str, np.ndarray]:
        """What changes while stepping, as plain arrays (a checkpoint; see :meth:`set_state`).

        Only the live rows are kept: the rows the stencil (the last ``depth_max``) or the pupil
        (from ``_keep``) will read again, and the box sums formed and not yet passed.
        """
        lo = min(self.Q - self.depth_max, self._keep)       # oldest row ever read again
        s_lo = max(self._keep, self.bs)
        sums = self.sbuf[s_lo - self.bs:self.SQ - self.bs] if self.SQ > s_lo \
            else self.sbuf[:0]
        return {
            "counters": np.array([self.bs, self.Q, self.SQ, self._keep, lo, s_lo], np.int64),
            "rows": self.buf[lo - self.bs:self.Q - self.bs].copy(),
            "sums": sums.copy(),
            # the normals drawn (times B) and not used yet: the next rows' noise
            "noise": self._noise[self._ni:].copy(),
            "rng": generator_state(self.rng),
        }

    def set_state(self, state: dict[str, np.ndarray]) -> None:
        """Continue from :meth:`state` of a screen of the same layer (same bytes follow)."""
        try:
            bs, q, sq, keep, lo, s_lo = (int(v) for v in np.asarray(state["counters"]))
            rows = np.asarray(state["rows"], dtype=np.float64)
            sums = np.asarray(state["sums"], dtype=np.float64)
            noise = np.asarray(state["noise"], dtype=np.float64)
            rng = state["rng"]
        except (KeyError, TypeError, ValueError) as exc:
            raise TTError(f"screen checkpoint incomplete or malformed ({exc})") from None
        W = self.W
        ok = (0 <= bs <= lo <= q and lo == min(q - self.depth_max, keep) and q - bs <= self.cap
              and rows.shape == (q - lo, W) and s_lo == max(keep, bs)
              and sums.shape == (max(0, sq - s_lo), W) and sq - bs <= self.cap
              and noise.ndim == 2 and noise.shape[1] == W and noise.shape[0] <= _NOISE_ROWS
              and (self.motion == "box" or sums.shape[0] == 0))
        if not ok:
            raise TTError("screen checkpoint does not fit this layer (its geometry or counters "
                          "differ)")
        self.buf[...] = 0.0
        self.buf[lo - bs:q - bs] = rows
        if self.motion == "box":
            self.sbuf[...] = 0.0
            self.sbuf[s_lo - bs:s_lo - bs + sums.shape[0]] = sums
        self.bs, self.Q, self.SQ, self._keep = bs, q, sq, keep
        self._noise, self._ni = noise.copy(), 0
        set_generator_state(self.rng, rng)

    @property
    def nbytes(self) -> int:
        arrays = [self.buf, self.sbuf, self.A, self.B, self._noise, self._z, self._zidx, self.ib, self.fb, self.c0, self.g, self._pix,
                  self.st_d, self.st_c, self._flat]
        arrays += [m for pair in self._mats.values() for m in pair]
        arrays += [getattr(self, a) for a in ("o", "_box_idx") if hasattr(self, a)]
        return int(sum(a.nbytes for a in arrays))
