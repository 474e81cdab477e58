"""Pseudo-open-loop (POL) reconstruction from closed-loop telemetry, and loop-latency estimation.

A closed loop records the slopes ``s(t)`` of the residual wavefront and the commands ``c(t)``
computed from them. With a latency ``τ = d + f`` frames (the loop model of
:mod:`telemetry_tools.control.closed_loop`) the shape on the mirror during exposure ``t`` was

    ĉ_a(t) = (1 − f) · c(t − d) + f · c(t − d − 1),

and the wavefront the loop was correcting, in actuator space, is

    POL(t) = R s(t) + ĉ_a(t)                  (method "commands", the usual form), or
    POL(t) = R (s(t) + D ĉ_a(t))              (method "slopes", needs the interaction matrix D;
                                               exact when R D ≠ I, e.g. for a regularised R).

Frames may be missing (dropped by the recorder): ``POL(t)`` exists only when frames ``t``,
``t − d`` (and ``t − d − 1`` when ``f > 0``) were all recorded, so a gap of ``g`` frames leaves a
POL gap of ``g + d`` (or ``g + d + 1``) frames. Everything takes explicit frame numbers.

The latency is estimated by scanning it (as cacao's latency probe scans time offsets), with
a criterion built on the loop's own noise: at the true latency the pseudo-open-loop slopes
``s(t) + D ĉ_a(t)`` no longer correlate with the past high-passed slopes, at a wrong one they keep a
copy of the command increments (see :func:`estimate_latency`). The cost is an exact quadratic in
``f`` for each whole ``d``, so the minimum is found in closed form, not on a grid.

:class:`DMMetric` converts actuator-space vectors to nm RMS over the pupil (piston removed)
through the influence functions, and to modal coefficients whose Euclidean norm is that RMS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from telemetry_tools.control.closed_loop import split_latency
from telemetry_tools.errors import TTError

_BLOCK = 8192


def _check_frames(frames: np.ndarray | None, T: int, what: str = "frames") -> np.ndarray:
    if frames is None:
        return np.arange(T, dtype=np.int64)
    f = np.asarray(frames)
    if f.ndim != 1 or f.shape[0] != T:
        raise TTError(f"{what} must be one frame number per row ({T}), got shape {f.shape}")
    if f.dtype.kind == "f":
        if not np.all(np.isfinite(f)) or np.any(f != np.round(f)):
            raise TTError(f"{what} must be whole numbers; got fractional or non-finite values")
    f = f.astype(np.int64)
    if T > 1 and np.any(np.diff(f) <= 0):
        raise TTError(f"{what} must increase strictly (one row per frame, in order); sort the "
                      "telemetry by frame counter and drop duplicates")
    return f


def _check_matrices(control_matrix, interaction_matrix, n_s: int, m: int,
                    product: bool = True):
    """``R`` as float64 and ``K = R D`` (None without ``D``, or when ``product`` is false),
    after checking both shapes against the telemetry."""
    R = np.asarray(control_matrix, dtype=np.float64)
    if R.shape != (m, n_s):
        raise TTError(f"control matrix has shape {R.shape} but the telemetry has {n_s} slopes and "
                      f"{m} commands per frame; it must be ({m}, {n_s})")
    K = None
    if interaction_matrix is not None:
        D = np.asarray(interaction_matrix, dtype=np.float64)
        if D.shape != (n_s, m):
            raise TTError(f"interaction matrix has shape {D.shape}; it must be ({n_s}, {m}) "
                          "(slopes, actuators)")
        K = R @ D if product else None
    return R, K


class POLReconstructor:
    """Streaming POL reconstruction, block by block (explicit stepping object).

    Keeps the commands of the last ``d + 1`` recorded frames between blocks, so the result does
    not depend on how the telemetry is cut into blocks.

    Parameters
    ----------
    control_matrix : array (m, n_s)
        The loop's reconstructor ``R``.
    latency : float
        Loop latency in frames (``>= 1``, possibly fractional).
    interaction_matrix : array (n_s, m), optional
        Use the "slopes" method ``R (s + D ĉ_a)``.
    dtype : numpy dtype
        Output dtype (accumulation is float64).
    """

    def __init__(self, control_matrix: np.ndarray, latency: float,
                 interaction_matrix: np.ndarray | None = None, dtype=np.float32) -> None:
        self.control_matrix = control_matrix
        self.latency = latency
        self.interaction_matrix = interaction_matrix
        self.dtype = dtype
        self._ready = False

    def _setup(self, n_s: int, m: int) -> None:
        self.R_, self.K_ = _check_matrices(self.control_matrix, self.interaction_matrix, n_s, m)
        self.d_, self.f_ = split_latency(self.latency)
        self._tail_frames = np.empty(0, dtype=np.int64)
        self._tail_cmds = np.empty((0, m))
        self._last = None
        self._ready = True

    def step(self, frames: np.ndarray, slopes: np.ndarray,
             commands: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """POL for the frames of this block that have the command history they need.

        Returns ``(frames_out (k,), pol (k, m))``.
        """
        s = np.asarray(slopes)
        c = np.asarray(commands)
        if s.ndim != 2 or c.ndim != 2 or s.shape[0] != c.shape[0]:
            raise TTError(f"slopes {s.shape} and commands {c.shape} must be (frames, values) "
                          "arrays with one row per frame each")
        if not self._ready:
            self._setup(s.shape[1], c.shape[1])
        m = self.R_.shape[0]
        if c.shape[1] != m or s.shape[1] != self.R_.shape[1]:
            raise TTError(f"block has {s.shape[1]} slopes and {c.shape[1]} commands per frame; "
                          f"the stream started with {self.R_.shape[1]} and {m}")
        fr = _check_frames(frames, s.shape[0])
        if fr.size and self._last is not None and fr[0] <= self._last:
            raise TTError(f"frame {fr[0]} comes after frame {self._last}: blocks must be in order")
        if fr.size == 0:
            return fr, np.empty((0, m), dtype=self.dtype)
        self._last = int(fr[-1])
        d, f = self.d_, self.f_
        allf = np.concatenate([self._tail_frames, fr])
        allc = np.concatenate([self._tail_cmds, np.asarray(c, dtype=np.float64)])
        i0 = np.searchsorted(allf, fr - d)
        i0c = np.minimum(i0, allf.size - 1)
        ok = allf[i0c] == fr - d
        if f:
            i1 = np.searchsorted(allf, fr - d - 1)
            i1c = np.minimum(i1, allf.size - 1)
            ok &= allf[i1c] == fr - d - 1
        rows = np.flatnonzero(ok)
        out = np.empty((rows.size, m), dtype=self.dtype)
        RT = self.R_.T
        for a in range(0, rows.size, _BLOCK):
            r = rows[a:a + _BLOCK]
            ca = allc[i0c[r]]
            if f:
                ca = (1.0 - f) * ca + f * allc[i1c[r]]
            if self.K_ is not None:
                ca = ca @ self.K_.T
            acc = np.asarray(s[r], dtype=np.float64) @ RT
            acc += ca
            out[a:a + r.size] = acc
        keep = allf >= allf[-1] - d - 1
        self._tail_frames = allf[keep]
        self._tail_cmds = allc[keep]
        return fr[rows], out


def reconstruct(slopes: np.ndarray, commands: np.ndarray, control_matrix: np.ndarray,
                latency: float, *, frames: np.ndarray | None = None,
                interaction_matrix: np.ndarray | None = None,
                dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
    """POL of a whole recording: ``(frames_out (k,), pol (k, m))`` (see the module docstring).

    Parameters
    ----------
    slopes : array (T, n_s)
        Recorded WFS measurements, one row per recorded frame.
    commands : array (T, m)
        Commands computed from those measurements, same rows.
    control_matrix : array (m, n_s)
    latency : float
        Frames, ``>= 1``, possibly fractional (e.g. from :func:`estimate_latency`).
    frames : array (T,), optional
        Frame numbers of the rows (default ``0 … T − 1``); gaps are dropped frames.
    interaction_matrix : array (n_s, m), optional
        Use the "slopes" method.
    """
    rec = POLReconstructor(control_matrix, latency, interaction_matrix, dtype)
    return rec.step(_check_frames(frames, np.asarray(slopes).shape[0]), slopes, commands)


@dataclass
class LatencyEstimate:
    """Result of :func:`estimate_latency`."""

    latency: float
    """Latency (frames) with the smallest cost."""
    cost: float
    """The cost there (sum of squared increment correlations, slope units⁴; 0 is perfect)."""
    taus: np.ndarray
    """Latencies of the reported scan curve."""
    costs: np.ndarray
    """Cost at each of ``taus`` (exact, from the per-``d`` quadratics)."""
    frames_used: int
    """Frame pairs that entered the scan."""

    def contrast(self) -> float:
        """Smallest cost one frame either side of the minimum over the minimum (>> 1: sharp)."""
        near = [float(np.interp(t, self.taus, self.costs))
                for t in (self.latency - 1.0, self.latency + 1.0)
                if self.taus[0] - 1e-9 <= t <= self.taus[-1] + 1e-9]
        if not near:
            return float("nan")
        return float(min(near) / self.cost) if self.cost > 0 else float("inf")


def estimate_latency(slopes: np.ndarray, commands: np.ndarray, control_matrix: np.ndarray, *,
                     frames: np.ndarray | None = None, max_latency: float = 6.0,
                     interaction_matrix: np.ndarray | None = None, max_frames: int = 20_000,
                     step: float = 0.05, lags: int = 8) -> LatencyEstimate:
    """Scan the loop latency in ``[1, max_latency]`` frames and return the best one.

    Criterion (in slope space, where the measurement noise is white): the pseudo-open-loop
    slopes ``y_τ(t) = s(t) + D ĉ_a,τ(t)`` are, at the true latency, ``D x(t) + n(t)``: turbulence
    plus fresh noise, so their increments carry nothing of the loop's past. At a wrong latency
    they keep a copy of the command increments, which the loop computed from earlier slopes. The
    cost is ``Σ_k (mean_t Δy_τ(t) · Δ²s(t − k))²`` over ``k = 2 … lags + 1``: zero at the true
    latency up to the turbulence's slow part (the second difference removes it). The noise of
    frame ``t − 1`` never pairs with itself (``k >= 2``), so unlike the variance of the POL
    increments this is unbiased however noisy the sensor is. For each whole ``d`` the cost is an
    exact quadratic in the fraction ``f``, so the minimum is found in closed form.

    Parameters
    ----------
    slopes, commands, control_matrix, frames
        As for :func:`reconstruct`.
    interaction_matrix : array (n_s, m), optional
        ``D``; default the pseudo-inverse of the control matrix.
    max_latency : float
        Largest latency considered (frames).
    max_frames : int
        Use at most this many leading frames (20 000 pin the latency to ~0.01 frame).
    step : float
        Spacing of the reported scan curve (the minimum itself is exact).
    lags : int
        Past frames the increments are correlated with.

    Only frames whose whole window (``max_latency + lags + 4`` frames back) was recorded enter
    the sums, so dropped frames never enter a difference.
    """
    s = np.asarray(slopes)
    c = np.asarray(commands)
    if s.ndim != 2 or c.ndim != 2 or s.shape[0] != c.shape[0]:
        raise TTError(f"slopes {s.shape} and commands {c.shape} must be (frames, values) arrays "
                      "with the same number of rows")
    R, _ = _check_matrices(control_matrix, interaction_matrix, s.shape[1], c.shape[1],
                           product=False)
    if interaction_matrix is None:
        D = np.linalg.pinv(R)
    else:
        D = np.asarray(interaction_matrix, dtype=np.float64)
    fr = _check_frames(frames, s.shape[0])
    Dmax = int(math.floor(float(max_latency)))
    if Dmax < 1:
        raise TTError(f"max_latency must be >= 1 frame, got {max_latency!r}")
    lags = int(lags)
    if lags < 1:
        raise TTError(f"lags must be >= 1, got {lags}")
    fr = fr[:max_frames]
    s, c = s[:fr.size], c[:fr.size]
    if fr.size == 0:
        raise TTError("no frames to estimate the latency from")
    span = int(fr[-1] - fr[0] + 1)
    present = np.zeros(span, dtype=bool)
    present[fr - fr[0]] = True
    ns = s.shape[1]
    # Dense grids indexed by frame (missing rows stay zero and are never used: see `ok`).
    sg = np.zeros((span, ns))
    cg = np.zeros((span, ns))                    # commands seen through the sensor, D c
    for a in range(0, fr.size, _BLOCK):
        idx = fr[a:a + _BLOCK] - fr[0]
        sg[idx] = s[a:a + _BLOCK]
        cg[idx] = np.asarray(c[a:a + _BLOCK], dtype=np.float64) @ D.T
    ds = np.zeros_like(sg)
    ds[1:] = sg[1:] - sg[:-1]                    # Δs(t)
    dcs = np.zeros_like(cg)
    dcs[1:] = cg[1:] - cg[:-1]                   # Δ(Dc)(t)
    u = np.zeros_like(ds)
    u[1:] = ds[1:] - ds[:-1]                     # Δ²s(t)
    del sg, cg
    back = max(Dmax + 2, lags + 3)               # oldest frame a sum reaches
    if span <= back:
        raise TTError(f"only {span} frames; the latency scan up to {max_latency} frames needs "
                      f"more than {back}")
    run = np.convolve(present.astype(np.int64), np.ones(back + 1, dtype=np.int64), "full")[:span]
    ok = np.flatnonzero(run == back + 1)
    ok = ok[ok >= back]
    if ok.size < 16:
        raise TTError(f"only {ok.size} frames have {back} recorded frames before them; the "
                      "latency scan needs a longer gap-free stretch")
    ks = np.arange(2, lags + 2)
    # S[k] = Σ Δs(t)·u(t−k), C[j, k] = Σ Δ(Dc)(t−j)·u(t−k), j = 1 … Dmax + 1.
    S = np.zeros(ks.size)
    C = np.zeros((Dmax + 2, ks.size))
    for a in range(0, ok.size, _BLOCK):
        t = ok[a:a + _BLOCK]
        U = [u[t - k] for k in ks]
        A = ds[t]
        for i, Uk in enumerate(U):
            S[i] += np.vdot(A, Uk)
        for j in range(1, Dmax + 2):
            A = dcs[t - j]
            for i, Uk in enumerate(U):
                C[j, i] += np.vdot(A, Uk)
    n = float(ok.size)
    S /= n
    C /= n
    quads = []                                    # (d, aa, ab, bb): cost(f) = aa + 2f ab + f² bb
    for d in range(1, Dmax + 1):
        av = S + C[d]
        bv = C[d + 1] - C[d]
        quads.append((d, float(av @ av), float(av @ bv), float(bv @ bv)))
    best = (math.inf, 1.0)
    for d, aa, ab, bb in quads:
        fmax = 1.0 if d < Dmax else 0.0
        fopt = min(max(-ab / bb, 0.0), fmax) if bb > 0 else 0.0
        for fcand in (0.0, fopt, fmax):
            v = aa + 2 * fcand * ab + fcand * fcand * bb
            if v < best[0]:
                best = (v, d + fcand)
    taus = np.arange(1.0, Dmax + 1e-9, step)
    costs = np.empty_like(taus)
    for i, tau in enumerate(taus):
        d = min(int(math.floor(tau + 1e-9)), Dmax)
        f = tau - d
        _, aa, ab, bb = quads[d - 1]
        costs[i] = aa + 2 * f * ab + f * f * bb
    lat = float(best[1])
    if abs(lat - round(lat)) < 1e-9:
        lat = float(round(lat))
    return LatencyEstimate(latency=lat, cost=float(best[0]), taus=taus, costs=costs,
                           frames_used=int(ok.size))


SUPPORT_REL = 1e-2
"""A point is on the mirror's support when some actuator moves it by at least this fraction of
the largest influence-function value (zonal influence functions: exactly their non-zero points)."""


def influence_support(influence_functions: np.ndarray, rel: float = SUPPORT_REL) -> np.ndarray:
    """Points some actuator reaches: ``max_j |IF_j| >= rel · max |IF|``, bool of one map's shape.

    Used as the pupil of DM vectors when the log has no pupil mask, so that points no actuator
    reaches do not dilute the RMS (they would lower it by ``sqrt(support / grid)``).
    """
    IF = np.asarray(influence_functions)  # noqa: N806
    if IF.ndim < 2 or IF.shape[0] == 0:
        raise TTError(f"influence functions must be (actuators, ny, nx) or (actuators, points), "
                      f"got shape {IF.shape}")
    peak = np.max(np.abs(IF), axis=0)
    top = float(peak.max())
    if not np.isfinite(top) or top <= 0:
        raise TTError("the influence functions are all zero or not finite; the log's "
                      "influence_functions.npy cannot define a pupil")
    return peak >= rel * top


class MirrorSurfaces:
    """Actuator vectors → the surfaces they make on the pupil grid, ``(k, ny, nx)`` float32.

    The influence functions over the pupil are gathered and cast once, not per block.

    Parameters
    ----------
    influence_functions : array (m, ny, nx)
        Surface (OPD, nm) per unit command of each actuator.
    mask : bool array (ny, nx), optional
        Valid pupil points; default all.
    outside : float
        Value off the pupil (NaN for display, 0 for a recorded map).
    """

    def __init__(self, influence_functions: np.ndarray, mask: np.ndarray | None = None,
                 outside: float = float("nan")) -> None:
        IF = np.asarray(influence_functions)  # noqa: N806
        if IF.ndim != 3:
            raise TTError(f"influence functions must be (actuators, ny, nx), got {IF.shape}")
        self.shape = IF.shape[1:]
        flat = IF.reshape(IF.shape[0], -1)
        self.mask = np.ones(flat.shape[1], bool) if mask is None else \
            np.asarray(mask, bool).reshape(-1)
        if self.mask.size != flat.shape[1]:
            raise TTError(f"pupil mask has {self.mask.size} points but the influence functions "
                          f"have {flat.shape[1]}; use the mask of the same grid")
        self.flat_ = np.ascontiguousarray(flat[:, self.mask], dtype=np.float32)
        self.outside = outside

    def __call__(self, c: np.ndarray) -> np.ndarray:
        c = np.atleast_2d(np.asarray(c, dtype=np.float32))
        out = np.full((c.shape[0], self.mask.size), self.outside, dtype=np.float32)
        out[:, self.mask] = c @ self.flat_
        return out.reshape(-1, *self.shape)


class DMMetric:
    """Actuator space → nm on the pupil, through the influence functions.

    ``rms_nm(c)`` is the RMS over the valid pupil points of ``Σ_j c_j IF_j`` (piston removed by
    default); ``to_modes(c)`` gives coefficients ``b`` with ``‖b‖₂ = rms_nm(c)`` (an orthonormal
    modal basis of the DM over the pupil, scaled to nm), so replay can score in modal space with
    a plain Euclidean norm. Note: score modal coefficients with ``‖b‖``, not with a mean over
    coefficients (``metrics.rms`` of ``b * sqrt(m)`` with ``remove_piston=False`` is the same).

    Parameters
    ----------
    influence_functions : array (m, ny, nx) or (m, N)
        Surface (OPD, nm) per unit command of each actuator.
    mask : bool array (ny, nx) or (N,), optional
        Valid pupil points; default all points.
    remove_piston : bool
        Remove the pupil mean before the RMS.
    """

    def __init__(self, influence_functions: np.ndarray, mask: np.ndarray | None = None,
                 remove_piston: bool = True) -> None:
        IF = np.asarray(influence_functions, dtype=np.float64)
        m = IF.shape[0]
        IF = IF.reshape(m, -1)
        if mask is not None:
            mk = np.asarray(mask, dtype=bool).ravel()
            if mk.size != IF.shape[1]:
                raise TTError(f"pupil mask has {mk.size} points but the influence functions have "
                              f"{IF.shape[1]}; use the mask of the same grid")
            IF = IF[:, mk]
        N = IF.shape[1]
        if N == 0:
            raise TTError("no valid pupil points for the influence functions")
        F = IF.T                                   # (N, m)
        if remove_piston:
            F = F - F.mean(axis=0, keepdims=True)
        Q = F.T @ F / N
        w, U = np.linalg.eigh(Q)
        w = np.clip(w, 0.0, None)
        self.n_actuators = m
        self.n_points = N
        self.gram_ = Q
        self.modes_ = U * np.sqrt(w)               # (m, m): b = c @ modes_

    def to_modes(self, c: np.ndarray) -> np.ndarray:
        """Modal coefficients in nm, ``(k, m)``; ``‖b‖`` is the pupil RMS."""
        c = np.asarray(c)
        if c.shape[-1] != self.n_actuators:
            raise TTError(f"vectors have {c.shape[-1]} values but the DM has {self.n_actuators} "
                          "actuators")
        return np.asarray(c, dtype=np.float64) @ self.modes_

    def rms_nm(self, c: np.ndarray) -> np.ndarray:
        """Per-frame RMS over the pupil in nm of actuator-space vectors ``(k, m)`` → ``(k,)``."""
        c = np.atleast_2d(np.asarray(c))
        out = np.empty(c.shape[0])
        for a in range(0, c.shape[0], _BLOCK):
            b = self.to_modes(c[a:a + _BLOCK])
            out[a:a + b.shape[0]] = np.sqrt(np.einsum("ij,ij->i", b, b))
        return out
