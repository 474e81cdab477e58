"""Deformable-mirror models: influence functions, surface maps and the pupil metric of DM vectors.

"""

from __future__ import annotations

import math

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.optics.pupil import circular_mask
from telemetry_tools.validation import _BLOCK


class DeformableMirror:
    """A square grid of actuators with Gaussian influence functions; the valid ones in the pupil.

    Parameters
    ----------
    actuators : int
        Actuators across the pupil diameter (pitch = diameter / actuators).
    coupling : float
        Influence-function value at the neighbouring actuator, in (0, 1).
    pupil_pixels : int
        Samples across the pupil of the grid the influence functions are sampled on.
    diameter : float
        Pupil diameter, m.

    Attributes
    ----------
    actuator_mask_ : bool (actuators, actuators)
        Valid actuators (centres inside the pupil circle; 448 at 24 across).
    positions_ : (m, 2)
        ``(x, y)`` of the valid actuators, m, row-major over the mask.
    sigma_ : float
        Gaussian width, m (``pitch / sqrt(−2 ln coupling)``).
    pupil_mask_ : bool (pupil_pixels, pupil_pixels)
    """

    def __init__(self, actuators: int = 24, coupling: float = 0.2, pupil_pixels: int = 48,
                 diameter: float = 10.0) -> None:
        self.actuators = int(actuators)
        self.coupling = float(coupling)
        self.pupil_pixels = int(pupil_pixels)
        self.diameter = float(diameter)
        if self.actuators < 2:
            raise TTError(f"dm.actuators must be >= 2, got {actuators!r}")
        if not 0.0 < self.coupling < 1.0:
            raise TTError(f"dm.coupling must be between 0 and 1 (a MEMS is 0.15-0.3), got "
                          f"{coupling!r}")
        if self.pupil_pixels < self.actuators:
            raise TTError(f"dm.pupil_pixels ({pupil_pixels}) must be >= dm.actuators "
                          f"({actuators}); 2-3 pixels per actuator is usual")
        self.pitch_ = self.diameter / self.actuators
        self.sigma_ = self.pitch_ / math.sqrt(-2.0 * math.log(self.coupling))
        self.actuator_mask_ = circular_mask(self.actuators)
        c = (np.arange(self.actuators) - (self.actuators - 1) / 2.0) * self.pitch_
        yy, xx = np.meshgrid(c, c, indexing="ij")
        self.positions_ = np.stack([xx[self.actuator_mask_], yy[self.actuator_mask_]], axis=1)
        self.n_actuators = int(self.positions_.shape[0])
        self.pupil_mask_ = circular_mask(self.pupil_pixels)

    def influence_functions(self) -> np.ndarray:
        """Surfaces of unit pokes on the pupil grid, (m, pupil_pixels, pupil_pixels), nm per nm."""
        n = self.pupil_pixels
        px = (np.arange(n) - (n - 1) / 2.0) * (self.diameter / n)
        gx = np.exp(-(px[None, :] - self.positions_[:, 0:1]) ** 2 / (2 * self.sigma_ ** 2))
        gy = np.exp(-(px[None, :] - self.positions_[:, 1:2]) ** 2 / (2 * self.sigma_ ** 2))
        return gy[:, :, None] * gx[:, None, :]          # separable Gaussian, rows = y


SUPPORT_REL = 1e-2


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
