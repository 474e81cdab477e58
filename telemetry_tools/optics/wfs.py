"""Shack-Hartmann sensor model, interaction matrix by poking, Tikhonov control matrix."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.optics.dm import DeformableMirror


class ShackHartmann:
    """A geometric Shack-Hartmann sensor: mean OPD gradient over each square sub-aperture.

    Parameters
    ----------
    subapertures : int
        Sub-apertures across the pupil diameter.
    diameter : float
        Pupil diameter, m.
    min_illumination : float
        A sub-aperture is valid when at least this fraction of it is inside the pupil.

    Attributes
    ----------
    subaperture_mask_ : bool (subapertures, subapertures)
    n_valid : int
        Valid sub-apertures; there are ``2 * n_valid`` slopes (all x, then all y).
    """

    def __init__(self, subapertures: int = 20, diameter: float = 10.0,
                 min_illumination: float = 0.5) -> None:
        self.subapertures = int(subapertures)
        self.diameter = float(diameter)
        self.min_illumination = float(min_illumination)
        if self.subapertures < 2:
            raise TTError(f"wfs.subapertures must be >= 2, got {subapertures!r}")
        if not 0.0 < self.min_illumination <= 1.0:
            raise TTError(f"wfs.min_illumination must be in (0, 1], got {min_illumination!r}")
        ns = self.subapertures
        self.size_ = self.diameter / ns
        q = 32                                   # sub-samples per side for the illuminated area
        u = (np.arange(ns * q) + 0.5) / (ns * q) * self.diameter - self.diameter / 2
        yy, xx = np.meshgrid(u, u, indexing="ij")
        inside = (np.hypot(xx, yy) <= self.diameter / 2).reshape(ns, q, ns, q)
        self.illumination_ = inside.mean(axis=(1, 3))
        self.subaperture_mask_ = self.illumination_ >= self.min_illumination - 1e-12
        self.n_valid = int(self.subaperture_mask_.sum())
        edges = -self.diameter / 2 + np.arange(ns + 1) * self.size_
        iy, ix = np.nonzero(self.subaperture_mask_)
        self.x0_, self.x1_ = edges[ix], edges[ix + 1]
        self.y0_, self.y1_ = edges[iy], edges[iy + 1]

    @property
    def n_slopes(self) -> int:
        return 2 * self.n_valid

    def response(self, dm: DeformableMirror) -> np.ndarray:
        """Exact slopes of each unit poke, (n_slopes, m): the sensor model for DM shapes.

        For ``g(u) = exp(−u²/2σ²)`` the x slope of sub-aperture ``[x0, x1] × [y0, y1]`` is
        ``(1/s) ∫ [W(x1, y) − W(x0, y)] dy = (1/s) (g(x1 − a) − g(x0 − a)) ∫ g(y − b) dy``.
        """
        from scipy.special import erf

        s, sig = self.size_, dm.sigma_
        a = dm.positions_[:, 0][None, :]
        b = dm.positions_[:, 1][None, :]

        def g(u):
            return np.exp(-u * u / (2 * sig * sig))

        def gint(lo, hi):
            k = sig * math.sqrt(2.0)
            return sig * math.sqrt(math.pi / 2.0) * (erf(hi / k) - erf(lo / k))

        x0, x1 = self.x0_[:, None], self.x1_[:, None]
        y0, y1 = self.y0_[:, None], self.y1_[:, None]
        sx = (g(x1 - a) - g(x0 - a)) * gint(y0 - b, y1 - b) / s
        sy = (g(y1 - b) - g(y0 - b)) * gint(x0 - a, x1 - a) / s
        return np.concatenate([sx, sy], axis=0)


def poke_interaction_matrix(sensor: np.ndarray | Callable[[np.ndarray], np.ndarray],
                            amplitude: float = 50.0, m: int | None = None) -> np.ndarray:
    """Interaction matrix ``(n_s, m)`` by push-pull poking every actuator through a sensor.

    ``sensor`` is the noise-free sensor: a callable taking commands ``(k, m)`` (nm) to slopes
    ``(k, n_s)`` (then ``m`` is required), or a linear sensor's matrix ``(n_s, m)`` of slopes
    per unit command. Each actuator is pushed and pulled by ``amplitude`` nm (all pokes in one
    call) and the slopes differenced: ``(s(+a e_j) − s(−a e_j)) / 2a``, which cancels every
    even-order term of a nonlinear sensor (the error is ``O(a²)`` third-order terms).
    """
    if callable(sensor):
        if m is None:
            raise TTError("poke_interaction_matrix needs m (the number of actuators) when the "
                          "sensor is a function")
        sense = sensor
    else:
        response = np.asarray(sensor, dtype=np.float64)
        m = response.shape[1]

        def sense(commands: np.ndarray) -> np.ndarray:
            return commands @ response.T

    pokes = amplitude * np.eye(int(m))
    push = np.asarray(sense(pokes), dtype=np.float64)
    pull = np.asarray(sense(-pokes), dtype=np.float64)
    return ((push - pull) / (2.0 * amplitude)).T


def tikhonov_control_matrix(interaction_matrix: np.ndarray, regularisation: float
                            ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """``R = (DᵀD + λI)⁻¹Dᵀ`` with ``λ = regularisation · max eig(DᵀD)``; also ``(V, μ)``.

    ``R D = V diag(μ) Vᵀ`` with ``μ = σ²/(σ² + λ)``: the modes the loop runs in.
    """
    from telemetry_tools.blas import eigh_one_thread

    D = np.asarray(interaction_matrix, dtype=np.float64)
    w, V = eigh_one_thread(D.T @ D)
    w = np.clip(w, 0.0, None)
    lam = float(regularisation) * float(w.max())
    if lam <= 0 and w.min() <= 0:
        raise TTError("the interaction matrix is singular; give control.regularisation > 0")
    R = (V / (w + lam)) @ V.T @ D.T
    return R, (V, w / (w + lam))
