"""Shared argument checks: ``(frames, points)`` arrays, frame numbers, matrices, block sizes.

Each rule is written once here; the error messages are the ones the package shows everywhere.
"""

from __future__ import annotations

import numpy as np

from telemetry_tools.errors import TTError

_BLOCK = 8192


def check_points(X: np.ndarray, what: str = "frames") -> np.ndarray:
    """``X`` as an array after checking it is ``(frames, points)``: 2-D, at least one point per
    frame, numeric (not copied, dtype kept)."""
    x = np.asarray(X)
    if x.ndim != 2:
        raise TTError(f"{what} must be a (frames, points) array, got shape {x.shape}; "
                      "reshape pupil maps to one row per frame")
    if x.shape[1] == 0:
        raise TTError(f"{what} has no points per frame (shape {x.shape}); check the pupil mask")
    if x.dtype.kind not in "fiu":
        raise TTError(f"{what} must be numeric, got dtype {x.dtype}")
    return x


def check_frame_numbers(frames: np.ndarray | None, T: int, what: str = "frames") -> np.ndarray:
    """Frame numbers ``(T,)`` as int64 (``arange(T)`` when None): whole, strictly increasing."""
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


def check_matrices(control_matrix, interaction_matrix, n_s: int, m: int,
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
