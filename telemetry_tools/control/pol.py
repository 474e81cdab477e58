"""Pseudo-open-loop (POL) reconstruction from closed-loop telemetry, and loop-latency estimation.

A closed loop records the slopes ``s(t)`` of the residual wavefront and the commands ``c(t)``
computed from them. With a latency ``τ = d + f`` frames (the loop model of
:mod:`telemetry_tools.control.loop`) the shape on the mirror during exposure ``t`` was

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

import numpy as np

from telemetry_tools.control.latency import split_latency
from telemetry_tools.control.workspace import work_array
from telemetry_tools.errors import TTError
from telemetry_tools.validation import _BLOCK, check_frame_numbers, check_matrices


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
        self.R_, self.K_ = check_matrices(self.control_matrix, self.interaction_matrix, n_s, m)
        self.d_, self.f_ = split_latency(self.latency)
        self._tail_frames = np.empty(0, dtype=np.int64)
        self._tail_cmds = np.empty((0, m))
        self._last = None
        # Work arrays reused block after block (flat; a prefix is a contiguous array): the
        # float64 command history, slopes and products are rewritten, not allocated afresh.
        self._w: dict[str, np.ndarray] = {}
        self._ready = True

    def _work(self, name: str, shape: tuple[int, int]) -> np.ndarray:
        return work_array(self._w, name, *shape)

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
        fr = check_frame_numbers(frames, s.shape[0])
        if fr.size and self._last is not None and fr[0] <= self._last:
            raise TTError(f"frame {fr[0]} comes after frame {self._last}: blocks must be in order")
        if fr.size == 0:
            return fr, np.empty((0, m), dtype=self.dtype)
        self._last = int(fr[-1])
        d, f = self.d_, self.f_
        allf = np.concatenate([self._tail_frames, fr])
        nt = self._tail_frames.size
        allc = self._work("c", (nt + fr.size, m))   # one float64 copy (not a cast, then a concat)
        allc[:nt] = self._tail_cmds
        allc[nt:] = c
        i0 = np.searchsorted(allf, fr - d)
        i0c = np.minimum(i0, allf.size - 1)
        ok = allf[i0c] == fr - d
        if f:
            i1 = np.searchsorted(allf, fr - d - 1)
            i1c = np.minimum(i1, allf.size - 1)
            ok &= allf[i1c] == fr - d - 1
        rows = np.flatnonzero(ok)
        out = np.empty((rows.size, m), dtype=self.dtype)   # returned: always a fresh array
        RT = self.R_.T
        n_s = RT.shape[0]
        for a in range(0, rows.size, _BLOCK):
            r = rows[a:a + _BLOCK]
            nr = r.size
            # consecutive rows (no dropped frame) are views, not gathered copies: the same
            # values in the same layout, so the same products
            ca = _take(allc, i0c[r])
            if f:
                # (1 − f) ca + f c1, the same two roundings, into work arrays
                ca = np.multiply(ca, 1.0 - f, out=self._work("a", (nr, m)))
                ca += np.multiply(_take(allc, i1c[r]), f, out=self._work("b", (nr, m)))
            if self.K_ is not None:
                ca = np.matmul(ca, self.K_.T, out=self._work("k", (nr, m)))
            sr = _take(s, r)
            if sr.dtype != np.float64:
                # the exact float64 values of the slopes (as asarray would give), rewritten
                w = self._work("s", (nr, n_s))
                w[...] = sr
                sr = w
            acc = np.matmul(sr, RT, out=self._work("p", (nr, m)))
            acc += ca
            out[a:a + nr] = acc
        keep = allf >= allf[-1] - d - 1
        self._tail_frames = allf[keep]
        self._tail_cmds = allc[keep]              # a copy (boolean index): allc is reused
        return fr[rows], out


def _take(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``a[idx]`` for increasing row numbers: a view when they are consecutive."""
    if idx.size and idx[-1] - idx[0] == idx.size - 1:
        return a[int(idx[0]):int(idx[-1]) + 1]
    return a[idx]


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
    return rec.step(check_frame_numbers(frames, np.asarray(slopes).shape[0]), slopes, commands)
