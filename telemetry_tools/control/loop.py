"""The closed-loop model with fractional latency and its controllers (integrator, EOF)."""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from telemetry_tools.blas import eigh_one_thread
from telemetry_tools.control.baselines import _check_gain_leak, integrator_step
from telemetry_tools.control.latency import split_latency
from telemetry_tools.control.workspace import work_array
from telemetry_tools.errors import TTError


class Controller(Protocol):
    """What the loop asks of a controller, once per frame."""

    def reset(self, m: int) -> None:
        """Forget all state; ``m`` actuators."""

    def update(self, r: np.ndarray, applied: np.ndarray) -> np.ndarray:
        """Command ``c(t)`` from the reconstruction ``r(t)`` and the shape ``c_a(t)`` on the mirror.

        Must return an array the loop may keep (not a buffer the controller reuses).
        """


class IntegratorController:
    """``c(t) = (1 − leak) c(t − 1) + gain · r(t)``: the classic AO integrator.

    The update is :func:`~telemetry_tools.control.baselines.integrator_step`, the one the replay
    baseline :class:`~telemetry_tools.control.baselines.Integrator` runs: with ``latency = lag``
    and ``R D = I`` the two give identical residuals (the baselines module docstring says why).

    Parameters
    ----------
    gain : float
        Loop gain (0.2 on the SEAL-like bench).
    leak : float
        Fraction of the previous command forgotten each frame, in [0, 1].
    """

    def __init__(self, gain: float = 0.2, leak: float = 0.0) -> None:
        self.gain = gain
        self.leak = leak

    def _check(self) -> tuple[float, float]:
        return _check_gain_leak(self.gain, self.leak)

    def reset(self, m: int) -> None:
        self._gl = self._check()  # checked once per run, not on every frame
        self.c_ = np.zeros(m)

    def prime(self, last_command: np.ndarray) -> None:
        """Continue from a loop whose last command was ``last_command``."""
        self._gl = self._check()
        self.c_ = np.array(last_command, dtype=np.float64)

    def update(self, r: np.ndarray, applied: np.ndarray) -> np.ndarray:
        g, leak = self._gl
        c = integrator_step(self.c_, r, g, 1.0 - leak, np.empty_like(self.c_))
        self.c_ = c
        return c


class PredictiveController:
    """Command = a linear prediction of the pseudo-open-loop (POL) wavefront ``lag`` frames ahead.

    Each frame the controller rebuilds ``POL(t) = r(t) + ĉ_a(t)``, the reconstruction plus the shape
    it believes is on the mirror (from its own command history and ``latency``, as
    :mod:`telemetry_tools.control.pol` does offline), keeps the last ``n`` of them and applies
    ``filter_ @ [POL(t), POL(t − 1), …, POL(t − n + 1)]``.

    Parameters
    ----------
    filter_ : array (m, m * n)
        Prediction filter, columns grouped newest frame first (the layout of ``EOF.filter_``).
    n : int
        History length.
    latency : float, optional
        Latency the controller assumes for ``ĉ_a``; ``None`` uses the true shape on the mirror.
    mix : float
        Fraction of the prediction in the command; the rest is an integrator on ``r(t)`` with
        ``gain`` (``mix = 1``: pure prediction).
    gain : float
        Integrator gain used for the ``1 − mix`` part.
    dtype : numpy dtype
        Precision of the filter product (float64 default). ``float32`` reads half the bytes
        per frame (the product is memory-bound on the filter); the POL history, commands and
        the rest of the loop stay float64. The closed-loop check uses it with a tested bound.
    """

    def __init__(self, filter_: np.ndarray, n: int, latency: float | None = None,
                 mix: float = 1.0, gain: float = 0.2, dtype: type = np.float64) -> None:
        self.filter_ = filter_
        self.n = n
        self.latency = latency
        self.mix = mix
        self.gain = gain
        self.dtype = dtype

    def reset(self, m: int) -> None:
        F = np.ascontiguousarray(self.filter_, dtype=self.dtype)
        if F.dtype not in (np.float64, np.float32):
            raise TTError(f"the filter product runs in float64 or float32, not {F.dtype}")
        n = int(self.n)
        if F.shape != (m, m * n):
            raise TTError(f"prediction filter has shape {F.shape} but a loop with {m} actuators and "
                          f"history {n} needs ({m}, {m * n}); train it on this loop's POL data")
        if not 0.0 <= float(self.mix) <= 1.0:
            raise TTError(f"mix must be between 0 and 1, got {self.mix!r}")
        self._F = F
        self._blocks = None                       # run_predictive's layout, made on first use
        self._m, self._n = m, n
        self._lat = None if self.latency is None else split_latency(self.latency)
        depth = 2 if self._lat is None else self._lat[0] + 1
        # Own commands, newest first: cmd_[j] = c(t − 1 − j).
        self.cmd_ = np.zeros((depth, m))
        # POL history newest first, stored twice over so every window is one contiguous slice.
        self._h = np.zeros(2 * m * n)
        self._pos = 0
        self._filled = 0
        self.c_ = np.zeros(m)

    def prime(self, pol_history: np.ndarray, commands: np.ndarray) -> None:
        """Continue a run: past POL frames ``(k, m)`` and past commands ``(j, m)``, oldest first."""
        for p in np.asarray(pol_history, dtype=np.float64)[-self._n:]:
            self._push(p)
        c = np.asarray(commands, dtype=np.float64)[::-1][:self.cmd_.shape[0]]
        self.cmd_[:c.shape[0]] = c
        if c.shape[0]:
            self.c_ = c[0].copy()

    def _push(self, p: np.ndarray) -> None:
        m, n = self._m, self._n
        self._pos = (self._pos - 1) % n
        i = self._pos * m
        self._h[i:i + m] = p
        self._h[i + m * n:i + m * n + m] = p
        self._filled = min(self._filled + 1, n)

    def update(self, r: np.ndarray, applied: np.ndarray) -> np.ndarray:
        if self._lat is None:
            ca = applied
        else:
            d, f = self._lat
            h = self.cmd_
            ca = (1.0 - f) * h[d - 1] + f * h[d] if f else h[d - 1]
        pol = r + ca
        self._push(pol)
        if self._filled < self._n:
            # Not enough history yet: hold the latest POL (the "no prediction" command).
            pred = pol
        else:
            i = self._pos * self._m
            h = self._h[i:i + self._m * self._n]
            if self._F.dtype == np.float64:
                pred = self._F @ h
            else:
                pred = (self._F @ h.astype(self._F.dtype)).astype(np.float64)
        mix = float(self.mix)
        if mix == 1.0:
            c = pred
        else:
            c = mix * pred + (1.0 - mix) * (self.c_ + float(self.gain) * r)
        self.c_ = c
        self.cmd_[1:] = self.cmd_[:-1]
        self.cmd_[0] = c
        return c


def _filter_blocks(F: np.ndarray, m: int, n: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """The filter ``(m, m·n)`` (history blocks newest first) with its blocks oldest first, so
    a window of oldest-first POL rows (a contiguous slice) is a history, and the same as
    ``n`` separate contiguous ``(m, m)`` blocks.

    :meth:`ClosedLoop.run_predictive` forms the ``q`` predictions of a step as one
    ``q``-column product per block (block ``i`` times POL rows ``i … i + q − 1``), reading the
    filter once per ``q`` frames. One ``q``-column product with the whole filter is no faster
    than ``q`` mat-vecs (OpenBLAS packs the large operand first); with the ``(m, m)`` blocks
    it is (measured on one thread, m = 448, n = 5, float32: 0.08-0.10 against 0.15-0.16 ms a
    frame at q = 2; float64 0.17 against 0.33). The sum over the blocks is grouped
    differently from one mat-vec: equal to rounding.
    """
    Fr = np.ascontiguousarray(F.reshape(m, n, m)[:, ::-1, :].reshape(m, n * m))
    return Fr, [np.ascontiguousarray(Fr[:, i * m:(i + 1) * m]) for i in range(n)]


@dataclass
class LoopBlock:
    """Streams of ``k`` frames of a closed-loop run (float64)."""

    commands: np.ndarray
    """``c(t)`` computed from exposure ``t``, (k, m)."""
    _applied: object
    slopes: np.ndarray | None = None
    """``s(t) = D (x(t) − c_a(t)) + n(t)``, (k, n_s), when the run was given ``x`` and ``n``."""

    @property
    def applied(self) -> np.ndarray:
        """``c_a(t)`` on the mirror during exposure ``t``, (k, m) (computed on first access)."""
        if isinstance(self._applied, _Lazy):
            self._applied = self._applied()
        return self._applied


class _Lazy:
    """Actuator-space ``applied`` computed only if someone reads it (saves a product).

    Holds the block's modal commands (``full``, the ``d + 1`` in flight first), a buffer of the
    loop's pool: it goes back to the pool once ``applied`` is formed or the block is dropped,
    so the next block writes into pages already touched instead of fresh ones.
    """

    def __init__(self, full: np.ndarray, k: int, f: float, V: np.ndarray,
                 pool: list[np.ndarray], buf: np.ndarray) -> None:
        self.full, self.k, self.f, self.V = full, k, f, V
        self._pool, self._buf = pool, buf

    def _release(self) -> None:
        buf, self._buf, self.full = self._buf, None, None
        if buf is not None:
            self._pool.append(buf)

    def __call__(self) -> np.ndarray:
        full, k, f = self.full, self.k, self.f
        # The same operations as the loop's residual (bit for bit).
        if f:
            appT = (1.0 - f) * full[:, 1:k + 1]
            appT += f * full[:, 0:k]
        else:
            appT = full[:, 1:k + 1]
        out = appT.T @ self.V.T
        self._release()
        return out

    def __del__(self) -> None:
        self._release()


class ClosedLoop:
    """The loop recursion as an explicit stepping object (state: the last ``d + 1`` commands).

    Parameters
    ----------
    interaction_matrix : array (n_s, m)
        Slopes per unit command (``D``).
    control_matrix : array (m, n_s)
        Reconstructor (``R``).
    latency : float
        Frames from exposure to command, possibly fractional (see the module docstring).
    modes : tuple (V, mu), optional
        Orthonormal ``V`` with ``R D = V diag(mu) Vᵀ``; found automatically for a Tikhonov ``R``.
        Enables the fast mode-by-mode path for :class:`IntegratorController`.
    """

    def __init__(self, interaction_matrix: np.ndarray, control_matrix: np.ndarray,
                 latency: float = 2.0, modes: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        D = np.asarray(interaction_matrix, dtype=np.float64)
        R = np.asarray(control_matrix, dtype=np.float64)
        if D.ndim != 2 or R.ndim != 2 or R.shape != (D.shape[1], D.shape[0]):
            raise TTError(f"control matrix {R.shape} does not match interaction matrix {D.shape}: "
                          "it must be (actuators, slopes) for a (slopes, actuators) interaction "
                          "matrix")
        self.D = D
        self.R = R
        self.M = R @ D
        self.m = D.shape[1]
        self.d, self.f = split_latency(latency)
        self.latency = float(latency)
        self.V, self.mu = self._find_modes(modes)
        if self.V is not None:
            self._VR = self.V.T @ R               # noise → modal reconstruction
            self._DV = D @ self.V                 # modal residual → slopes
        self.reset()

    def _find_modes(self, modes):
        m = self.m
        if modes is not None:
            V = np.asarray(modes[0], dtype=np.float64)
            mu = np.asarray(modes[1], dtype=np.float64)
        else:
            # A Tikhonov (or truncated-SVD) reconstructor makes R D diagonal in the eigenbasis of
            # DᵀD; anything else falls back to the general path.
            _, V = eigh_one_thread(self.D.T @ self.D)
            mu = np.einsum("ij,ij->j", V, self.M @ V)
        if V.shape != (m, m) or mu.shape != (m,):
            return None, None
        ortho = np.abs(V.T @ V - np.eye(m)).max()
        off = np.abs(V.T @ self.M @ V - np.diag(mu)).max()
        if ortho > 1e-8 or off > 1e-8 * max(1.0, np.abs(mu).max()):
            return None, None
        return V, mu

    @property
    def has_modes(self) -> bool:
        """Whether the fast integrator path is available."""
        return self.V is not None

    def reset(self) -> None:
        """Flat mirror, no commands in flight."""
        # hist_[j] = c(t − 1 − j) for the next frame t (j = 0 … d): newest first.
        self.hist_ = np.zeros((self.d + 1, self.m))
        self._new_work()

    def _new_work(self) -> None:
        # Work arrays of the modal integrator, reused block after block (flat, so a shorter
        # block uses a contiguous prefix): on a VM first touch of fresh pages costs more than
        # the arithmetic. ``_pool`` holds free modal-command buffers (a block's lazy ``applied``
        # keeps its own until it is formed or dropped).
        self._w: dict[str, np.ndarray] = {}
        self._pool: list[np.ndarray] = []

    def applied_from_history(self) -> np.ndarray:
        """``c_a`` for the next frame from the commands in flight."""
        d, f = self.d, self.f
        h = self.hist_
        return (1.0 - f) * h[d - 1] + f * h[d] if f else h[d - 1].copy()

    @staticmethod
    def _ready(controller: Controller, m: int) -> None:
        if not getattr(controller, "_tt_ready", False):
            controller.reset(m)
            controller._tt_ready = True

    def run(self, y: np.ndarray, controller: Controller,
            on_frame: Callable[[int, np.ndarray, np.ndarray], None] | None = None) -> LoopBlock:
        """Advance ``k`` frames given the reconstructed disturbance ``y (k, m) = R (D x + n)``.

        General path: one ``M c_a`` mat-vec and one controller update per frame. The controller
        keeps its state between calls (it is reset the first time it is used).
        """
        y = np.asarray(y, dtype=np.float64)
        if y.ndim != 2 or y.shape[1] != self.m:
            raise TTError(f"disturbance has shape {y.shape}, expected (frames, {self.m})")
        self._ready(controller, self.m)
        k, m = y.shape
        d, f = self.d, self.f
        cmd = np.empty((k, m))
        app = np.empty((k, m))
        h = self.hist_
        M = self.M
        for j in range(k):
            ca = (1.0 - f) * h[d - 1] + f * h[d] if f else h[d - 1]
            r = y[j] - M @ ca
            c = controller.update(r, ca)
            app[j] = ca
            cmd[j] = c
            h[1:] = h[:-1]
            h[0] = c
            if on_frame is not None:
                on_frame(j, r, c)
        return LoopBlock(commands=cmd, _applied=app)

    def run_predictive(self, y: np.ndarray, controller: PredictiveController) -> LoopBlock:
        """:meth:`run` for a :class:`PredictiveController`, ``q`` frames per step.

        With a latency of ``d`` whole frames, the shapes on the mirror during frames
        ``t … t + d − 1`` are all made of commands issued before ``t``, so their reconstructions
        and POL frames are formed together (one ``q``-row product with ``M``, ``q = d``, capped
        by the whole frames of the controller's own latency when it has one); each history is
        a view of one POL buffer (no ring buffer copies), and the ``q`` predictions of a step
        are one ``q``-column product per ``(m, m)`` history block of the filter (in the
        controller's ``dtype``), so the filter is read once per ``q`` frames. The same
        recursion as :meth:`run` (equal to
        rounding), and loop and controller are left as :meth:`run` leaves them, so either
        method may continue the run.
        """
        y = np.asarray(y, dtype=np.float64)
        if y.ndim != 2 or y.shape[1] != self.m:
            raise TTError(f"disturbance has shape {y.shape}, expected (frames, {self.m})")
        ctl = controller
        self._ready(ctl, self.m)
        k, m = y.shape
        d, f = self.d, self.f
        n = ctl._n
        q = max(1, d)
        if ctl._lat is not None:
            q = max(1, min(q, ctl._lat[0]))
        # Until the controller has n POL frames it holds; run those frames one by one.
        j0 = min(k, max(0, n - ctl._filled))
        if j0 == k:
            return self.run(y, ctl)
        head = self.run(y[:j0], ctl) if j0 else None
        depth = d + 1
        # Every command in flight and issued, oldest first: row depth + j is c(t_j).
        C = np.empty((depth + k - j0, m))
        C[:depth] = self.hist_[::-1]
        # POL history oldest first: row n − 1 + j is POL(t_j).
        P = np.empty((n - 1 + k - j0, m))
        i = ctl._pos * m
        P[:n - 1] = ctl._h[i:i + m * n].reshape(n, m)[::-1][1:] if n > 1 else P[:0]
        if ctl._blocks is None:
            ctl._blocks = _filter_blocks(ctl._F, m, n)
        Fr, Fb = ctl._blocks
        f64 = Fr.dtype == np.float64
        # The POL rows in the filter's precision (the product reads these; P stays float64):
        # the n − 1 rows known now, the others as the loop forms them (casting the whole array
        # would read its unset rows).
        if f64:
            Pw = P
        else:
            Pw = np.empty(P.shape, dtype=Fr.dtype)
            Pw[:n - 1] = P[:n - 1]
        lat = ctl._lat
        if lat is not None:
            # The controller's own memory of its commands (for its c_a estimate), oldest first.
            depth_c = ctl.cmd_.shape[0]
            Cc = np.empty((depth_c + k - j0, m))
            Cc[:depth_c] = ctl.cmd_[::-1]
        mix, g = float(ctl.mix), float(ctl.gain)
        Mt = self.M.T
        c_prev = np.array(ctl.c_, dtype=np.float64)
        app = np.empty((k - j0, m))
        pred = np.empty((q, m))
        for j in range(0, k - j0, q):
            e = min(j + q, k - j0)
            b = e - j
            # c_a(t_j + i) = (1 − f) c(t_j + i − d) + f c(t_j + i − d − 1): rows before t_j.
            ca = C[depth + j - d:depth + e - d]
            if f:
                ca = (1.0 - f) * ca + f * C[depth + j - d - 1:depth + e - d - 1]
            app[j:e] = ca
            r = y[j0 + j:j0 + e] - ca @ Mt
            if lat is None:
                P[n - 1 + j:n - 1 + e] = r + ca
            else:
                dc, fc = lat
                cc = Cc[depth_c + j - dc:depth_c + e - dc]
                if fc:
                    cc = (1.0 - fc) * cc + fc * Cc[depth_c + j - dc - 1:depth_c + e - dc - 1]
                P[n - 1 + j:n - 1 + e] = r + cc
            if not f64:
                Pw[n - 1 + j:n - 1 + e] = P[n - 1 + j:n - 1 + e]
            if b == 1:
                # one frame: one mat-vec with the whole filter (the window is a view)
                for i in range(b):
                    pred[i] = Fr @ Pw[j + i:j + i + n].reshape(-1)
            else:
                acc = Fb[0] @ Pw[j:j + b].T
                for i in range(1, n):
                    acc += Fb[i] @ Pw[j + i:j + i + b].T
                pred[:b] = acc.T
            if mix == 1.0:
                C[depth + j:depth + e] = pred[:b]
            else:
                for i in range(b):
                    c_prev = mix * pred[i] + (1.0 - mix) * (c_prev + g * r[i])
                    C[depth + j + i] = c_prev
            if lat is not None:
                Cc[depth_c + j:depth_c + e] = C[depth + j:depth + e]
        cmd = C[depth:]
        # Leave the loop and the controller as the per-frame path would.
        self.hist_ = C[-depth:][::-1].copy()
        last = P[-n:][::-1].ravel()
        ctl._pos = 0
        ctl._h[:m * n] = last
        ctl._h[m * n:] = last
        ctl._filled = n
        if lat is not None:
            ctl.cmd_ = Cc[-depth_c:][::-1].copy()
        else:
            dq = ctl.cmd_.shape[0]
            ctl.cmd_ = np.concatenate([ctl.cmd_[::-1], cmd[-dq:]])[-dq:][::-1].copy()
        ctl.c_ = C[-1].copy()
        if head is None:
            return LoopBlock(commands=cmd, _applied=app)
        return LoopBlock(commands=np.concatenate([head.commands, cmd]),
                         _applied=np.concatenate([head.applied, app]))

    def run_disturbance(self, x: np.ndarray, noise: np.ndarray,
                        controller: Controller, *, outputs: bool = True) -> LoopBlock | None:
        """Advance ``k`` frames with disturbance ``x (k, m)`` and slope noise ``noise (k, n_s)``.

        Returns commands, applied shapes and the slopes the WFS measured. An
        :class:`IntegratorController` on a loop with modes runs mode by mode (``lfilter``);
        anything else runs :meth:`run`. ``outputs=False`` (modal integrator path only) only
        advances the loop and returns None: the commands in flight are the same bits as with
        ``outputs=True``, without the two products that form the block's slopes and commands
        (half the work of a block; the closed-loop check runs its leading frames this way).
        """
        x = np.asarray(x, dtype=np.float64)
        noise = np.asarray(noise, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.m or noise.shape != (x.shape[0], self.D.shape[0]):
            raise TTError(f"disturbance {x.shape} and noise {noise.shape} must be (frames, "
                          f"{self.m}) and (frames, {self.D.shape[0]})")
        self._ready(controller, self.m)
        if isinstance(controller, IntegratorController) and self.has_modes:
            return self._integrator_modal(x, noise, controller, outputs)
        if not outputs:
            raise TTError("run_disturbance(outputs=False) needs the modal integrator path (an "
                          "IntegratorController on a loop with modes)")
        s_dist = x @ self.D.T
        s_dist += noise
        blk = self.run(s_dist @ self.R.T, controller)
        s_dist -= blk.applied @ self.D.T
        blk.slopes = s_dist
        return blk

    def _integrator_modal(self, x: np.ndarray, noise: np.ndarray,
                          ctl: IntegratorController, outputs: bool = True) -> LoopBlock | None:
        """The integrator mode by mode: ``c̃_j(t) = a c̃_j(t−1) + g (ỹ_j(t) − μ_j c̃_{a,j}(t))``.

        Each mode is an IIR filter ``g / (1 − a z⁻¹ + gμ(1−f) z⁻ᵈ + gμf z⁻ᵈ⁻¹)`` run by
        ``scipy.signal.lfilter``'s routine (:func:`telemetry_tools.control._iir.lfilter`: the
        same bits without importing ``scipy.signal``, 0.4 s) over the whole block, its state
        rebuilt from the commands in flight (so blocks, copies and the general path all
        continue one another exactly).
        """
        from telemetry_tools.control._iir import lfilter

        g, leak = ctl._check()
        a_leak = 1.0 - leak
        k, m = x.shape
        d, f = self.d, self.f
        V, mu = self.V, self.mu
        # Work with modes along rows, frames along columns: lfilter then runs on contiguous
        # rows and every product below is one BLAS call with transposed operands, no copies.
        # The products write into the loop's work arrays (the same BLAS calls, the same bits).
        xtT = np.matmul(V.T, x.T, out=work_array(self._w, "x", m, k))      # x̃ᵀ (m, k)
        vrn = np.matmul(self._VR, noise.T, out=work_array(self._w, "vrn", m, k))
        N = d + 1 if f else d
        A = np.zeros((m, max(N, 1) + 1))
        A[:, 0] = 1.0
        A[:, 1] -= a_leak
        A[:, d] += g * mu * (1.0 - f)
        if f:
            A[:, d + 1] += g * mu * f
        N = A.shape[1] - 1
        # Past outputs = the commands in flight (newest first); the integrator continues from
        # the loop's last command.
        hm = self.hist_ @ V                       # (d + 1, m) modal
        past = hm[:N]
        zi = np.zeros((m, N))
        for q in range(N):
            zi[:, q] = -np.einsum("ji,ij->j", A[:, q + 1:], past[:N - q])
        # Modal commands, the d + 1 in flight first: a pooled buffer of that exact size.
        width = d + 1 + k
        buf = None
        while self._pool:
            try:
                cand = self._pool.pop()
            except IndexError:                    # a lazy block released it meanwhile
                break
            if cand.size == m * width:
                buf = cand
                break
        if buf is None:
            buf = np.empty(m * width)
        full = buf.reshape(m, width)
        full[:, :d + 1] = hm[::-1].T
        b = np.array([g])
        yt = np.empty(k)
        # Mode by mode, one pass over each row while it is in cache: ỹ_j = Vᵀ R n_j + μ_j x̃_j
        # (the sum in the other order: IEEE addition commutes, the same bits), then the filter,
        # then (with outputs) the residual x̃_j − c̃_{a,j} in place of x̃_j.
        app = np.empty(k) if f else None
        for j in range(m):
            np.multiply(xtT[j], mu[j], out=yt)
            yt += vrn[j]
            full[j, d + 1:], _ = lfilter(b, A[j], yt, zi[j])
            if outputs:
                # Column d + 1 + i is c(t_i): c(t_i − d) is column i + 1, c(t_i − d − 1)
                # column i.
                if f:
                    np.multiply(full[j, 1:k + 1], 1.0 - f, out=app)
                    app += f * full[j, 0:k]
                    xtT[j] -= app
                else:
                    xtT[j] -= full[j, 1:k + 1]
        self.hist_ = full[:, -(d + 1):][:, ::-1].T @ V.T
        if not outputs:
            # Only the state: the same product as with outputs, so the same bits in flight.
            self._pool.append(buf)
            if k:
                ctl.c_ = self.hist_[0].copy()
            return None
        slopes = xtT.T @ self._DV.T               # returned: fresh arrays, never a work array
        slopes += noise
        cmd = full[:, d + 1:].T @ V.T
        ctl.c_ = cmd[-1].copy() if k else ctl.c_
        return LoopBlock(commands=cmd, _applied=_Lazy(full, k, f, V, self._pool, buf),
                         slopes=slopes)

    def copy(self) -> ClosedLoop:
        """An independent copy (same matrices, same commands in flight)."""
        new = copy.copy(self)
        new.hist_ = self.hist_.copy()
        new._new_work()                           # its own work arrays (never shared)
        return new
