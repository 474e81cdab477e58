"""Loop latency: whole + fractional frames, and its estimate from closed-loop telemetry."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from telemetry_tools.control.workspace import work_array
from telemetry_tools.errors import TTError
from telemetry_tools.validation import check_frame_numbers, check_matrices

#: Largest latency (frames) the closed-loop check's latency scan considers.
_MAX_LATENCY = 6.0

# Rows per chunk of the scan's products: the chunk's shifted copies (2 x 8 x 16 rows, ~1.3 MB
# for 632 slopes) stay in cache (16 measured faster than 32 or 64 on this machine).
_CHUNK = 16

# Scanned frames per block of the scan (a multiple of `_CHUNK`): its buffers (Δs, Δ²s, ~5 MB
# each at 632 slopes) are reused block after block.
_ROWS = 1024
# Rows of D c per product (a few blocks' worth, ~21 MB at 632 slopes).
_DC_ROWS = 4 * _ROWS


def split_latency(latency: float) -> tuple[int, float]:
    """``(d, f)`` with ``latency = d + f``, ``d >= 1`` whole frames and ``0 <= f < 1``.

    A fraction within 1e-9 of a whole number is rounded to it, so 2.0000000001 is 2 frames.
    """
    tau = float(latency)
    if not math.isfinite(tau) or tau < 1.0:
        raise TTError(f"loop latency must be a number of frames >= 1 (a real loop cannot use a "
                      f"measurement before it is read out), got {latency!r}")
    d = math.floor(tau + 1e-9)
    f = tau - d
    if abs(f) < 1e-9:
        f = 0.0
    return int(d), float(f)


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

    Accuracy (measured on the bench emulator, 8 000 frames, seeds 4-7, with ``D``): the
    turbulence's slow part is not wholly removed when the screens move smoothly (box motion), which
    biases the estimate by +0.06 ... +0.09 frame at a latency of 1.5, -0.01 ... -0.02 at 2.3 and
    within 0.01 at 3.7; on 3 000 frames the scatter at 2.3 grows to 0.04. (Motion piecewise linear
    in time, the legacy bilinear screens, gave errors within 0.02.) A third difference instead
    of the second halved the bias at 1.5 on box screens but doubled it on bilinear ones, so the
    second difference stays.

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
    R, _ = check_matrices(control_matrix, interaction_matrix, s.shape[1], c.shape[1],
                           product=False)
    if interaction_matrix is None:
        D = np.linalg.pinv(R)
    else:
        D = np.asarray(interaction_matrix, dtype=np.float64)
    fr = check_frame_numbers(frames, s.shape[0])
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
    # Everything below works on rows of `s` and `c`, not on a frame-indexed grid: the window
    # of `back` frames before every scanned frame was recorded, so those frames are the `back`
    # rows before its row. Nothing of the length of the input is formed: the commands seen
    # through the sensor (D c, float64, then their increments in place) and the increments of
    # the slopes are formed block by block (`_ROWS` scanned frames) in reused buffers, with the
    # same float64 operations on the same values as a whole-length array would get. A whole
    # D c array (101 MB at the ingest's 20 000 x 632) was fresh memory, 1.7 s on first touch
    # on this VM. With OpenBLAS here a GEMM's rows did not depend on how many rows one call
    # holds (every element summed over k in the same order), so the sums saw the same bytes
    # and the ingest log's SHA-256 is unchanged; a BLAS that blocks otherwise would move the
    # cost by rounding only (tested to 1e-12 against the grid form).
    if s.dtype not in (np.float32, np.float64):
        s = np.asarray(s, dtype=np.float64)
    row_of = np.full(span, -1, dtype=np.int64)
    row_of[fr - fr[0]] = np.arange(fr.size)
    DT = D.T
    wk: dict[str, np.ndarray] = {}                # this call's work arrays, reused per block
    jmax = Dmax + 1                               # Δ(Dc) is read up to jmax rows back

    def sensor_increments(q0: int, q1: int) -> np.ndarray:
        """Δ(D c) at rows ``q0 … q1 − 1`` (row 0's increment is 0), a work array."""
        p0 = max(q0 - 1, 0)
        cb = work_array(wk, "c", q1 - p0, c.shape[1])
        cb[...] = c[p0:q1]
        dc = np.matmul(cb, DT, out=work_array(wk, "dc", q1 - p0, ns))
        off = q0 - p0                             # 1, or 0 when q0 = 0
        # in place, last rows first, so each row's predecessor is still unchanged when used
        step_rows = 1024
        for hi in range(dc.shape[0], 1, -step_rows):
            lo = max(hi - step_rows, 1)
            dc[lo:hi] -= dc[lo - 1:hi - 1]
        if off == 0:
            dc[0] = 0.0
        return dc[off:]

    win = (0, 0)                                  # rows of Δ(Dc) held in `dcw`
    dcw = np.empty((0, ns))
    ks = np.arange(2, lags + 2)
    h = lags + 3                                  # slope rows before a block its sums reach
    ds_w = np.empty((min(_ROWS, ok.size) + h - 1, ns))
    u_w = np.empty_like(ds_w)
    # S[k] = Σ Δs(t)·u(t−k), C[j, k] = Σ Δ(Dc)(t−j)·u(t−k), j = 1 … Dmax + 1.
    S = np.zeros(ks.size)
    C = np.zeros((Dmax + 2, ks.size))
    # gap-free blocks: G[0] = S, G[j] = C[j] (j >= 1), summed chunk by chunk in two small
    # reused buffers (the chunk's Δs and Δ(Dc) rows at each shift, and its u rows at each lag)
    G = np.zeros((Dmax + 2, ks.size))
    g = np.empty_like(G)
    xw = np.empty((Dmax + 2, _CHUNK * ns))
    yw = np.empty((ks.size, _CHUNK * ns))
    for a in range(0, ok.size, _ROWS):
        r = row_of[ok[a:a + _ROWS]]
        q0, q1 = int(r[0]) - jmax, int(r[-1])     # the Δ(Dc) rows the block reads
        if not (win[0] <= q0 and q1 <= win[1]):
            # the next window: several blocks' rows per product (fewer, larger GEMM calls:
            # 1 031-row calls took 1.6x the CPU of 4 096-row ones here, and each call waits
            # for both BLAS threads, which a loaded machine makes worse)
            # (a block reads jmax rows before its own: _DC_ROWS / _ROWS whole blocks each)
            win = (q0, max(q1, min(q0 + jmax + _DC_ROWS, fr.size)))
            dcw = sensor_increments(*win)
        q0 = win[0]
        dcs = dcw                                 # dcs[i] = Δ(Dc) at row q0 + i
        if r[-1] - r[0] == r.size - 1:
            # gap-free block: Δs(t) = s(t) − s(t − 1) and u(t) = Δs(t) − Δs(t − 1) for the
            # block's rows and the h before them, then shifted row ranges are views
            r0, r1 = int(r[0]), int(r[-1]) + 1
            lo = r0 - h
            nw = r1 - lo - 1
            ds = ds_w[:nw]                        # ds[i] = Δs at row lo + 1 + i
            np.subtract(s[lo + 1:r1], s[lo:r1 - 1], out=ds, dtype=np.float64)
            uu = u_w[:nw - 1]                     # uu[i] = u at row lo + 2 + i
            np.subtract(ds[1:], ds[:-1], out=uu)
            # All (Dmax + 2) x lags sums as one small product per chunk of rows: the shifted
            # copies of a chunk are cache-resident, so the block is read about once instead of
            # once per pair (the vdot form read it 2 x 64 times). Only the summation order
            # differs: results agree with the vdot form to ~1e-14 relative (tested <= 1e-12).
            # `_ROWS` is a multiple of `_CHUNK`, so the chunks (and their order of addition)
            # are those of one gap-free stretch, whatever the block length.
            nrow = r1 - r0
            for c0 in range(0, nrow, _CHUNK):
                c1 = min(c0 + _CHUNK, nrow)
                m = (c1 - c0) * ns
                X, Y = xw[:, :m], yw[:, :m]
                X[0].reshape(c1 - c0, ns)[...] = ds[r0 - lo - 1 + c0:r0 - lo - 1 + c1]
                for j in range(1, Dmax + 2):
                    o = r0 - j - q0
                    X[j].reshape(c1 - c0, ns)[...] = dcs[o + c0:o + c1]
                for i, k in enumerate(ks):
                    o = r0 - int(k) - lo - 2
                    Y[i].reshape(c1 - c0, ns)[...] = uu[o + c0:o + c1]
                np.matmul(X, Y.T, out=g)
                G += g
            continue
        # a block with gaps: rows gathered frame by frame, one dot product per pair
        dsl = [np.subtract(s[r - q], s[r - q - 1], dtype=np.float64) for q in range(lags + 3)]
        A = dsl[0]
        U = [dsl[int(k)] - dsl[int(k) + 1] for k in ks]
        for i, Uk in enumerate(U):
            S[i] += np.vdot(A, Uk)
        for j in range(1, Dmax + 2):
            A = dcs[r - j - q0]
            for i, Uk in enumerate(U):
                C[j, i] += np.vdot(A, Uk)
    S += G[0]
    C[1:] += G[1:]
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
