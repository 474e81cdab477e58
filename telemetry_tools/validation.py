"""Shared argument checks: frame arrays, matrices and block sizes."""

from __future__ import annotations

import numpy as np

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
