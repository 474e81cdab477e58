"""Measurement noise for simulated pupil telemetry (numerical core, no I/O).

Two models, both zero-mean Gaussian, independent from frame to frame, on the valid pupil points,
with the scenario's removed modes (piston / tip / tilt) projected out so the measured stream keeps
the same modal content as the truth:

- ``"white"``: independent samples (a phase sensor with independent per-pixel noise);
- ``"shack-hartmann"``: the spatial spectrum of a phase reconstructed from Shack-Hartmann slopes
  carrying white noise. A least-squares reconstructor integrates the slopes, so white slope noise
  becomes phase noise with power spectrum ``∝ 1 / |k|²`` (rising toward low spatial
  frequencies; Rigaut, Véran & Lai, Proc. SPIE 3353, 1998).
  Drawn on a periodic grid twice the pupil size (so the wrap-around of the FFT does not correlate
  opposite pupil edges) and cropped.

``rms`` is the expected RMS over the valid points of one frame of noise, in nm (so
``measured - truth`` has that RMS); the scale is computed exactly from the model's covariance on
the valid points after mode removal, not estimated from draws.
"""

from __future__ import annotations

import numpy as np

from telemetry_tools.errors import TTError

#: Noise spectra a scenario's ``[noise]`` table can ask for.
NOISE_SPECTRA = ("white", "shack-hartmann")


class MeasurementNoise:
    """Frames of measurement noise on a pupil (a sensor model; the simulator draws them).

    Parameters
    ----------
    mask : numpy.ndarray of bool, (n, n)
        Valid pupil points.
    basis : numpy.ndarray, (N, k)
        Orthonormal modes removed from every frame, on the valid points (may have k = 0).
    rms : float
        Expected RMS per frame over the valid points, nm (>= 0).
    spectrum : str
        One of :data:`NOISE_SPECTRA`.
    seed : numpy.random.SeedSequence
        The noise's own stream.
    """

    def __init__(self, mask: np.ndarray, basis: np.ndarray, rms: float, spectrum: str,
                 seed: np.random.SeedSequence) -> None:
        if spectrum not in NOISE_SPECTRA:
            raise TTError(f"noise spectrum must be one of {', '.join(NOISE_SPECTRA)}, "
                          f"got {spectrum!r}")
        if not np.isfinite(rms) or rms < 0:
            raise TTError(f"noise rms must be >= 0 and finite (nm per sample per frame), "
                          f"got {rms!r}")
        self.mask = np.asarray(mask, dtype=bool)
        self.n = self.mask.shape[0]
        self.valid = np.flatnonzero(self.mask.ravel())
        self.basis = np.asarray(basis, dtype=np.float64)
        self.rms = float(rms)
        self.spectrum = spectrum
        self.rng = np.random.default_rng(seed)
        N = len(self.valid)
        if spectrum == "white":
            self._H = None
            power = (N - self.basis.shape[1]) / N       # E|P xi|^2 / N for unit white xi
        else:
            m = 2 * self.n
            f = np.fft.fftfreq(m)
            k2 = f[:, None] ** 2 + f[None, :] ** 2
            with np.errstate(divide="ignore"):
                H = np.where(k2 > 0, 1.0 / np.sqrt(k2), 0.0)   # amplitude ~ 1/|k|, no piston
            self._H = H[:, :m // 2 + 1]
            # Covariance of the filtered unit white noise on the periodic grid, at every offset.
            c = np.real(np.fft.ifft2(H * H))
            iy, ix = np.divmod(self.valid, self.n)
            C = c[(iy[:, None] - iy[None, :]) % m, (ix[:, None] - ix[None, :]) % m]
            B = self.basis
            power = (np.trace(C) - np.trace(B.T @ C @ B)) / N
        self.scale = self.rms / np.sqrt(power) if power > 0 else 0.0

    def draw(self, k: int) -> np.ndarray:
        """The next ``k`` frames of noise, nm, (k, N) on the valid points."""
        N = len(self.valid)
        if self._H is None:
            y = self.rng.standard_normal((k, N))
        else:
            m = 2 * self.n
            xi = self.rng.standard_normal((k, m, m))
            field = np.fft.irfft2(np.fft.rfft2(xi) * self._H, s=(m, m))
            y = field[:, :self.n, :self.n].reshape(k, -1)[:, self.valid]
        if self.basis.shape[1]:
            y -= (y @ self.basis) @ self.basis.T
        y *= self.scale
        return y
