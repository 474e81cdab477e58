"""Temporal diagnostics of residuals: PSDs, rejection transfer functions, per-mode variance.

Pure numpy (scipy inside :func:`telemetry_tools.control.metrics.psd`). Inputs are ``(frames, m)`` rows in
nm (pupil points, or orthonormal modal coefficients in nm), time along axis 0.
"""

from __future__ import annotations

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.validation import check_points

# Columns per Welch call: bounds the float64 copy and the segment array scipy builds.
_COLS = 256


def mean_psd(rows: np.ndarray, rate: float, nperseg: int | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """Temporal PSD of every column (Welch, mean removed), averaged over the columns.

    Its integral over frequency is the mean per-point temporal variance (nm²), so the PSD reads
    in nm²/Hz per pupil point; for orthonormal modal coefficients scaled to pupil RMS, multiply by
    the number of modes for the total.

    Returns
    -------
    freqs : array (f,) Hz
    power : array (f,) nm²/Hz
    """
    from telemetry_tools.control.metrics import psd

    x = check_points(rows, "rows")
    seg = min(x.shape[0], 1024) if nperseg is None else int(nperseg)
    total = None
    f = None
    for c in range(0, x.shape[1], _COLS):
        f, p = psd(np.asarray(x[:, c:c + _COLS], dtype=np.float64), rate, nperseg=seg)
        s = p.sum(axis=1)
        total = s if total is None else total + s
    return f, total / x.shape[1]  # type: ignore[operator]


def rejection(residual_psd: np.ndarray, input_psd: np.ndarray) -> np.ndarray:
    """Rejection transfer function ``|H(f)|²`` estimated as residual PSD / open-loop input PSD."""
    r = np.asarray(residual_psd, dtype=np.float64)
    i = np.asarray(input_psd, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(i > 0, r / np.where(i > 0, i, 1.0), np.nan)


def integrator_rejection(freqs: np.ndarray, rate: float, gain: float, lag: int,
                         leak: float = 0.0) -> np.ndarray:
    """Model ``|H(f)|²`` of :class:`~telemetry_tools.control.baselines.Integrator`.

    The loop ``c_{τ+lag} = (1 − leak) c_{τ+lag−1} + g e_τ``, ``e = x − c`` gives
    ``H(z) = (1 − a z⁻¹) / (1 − a z⁻¹ + g z^{−lag})`` with ``a = 1 − leak``.
    """
    z1 = np.exp(-2j * np.pi * np.asarray(freqs, dtype=np.float64) / rate)
    a = 1.0 - leak
    h = (1 - a * z1) / (1 - a * z1 + gain * z1 ** lag)
    return np.abs(h) ** 2


def hold_rejection(freqs: np.ndarray, rate: float, lag: int) -> np.ndarray:
    """Model ``|H(f)|²`` of the no-prediction hold, ``e_{t+lag} = x_{t+lag} − x_t``: ``|1 − z^{−lag}|²``."""
    return 4.0 * np.sin(np.pi * np.asarray(freqs, dtype=np.float64) * lag / rate) ** 2


def mode_variance(rows: np.ndarray) -> np.ndarray:
    """(m,) temporal variance of every column (nm²): per-mode residual variance for modal rows."""
    x = np.asarray(rows, dtype=np.float64)
    if x.ndim != 2 or x.shape[0] < 2:
        raise TTError(f"mode variance needs (frames >= 2, modes) rows, got shape {x.shape}")
    return x.var(axis=0)
