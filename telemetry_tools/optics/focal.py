"""Focal-plane metrics of residual wavefronts: PSF, Strehl, perfect coronagraph, contrast.

Pure numpy with ``scipy.fft`` (imported inside functions). Residuals arrive as OPD in nm at the
valid pupil points, one row per frame ``(k, m)``; the pupil amplitude is given on its square grid.
Focal-plane arrays are ``(N, N)`` with the optical axis at pixel ``(N // 2, N // 2)`` and
``q = N / D_pix`` samples per λ/D (``D_pix``: pupil diameter in pupil pixels).

Conventions (the ones HCIPy uses, so the two agree to rounding):

* the PSF is normalised to the peak of the perfect (unaberrated) PSF, so its on-axis value is the
  Strehl ratio (``get_strehl_from_focal``: the image at the perfect PSF's peak over that peak);
* the ideal ("perfect", Cavarroc et al. 2006) coronagraph removes the coherent part of the field:
  ``E_c = E − A ⟨A, E⟩ / ⟨A, A⟩`` in the pupil; the coronagraphic image uses the same
  normalisation, so it reads as raw contrast;
* long-exposure images and the dark-zone mean are means over frames, so a per-frame series
  averages exactly to the long-exposure value (what a search can score frame by frame).

Because the propagation is linear, ``FFT(E_c) = FFT(E) − c·FFT(A)``: one FFT per frame gives both
the PSF and the coronagraphic image. The FFT is pruned: only the ``ny`` rows holding the pupil are
transformed along x before the transform along y (``(ny + N) / 2N`` of a full 2-D FFT).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from telemetry_tools.errors import TTError

#: Default science wavelength (nm): H band, where high-contrast imagers observe.
DEFAULT_WAVELENGTH_NM = 1650.0

# Complex focal-plane samples per batch (16 bytes each): ~4 MB keeps a batch in cache (measured
# fastest at 24 and 48 px among 1, 4, 16 and 64 MB).
_BATCH_BYTES = 4 * 2**20


def parse_dark_zone(text: str) -> tuple[float, float]:
    """``"3:10"`` -> ``(3.0, 10.0)`` (inner, outer radius in λ/D)."""
    parts = str(text).split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        r_in, r_out = float(parts[0]), float(parts[1])
    except ValueError:
        raise TTError(f"--dark-zone takes INNER:OUTER in λ/D, e.g. 3:10 (got {text!r})") from None
    if not (0.0 <= r_in < r_out) or not np.isfinite(r_out):
        raise TTError(f"--dark-zone {text}: need 0 <= inner < outer (λ/D), e.g. 3:10")
    return r_in, r_out


def pupil_diameter_pixels(amplitude: np.ndarray) -> int:
    """Diameter of the pupil in pixels: the larger extent of the rows / columns it occupies."""
    a = np.asarray(amplitude) != 0
    if not a.any():
        raise TTError("the pupil amplitude is zero everywhere; check the pupil mask")
    rows = np.flatnonzero(a.any(axis=1))
    cols = np.flatnonzero(a.any(axis=0))
    return int(max(rows[-1] - rows[0] + 1, cols[-1] - cols[0] + 1))


@dataclass
class FocalFrames:
    """What :meth:`FocalPlane.analyse` returns for a batch of frames."""

    psf: np.ndarray
    """(N, N) long-exposure PSF (mean over frames), normalised to the perfect PSF's peak."""
    coronagraph: np.ndarray
    """(N, N) long-exposure image behind the perfect coronagraph, same normalisation."""
    strehl: np.ndarray
    """(k,) on-axis Strehl of every frame; the long-exposure Strehl is its mean."""
    dark_zone: np.ndarray | None
    """(k,) mean raw contrast in the dark-zone annulus of every frame; long exposure: the mean."""
    frames: int


class FocalPlane:
    """Fraunhofer propagation of a pupil to its focal plane, with an ideal coronagraph.

    Parameters
    ----------
    amplitude : array (ny, nx)
        Pupil amplitude (a boolean mask or a float apodisation); the residual rows are given at
        its non-zero points, row-major.
    wavelength_nm : float
        Science wavelength: OPD ``w`` nm becomes phase ``2π w / λ``.
    pad : float
        Samples per λ/D in the focal plane (zero padding of the pupil); at least 2 (Nyquist).
    workers : int, optional
        Threads for ``scipy.fft``; default all cores (``-1``).
    """

    def __init__(self, amplitude: np.ndarray, wavelength_nm: float = DEFAULT_WAVELENGTH_NM,
                 pad: float = 4.0, workers: int | None = None) -> None:
        amp = np.asarray(amplitude, dtype=np.float64)
        if amp.ndim != 2:
            raise TTError(f"pupil amplitude must be a 2-D (ny, nx) array, got shape {amp.shape}")
        if not (np.isfinite(wavelength_nm) and wavelength_nm > 0):
            raise TTError(f"--wavelength must be a positive number of nm, got {wavelength_nm}")
        if not (np.isfinite(pad) and pad >= 2):
            raise TTError(f"--pad must be at least 2 samples per λ/D (Nyquist), got {pad}")
        self.wavelength_nm = float(wavelength_nm)
        self.valid = amp != 0
        self.d_pix = pupil_diameter_pixels(amp)
        ny, nx = amp.shape
        # Even N keeps the optical axis on a pixel after the shift.
        n = int(np.ceil(pad * self.d_pix))
        n += n % 2
        if n < max(ny, nx):
            raise TTError(f"the pupil array ({ny}×{nx}) is larger than the focal grid ({n}); "
                          "raise --pad")
        self.n = n
        self.q = n / self.d_pix
        self.workers = -1 if workers is None else int(workers)
        # Rows that hold the pupil: the pruned FFT transforms only these along x.
        self._rows = np.flatnonzero(self.valid.any(axis=1))
        self._r0 = int(self._rows[0])
        self._ny = int(self._rows[-1] - self._rows[0] + 1)
        self._sub = self.valid[self._r0:self._r0 + self._ny]
        self.a = amp[self.valid]  # (m,) amplitude at the valid points
        self.m = int(self.a.size)
        self._aa = float(self.a @ self.a)
        # Perfect field in the (unshifted) focal plane; its peak (on axis) is |Σ a|².
        self._fa = self._fft(self.a[None, :].astype(np.complex128))[0]
        self.peak = float(np.abs(self.a.sum()) ** 2)
        # Integer pixel offsets first, one division last: radii on ring edges stay exact.
        k = np.fft.ifftshift(np.arange(n) - n // 2).astype(np.float64)
        self._r_unshifted = np.hypot(k[:, None], k[None, :]) / self.q

    # -- geometry -------------------------------------------------------------------------
    @property
    def radius(self) -> np.ndarray:
        """(N, N) distance from the optical axis in λ/D (axis at ``(N // 2, N // 2)``)."""
        return np.fft.fftshift(self._r_unshifted)

    @property
    def extent(self) -> float:
        """Half-width of the focal field in λ/D (``N / (2q)`` = ``D_pix / 2``)."""
        return self.n / (2 * self.q)

    def coordinates(self) -> np.ndarray:
        """(N,) focal-plane coordinates along x or y in λ/D (shifted layout)."""
        return (np.arange(self.n) - self.n // 2) / self.q

    # -- propagation ----------------------------------------------------------------------
    def _fft(self, fields: np.ndarray, buf: np.ndarray | None = None) -> np.ndarray:
        """Valid-point fields ``(k, m)`` -> unshifted focal fields ``(k, N, N)`` (pruned FFT).

        ``buf`` (at least ``(k, N, N)`` complex128) is reused in place: allocating and zero
        padding a fresh array per batch cost four times the FFTs themselves.
        """
        import scipy.fft as sfft

        k = fields.shape[0]
        if buf is None:
            buf = np.empty((k, self.n, self.n), dtype=np.complex128)
        out = buf[:k]
        out.fill(0)
        rows = out[:, :self._ny, :self._sub.shape[1]]
        rows[:, self._sub] = fields
        # In place: along x on the pupil's rows only, then along y on the whole grid.
        r = sfft.fft(out[:, :self._ny, :], axis=2, workers=self.workers, overwrite_x=True)
        if not np.shares_memory(r, out):  # scipy versions that do not transform in place
            out[:, :self._ny, :] = r
        r = sfft.fft(out, axis=1, workers=self.workers, overwrite_x=True)
        return r

    def pupil_fields(self, opd_nm: np.ndarray) -> np.ndarray:
        """Complex pupil fields ``a e^{iφ}`` at the valid points, ``(k, m)``."""
        phase = (2 * np.pi / self.wavelength_nm) * np.asarray(opd_nm, dtype=np.float64)
        return self.a * np.exp(1j * phase)

    def _check(self, opd_nm: np.ndarray) -> np.ndarray:
        x = np.asarray(opd_nm)
        if x.ndim == 1:
            x = x[None, :]
        if x.ndim != 2 or x.shape[1] != self.m:
            raise TTError(f"residual rows must be (frames, {self.m}) OPD values at the valid pupil "
                          f"points, got shape {x.shape}")
        return x

    def batch_rows(self) -> int:
        """Frames per FFT batch (bounded memory)."""
        return max(1, _BATCH_BYTES // (16 * self.n * self.n))

    def strehl_frames(self, opd_nm: np.ndarray) -> np.ndarray:
        """(k,) on-axis Strehl of each frame, ``|Σ a e^{iφ}|² / |Σ a|²`` (no FFT needed)."""
        x = self._check(opd_nm)
        out = np.empty(x.shape[0])
        step = max(1, _BATCH_BYTES // (16 * self.m))
        for s in range(0, x.shape[0], step):
            e = self.pupil_fields(x[s:s + step])
            out[s:s + step] = np.abs(e.sum(axis=1)) ** 2 / self.peak
        return out

    def images(self, opd_nm: np.ndarray, coronagraph: bool = False) -> np.ndarray:
        """(k, N, N) short-exposure images (shifted), normalised to the perfect PSF's peak."""
        x = self._check(opd_nm)
        out = np.empty((x.shape[0], self.n, self.n))
        step = self.batch_rows()
        for s in range(0, x.shape[0], step):
            f = self._focal(x[s:s + step], coronagraph)
            out[s:s + step] = np.fft.fftshift(np.abs(f) ** 2, axes=(1, 2)) / self.peak
        return out

    def _focal(self, opd_nm: np.ndarray, coronagraph: bool) -> np.ndarray:
        e = self.pupil_fields(opd_nm)
        f = self._fft(e)
        if coronagraph:
            c = (e @ self.a) / self._aa  # projection on the aperture (the coherent part)
            f -= c[:, None, None] * self._fa
        return f

    def analyse(self, opd_nm: np.ndarray, dark_zone: tuple[float, float] | None = None,
                progress: object | None = None) -> FocalFrames:
        """Long-exposure PSF and coronagraphic image, per-frame Strehl and dark-zone contrast.

        Parameters
        ----------
        opd_nm : array (k, m)
            Residual OPD (nm) at the valid pupil points, one row per frame.
        dark_zone : (inner, outer), optional
            Annulus in λ/D for the per-frame mean raw contrast.
        progress : object with ``update(k)``, optional
        """
        from threadpoolctl import threadpool_limits

        # The matrix-vector products below are memory-bound: on a busy machine, waking BLAS
        # threads for each of them cost more than the products (20 ms per batch measured).
        with threadpool_limits(limits=1, user_api="blas"):
            return self._analyse(opd_nm, dark_zone, progress)

    def _analyse(self, opd_nm: np.ndarray, dark_zone: tuple[float, float] | None,
                 progress: object | None) -> FocalFrames:
        x = self._check(opd_nm)
        k = x.shape[0]
        if k == 0:
            raise TTError("no frames to propagate to the focal plane")
        P = self.n * self.n
        fa = self._fa.ravel()
        fa2 = np.abs(fa) ** 2
        psf = np.zeros(P)
        cross = np.zeros(P, dtype=np.complex128)  # Σ_k conj(c_k) F_k
        c2 = 0.0  # Σ_k |c_k|²
        strehl = np.empty(k)
        dz = None
        if dark_zone is not None:
            sel = self.dark_zone_mask(dark_zone, shifted=False).ravel()
            dz = np.empty(k)
            w_dz = sel / (sel.sum() * self.peak)
            v_dz = w_dz * fa.conj()
            a_dz = float(fa2 @ w_dz)
        step = min(self.batch_rows(), k)
        buf = np.empty((step, self.n, self.n), dtype=np.complex128)
        inten = np.empty((step, P))
        ones = np.ones(step)
        # The coronagraphic field is F − c F_A (c: the field's projection on the aperture), so
        # |F − c F_A|² = |F|² − 2 Re(conj(c) F conj(F_A)) + |c|² |F_A|²: its long exposure and
        # dark-zone means come from |F|² and matrix-vector products, without a second image pass.
        for s in range(0, k, step):
            e = self.pupil_fields(x[s:s + step])
            b = e.shape[0]
            f = self._fft(e, buf).reshape(b, P)
            c = (e @ self.a) / self._aa
            i_psf = _abs2(f, inten[:b])
            psf += ones[:b] @ i_psf
            strehl[s:s + step] = i_psf[:, 0] / self.peak
            cross += c.conj() @ f
            cc = np.abs(c) ** 2
            c2 += float(cc.sum())
            if dz is not None:
                dz[s:s + step] = (i_psf @ w_dz - 2 * (c.conj() * (f @ v_dz)).real + cc * a_dz)
            if progress is not None:
                progress.update(b)
        coro = psf - 2 * (cross * fa.conj()).real + c2 * fa2
        np.maximum(coro, 0.0, out=coro)  # rounding of the difference may dip below 0
        scale = 1.0 / (k * self.peak)
        shape = (self.n, self.n)
        return FocalFrames(np.fft.fftshift(psf.reshape(shape)) * scale,
                           np.fft.fftshift(coro.reshape(shape)) * scale, strehl, dz, k)

    def dark_zone_frames(self, opd_nm: np.ndarray, dark_zone: tuple[float, float]) -> np.ndarray:
        """(k,) mean raw contrast in the annulus of each frame (its mean: the long exposure's)."""
        return self.analyse(opd_nm, dark_zone).dark_zone  # type: ignore[return-value]

    def perfect_psf(self) -> np.ndarray:
        """(N, N) the unaberrated PSF, peak 1 on axis."""
        return np.fft.fftshift(np.abs(self._fa) ** 2) / self.peak

    def dark_zone_mask(self, dark_zone: tuple[float, float], shifted: bool = True) -> np.ndarray:
        """(N, N) bool: pixels with ``inner <= r <= outer`` (λ/D)."""
        r_in, r_out = dark_zone
        if r_out > self.extent:
            raise TTError(f"the dark zone's outer radius {r_out:g} λ/D lies outside the focal "
                          f"field (±{self.extent:g} λ/D = half the pupil samples across); use "
                          f"--dark-zone {r_in:g}:{self.extent:g} or less")
        r = self._r_unshifted
        sel = (r >= r_in) & (r <= r_out)
        if not sel.any():
            raise TTError(f"the dark zone {r_in:g}:{r_out:g} λ/D holds no focal-plane pixel; "
                          "widen it or raise --pad")
        return np.fft.fftshift(sel) if shifted else sel


def _abs2(f: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``|f|²`` into ``out`` without complex temporaries."""
    out = out.reshape(f.shape)
    np.abs(f, out=out)  # one pass, no complex temporaries (faster than re² + im² here)
    return np.square(out, out=out)


def contrast_curve(image: np.ndarray, radius: np.ndarray, bin_size: float = 0.5,
                   r_max: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Azimuthal mean of an image in rings ``[r, r + bin_size)`` (λ/D) from the axis.

    Returns
    -------
    centres : array (b,) ring centres in λ/D
    profile : array (b,) mean of the image in each ring (NaN for an empty ring)
    """
    img = np.asarray(image, dtype=np.float64).ravel()
    r = np.asarray(radius, dtype=np.float64).ravel()
    if img.shape != r.shape:
        raise TTError(f"image and radius differ in size ({img.size} vs {r.size})")
    if not bin_size > 0:
        raise TTError(f"bin size must be positive (λ/D), got {bin_size}")
    top = float(r.max()) if r_max is None else float(r_max)
    nb = int(np.ceil(top / bin_size))
    edges = np.arange(nb + 1) * bin_size
    which = np.floor(r / bin_size).astype(np.int64)
    ok = which < nb
    sums = np.bincount(which[ok], weights=img[ok], minlength=nb)
    counts = np.bincount(which[ok], minlength=nb)
    with np.errstate(invalid="ignore", divide="ignore"):
        prof = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
    return 0.5 * (edges[1:] + edges[:-1]), prof


def control_radius_from_actuators(actuators: int) -> float:
    """Control radius (λ/D) of a DM with ``actuators`` across the pupil: half of them."""
    return actuators / 2.0


def actuators_across(n_valid: int) -> int:
    """Actuators across a circular pupil estimated from the number of valid ones (``π/4 N²``)."""
    return int(round(np.sqrt(4.0 * n_valid / np.pi)))
