"""Temporal diagnostics of residuals: PSDs, rejection transfer functions, per-mode variance.

Pure numpy (scipy inside :func:`telemetry_tools.control.metrics.psd`). Inputs are ``(frames, m)`` rows in
nm (pupil points, or orthonormal modal coefficients in nm), time along axis 0.
"""

from __future__ import annotations

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.validation import check_points

# Columns per block of segments: bounds the float64 copy of one segment.
_COLS = 512
# Rows per block of :func:`mode_variance`.
_ROWS = 2048


def mean_psd(rows: np.ndarray, rate: float, nperseg: int | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """Temporal PSD of every column (Welch, mean removed), averaged over the columns.

    Its integral over frequency is the mean per-point temporal variance (nm²), so the PSD reads
    in nm²/Hz per pupil point; for orthonormal modal coefficients scaled to pupil RMS, multiply by
    the number of modes for the total.

    The same numbers as :func:`scipy.signal.welch` (Hann window, half overlap, each segment's
    mean removed, one-sided density) summed over the columns, computed segment by segment with
    ``scipy.fft.rfft`` on all cores: scipy's own ``welch`` spent 1 s on a 10 000 × 448 array
    (its detrending and framing), this 0.1 s.

    Returns
    -------
    freqs : array (f,) Hz
    power : array (f,) nm²/Hz
    """
    import scipy.fft as sfft  # not scipy.signal: importing it took 0.5–1 s, the PSDs 0.1 s

    x = check_points(rows, "rows")
    k = x.shape[0]
    seg = min(k, 1024) if nperseg is None else int(nperseg)
    if k < 2:
        raise TTError(f"psd needs a time series of at least 2 frames along axis 0, got shape "
                      f"{x.shape}")
    if not rate > 0:
        raise TTError(f"rate must be positive (Hz), got {rate}")
    if not 2 <= seg <= k:
        raise TTError(f"nperseg={seg} must be between 2 and the series length {k}")
    step = seg - seg // 2
    n_seg = (k - seg) // step + 1
    win = (0.5 - 0.5 * np.cos(2 * np.pi * np.arange(seg) / seg))[:, None]  # periodic Hann
    total = np.zeros(seg // 2 + 1)
    for c in range(0, x.shape[1], _COLS):
        # One float64 segment buffer per block of columns, rewritten for every segment: a
        # fresh copy per segment touched new pages each time (what this machine pays most for).
        s = np.empty((seg, min(_COLS, x.shape[1] - c)))
        for i in range(n_seg):
            s[...] = x[i * step:i * step + seg, c:c + _COLS]
            s -= s.mean(axis=0)
            s *= win
            f = sfft.rfft(s, axis=0, workers=-1)
            total += (f.real ** 2 + f.imag ** 2).sum(axis=1)
    p = total / (rate * float((win * win).sum()) * n_seg)
    p[1:None if seg % 2 else -1] *= 2  # one-sided: every bin but DC (and Nyquist) twice
    return sfft.rfftfreq(seg, 1.0 / rate), p / x.shape[1]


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
    x = np.asarray(rows)
    if x.ndim != 2 or x.shape[0] < 2:
        raise TTError(f"mode variance needs (frames >= 2, modes) rows, got shape {x.shape}")
    # Two passes a block of rows at a time into one reused buffer (``x.var`` made two float64
    # temporaries the size of the series, fresh pages each call).
    k = x.shape[0]
    mean = x.mean(axis=0, dtype=np.float64)
    acc = np.zeros(x.shape[1])
    tmp = np.empty((min(_ROWS, k), x.shape[1]))
    for a in range(0, k, _ROWS):
        t = tmp[:min(_ROWS, k - a)]
        np.subtract(x[a:a + _ROWS], mean, out=t)
        np.square(t, out=t)
        acc += t.sum(axis=0)
    return acc / k
