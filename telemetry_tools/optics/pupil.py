"""Pupil geometry: the circular aperture and low-order modes over its valid points.

Pure numpy. Pixel ``(i, j)`` of an ``n_pix`` square has its centre at
``(x, y) = (j - (n_pix - 1) / 2, i - (n_pix - 1) / 2)`` pixels from the pupil centre, so row
``i`` is y and column ``j`` is x, the same convention as :mod:`telemetry_tools.optics.atmosphere`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from telemetry_tools.errors import TTError

#: Names accepted by :func:`mode_basis`, in Noll order (the order they are orthonormalised in).
MODE_NAMES = ("piston", "tip", "tilt", "focus", "astig45", "astig0")


PTT = ("piston", "tip", "tilt")


def pixel_coordinates(n_pix: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates ``(x, y)``, each ``(n_pix, n_pix)``, in pixels from the centre."""
    c = np.arange(n_pix, dtype=np.float64) - (n_pix - 1) / 2.0
    y, x = np.meshgrid(c, c, indexing="ij")
    return x, y


def circular_mask(n_pix: int, obstruction: float = 0.0) -> np.ndarray:
    """Valid pupil points of an ``n_pix`` square: pixel centres within the circle of diameter ``n_pix``.

    Parameters
    ----------
    n_pix : int
        Samples across the pupil (the square is ``n_pix`` x ``n_pix``).
    obstruction : float
        Central obstruction as a fraction of the diameter, in ``[0, 1)``; pixel centres with
        ``r < obstruction * n_pix / 2`` are masked out.

    Returns
    -------
    numpy.ndarray of bool, shape (n_pix, n_pix)
        448 valid points at 24 px, 1 804 at 48 px without obstruction.
    """
    if isinstance(n_pix, bool) or int(n_pix) != n_pix or n_pix < 2:
        raise TTError(f"n_pix must be an integer >= 2, got {n_pix!r}")
    if not (0.0 <= float(obstruction) < 1.0):
        raise TTError(f"obstruction must be a fraction of the diameter in [0, 1), got {obstruction!r}")
    n_pix = int(n_pix)
    x, y = pixel_coordinates(n_pix)
    r = np.hypot(x, y)
    outer = n_pix / 2.0
    mask = r <= outer
    if obstruction > 0:
        mask &= r >= obstruction * outer
    return mask


def _raw_mode(name: str, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    if name == "piston":
        return np.ones_like(x)
    if name == "tip":
        return x
    if name == "tilt":
        return y
    if name == "focus":
        return 2.0 * (x * x + y * y) - 1.0
    if name == "astig45":
        return 2.0 * x * y
    if name == "astig0":
        return x * x - y * y
    raise TTError(f"unknown mode {name!r}; choose from {', '.join(MODE_NAMES)}")


def mode_basis(mask: np.ndarray, modes: Sequence[str] = PTT) -> np.ndarray:
    """Orthonormal low-order modes over the valid points of ``mask``.

    Parameters
    ----------
    mask : bool array (n, n)
        Valid pupil points.
    modes : sequence of str
        Mode names from :data:`MODE_NAMES` (piston, tip = x, tilt = y, focus, astig45, astig0).
        They are orthonormalised in the order given (Gram-Schmidt via QR), so ``("piston", "tip",
        "tilt")`` spans exactly piston, tip and tilt.

    Returns
    -------
    numpy.ndarray, shape (m, k)
        Columns with unit Euclidean norm over the ``m`` valid points, mutually orthogonal.
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2 or mask.shape[0] != mask.shape[1]:
        raise TTError(f"the pupil mask must be a square 2-D array, got shape {mask.shape}")
    m = int(mask.sum())
    modes = tuple(modes)
    if len(set(modes)) != len(modes):
        raise TTError(f"modes repeat a name: {list(modes)}")
    if not modes:
        return np.zeros((m, 0))
    if len(modes) > m:
        raise TTError(f"{len(modes)} modes need at least as many valid pupil points, mask has {m}")
    x, y = pixel_coordinates(mask.shape[0])
    # Unit-radius coordinates keep the raw modes well scaled before orthonormalisation.
    radius = mask.shape[0] / 2.0
    xv, yv = x[mask] / radius, y[mask] / radius
    raw = np.stack([_raw_mode(name, xv, yv) for name in modes], axis=1)
    q, r = np.linalg.qr(raw)
    if np.min(np.abs(np.diag(r))) < 1e-10 * np.max(np.abs(np.diag(r))):
        raise TTError(f"modes {list(modes)} are not independent on this pupil mask")
    # Fix signs so each column correlates positively with its raw mode (deterministic output).
    q *= np.sign(np.diag(r))
    return q


def remove_modes(frames: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Project the modes of ``basis`` out of every frame.

    Parameters
    ----------
    frames : array (k, m)
        One frame per row over the valid points.
    basis : array (m, q)
        Orthonormal columns, as from :func:`mode_basis`.

    Returns
    -------
    numpy.ndarray (k, m)
        ``frames - (frames @ basis) @ basis.T`` computed in float64, returned in the input's
        floating dtype (float64 for integer input).
    """
    frames = np.asarray(frames)
    basis = np.asarray(basis, dtype=np.float64)
    if frames.ndim != 2 or basis.ndim != 2 or frames.shape[1] != basis.shape[0]:
        raise TTError(f"frames (k, m) and basis (m, q) do not match: {frames.shape} vs {basis.shape}")
    out_dtype = frames.dtype if np.issubdtype(frames.dtype, np.floating) else np.float64
    x = frames.astype(np.float64, copy=True)
    if basis.shape[1]:
        x -= (x @ basis) @ basis.T
    return x.astype(out_dtype, copy=False)
