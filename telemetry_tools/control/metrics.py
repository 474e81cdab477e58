"""Residual metrics: per-frame RMS (piston removed), summaries, PSDs and gains over baselines.

Pure numpy (scipy inside :func:`psd`). Residual arrays are ``(frames, m)`` over the valid pupil
points (or modal coefficients of an orthonormal basis), in nm of optical path difference.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.validation import check_points

# Rows converted to float64 at a time: bounds the temporary copy of float32 input (~32 MB at
# m = 1 804) while keeping each numpy call large enough to be efficient.
_BLOCK_BYTES = 32 * 2**20


def _as_frames(residuals: np.ndarray, name: str = "residuals") -> np.ndarray:
    a = np.asarray(residuals)
    if a.ndim == 1:
        a = a[None, :]
    return check_points(a, name)


def rms_lastaxis(a: np.ndarray, remove_piston: bool = True) -> np.ndarray:
    """RMS over the last axis of a float array of any leading shape, in float64.

    The piston (mean over the last axis) is removed first when ``remove_piston``.
    """
    a = np.asarray(a, dtype=np.float64)
    if remove_piston:
        # Two-pass (mean, then deviations) rather than E[x^2] - E[x]^2: residuals are often
        # small next to a large common piston, where the one-pass form loses digits.
        dev = a - a.mean(axis=-1, keepdims=True)
        return np.sqrt(np.einsum("...i,...i->...", dev, dev) / a.shape[-1])
    return np.sqrt(np.einsum("...i,...i->...", a, a) / a.shape[-1])


def rms(residuals: np.ndarray, remove_piston: bool = True,
        mask: np.ndarray | None = None) -> np.ndarray:
    """Per-frame RMS of residuals over the valid points.

    Parameters
    ----------
    residuals : array (k, m)
        One row per frame; float32 or float64 (computed in float64).
    remove_piston : bool
        Subtract each frame's mean over the valid points before taking the RMS.
    mask : bool array (m,), optional
        Valid points; default all ``m`` columns (the usual case: the replay engine already
        selected the pupil).

    Returns
    -------
    array (k,) float64
    """
    a = _as_frames(residuals)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool).ravel()
        if mask.shape[0] != a.shape[1]:
            raise TTError(f"mask has {mask.shape[0]} points but residuals have {a.shape[1]} "
                          "per frame; pass the mask of the same pupil")
        if not mask.any():
            raise TTError("mask selects no valid points; check the pupil mask")
        a = a[:, mask]
    rows = max(1, _BLOCK_BYTES // (8 * a.shape[1]))
    out = np.empty(a.shape[0], dtype=np.float64)
    for i in range(0, a.shape[0], rows):
        out[i:i + rows] = rms_lastaxis(a[i:i + rows], remove_piston)
    return out


def summary(rms_series: np.ndarray) -> dict[str, float | int]:
    """Summary of a per-frame RMS series: median (the headline score), mean, 90th percentile.

    Returns
    -------
    dict
        ``{"median_rms_nm", "mean_rms_nm", "p90_rms_nm", "frames"}``.
    """
    r = np.asarray(rms_series, dtype=np.float64).ravel()
    if r.size == 0:
        raise TTError("no evaluation frames to summarise; lower --l or --start, or record more frames")
    if not np.all(np.isfinite(r)):
        bad = int(np.count_nonzero(~np.isfinite(r)))
        raise TTError(f"{bad} of {r.size} per-frame RMS values are not finite (the controller "
                      "diverged or the input has NaN); check the gain / alpha and the input")
    return {
        "median_rms_nm": float(np.median(r)),
        "mean_rms_nm": float(r.mean()),
        "p90_rms_nm": float(np.percentile(r, 90.0)),
        "frames": int(r.size),
    }


def psd(series: np.ndarray, rate: float, nperseg: int | None = None,
        detrend: str | bool = "constant") -> tuple[np.ndarray, np.ndarray]:
    """One-sided power spectral density of a time series by Welch's method.

    Parameters
    ----------
    series : array (k,) or (k, p)
        An RMS series or modal coefficients, time along axis 0.
    rate : float
        Frame rate in Hz.
    nperseg : int, optional
        Segment length; default ``min(k, 1024)``.
    detrend : str or False
        Passed to :func:`scipy.signal.welch`.

    Returns
    -------
    freqs : array (f,) in Hz
    power : array (f,) or (f, p) in units² / Hz
    """
    from scipy.signal import welch

    s = np.asarray(series, dtype=np.float64)
    if s.ndim not in (1, 2) or s.shape[0] < 2:
        raise TTError(f"psd needs a time series of at least 2 frames along axis 0, got shape {s.shape}")
    if not rate > 0:
        raise TTError(f"rate must be positive (Hz), got {rate}")
    seg = min(s.shape[0], 1024) if nperseg is None else int(nperseg)
    if not 2 <= seg <= s.shape[0]:
        raise TTError(f"nperseg={seg} must be between 2 and the series length {s.shape[0]}")
    f, p = welch(s, fs=rate, nperseg=seg, detrend=detrend, axis=0)
    return f, p


def _score(x: float | Mapping[str, float], key: str) -> float:
    if isinstance(x, Mapping):
        if key not in x:
            raise TTError(f"summary has no {key!r}; use one of {sorted(x)}")
        return float(x[key])
    return float(x)


def gain(baseline: float | Mapping[str, float], controller: float | Mapping[str, float],
         key: str = "median_rms_nm") -> float:
    """Improvement factor of a controller over a baseline: ``baseline / controller``.

    Greater than 1 means the controller leaves a smaller residual. Accepts numbers or
    :func:`summary` dicts (then ``key`` picks the statistic). A perfect controller (0 nm) over a
    non-zero baseline gives ``inf``.
    """
    b, c = _score(baseline, key), _score(controller, key)
    if c == 0.0:
        return float("inf") if b > 0 else float("nan")
    return b / c
