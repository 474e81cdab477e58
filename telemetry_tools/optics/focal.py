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

:meth:`FocalPlane.analyse` (many frames, long exposures) goes further. ``|F|²`` is the transform of
the field's autocorrelation, whose lags span ``2w − 1`` samples for a pupil ``w`` samples wide, so
the intensity on a grid of ``M ≥ 2w − 1`` (96² instead of 192² for a 48-sample pupil at 4 samples
per λ/D) holds all of it: the long exposure on the ``N`` grid follows from the ``M``-grid sum by
one inverse and one forward transform, and a frame's mean over the dark zone is a weighted sum of
its ``M``-grid intensity (weights computed once). The coronagraph's cross terms are linear in the
field, so they are sums over the pupil points (no FFT at all).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError

#: Default science wavelength (nm): H band, where high-contrast imagers observe.
DEFAULT_WAVELENGTH_NM = 1650.0

# Complex focal-plane samples per batch (16 bytes each): ~4 MB keeps a batch in cache (measured
# fastest at 24 and 48 px among 1, 4, 16 and 64 MB).
_BATCH_BYTES = 4 * 2**20
# ``analyse``: frames per block (one block per thread at a time; the OPD of a block is one
# GEMM) and frames per FFT batch on the intensity grid.
_BLOCK_ROWS = 128
_GRID_FRAMES = 8
#: Precisions of the per-frame FFTs of ``FocalPlane.analyse``.
PRECISIONS = ("float64", "float32")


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
        Threads for ``analyse`` (blocks of frames) and ``scipy.fft``; default all cores (``-1``).
    precision : {"float64", "float32"}
        Precision of the per-frame FFTs of :meth:`analyse` (the pupil fields, Strehl, the
        coronagraph's projection and every sum stay float64; only the intensity-grid transforms
        run in complex64 with ``"float32"``: 1.7 times faster, within 1e-6 relative on the bench
        log, tested to 1e-4).
    """

    def __init__(self, amplitude: np.ndarray, wavelength_nm: float = DEFAULT_WAVELENGTH_NM,
                 pad: float = 4.0, workers: int | None = None,
                 precision: str = "float64") -> None:
        amp = np.asarray(amplitude, dtype=np.float64)
        if amp.ndim != 2:
            raise TTError(f"pupil amplitude must be a 2-D (ny, nx) array, got shape {amp.shape}")
        if not (np.isfinite(wavelength_nm) and wavelength_nm > 0):
            raise TTError(f"--wavelength must be a positive number of nm, got {wavelength_nm}")
        if not (np.isfinite(pad) and pad >= 2):
            raise TTError(f"--pad must be at least 2 samples per λ/D (Nyquist), got {pad}")
        if precision not in PRECISIONS:
            raise TTError(f"focal-plane precision must be one of {', '.join(PRECISIONS)}, got "
                          f"{precision!r}")
        self.precision = precision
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
        # The intensity grid of ``analyse``: M ≥ 2w − 1 holds the autocorrelation of a field w
        # samples wide without aliasing (N itself if no smaller fast size exists).
        import scipy.fft as sfft

        rr, cc = np.nonzero(self.valid)
        cols = np.flatnonzero(self.valid.any(axis=0))
        self._c0 = int(cols[0])
        self._nx = int(cols[-1] - cols[0] + 1)
        self._my = min(sfft.next_fast_len(2 * self._ny - 1), n)
        self._mx = min(sfft.next_fast_len(2 * self._nx - 1), n)
        self._pos = (rr - self._r0) * self._mx + (cc - self._c0)  # valid points in the M grid
        # Lags −(w−1) … w−1 at their places on the M and N grids.
        self._lag_m = (_lag_index(self._ny, self._my), _lag_index(self._nx, self._mx))
        self._lag_n = (_lag_index(self._ny, n), _lag_index(self._nx, n))
        self._dz_cache: dict[tuple[float, float], np.ndarray] = {}
        self._free_work: list[SimpleNamespace] = []  # analyse's work arrays, kept
        self._a_col = self.a[:, None]
        self._a_c = self.a.astype(np.complex128)
        self._ones_m = np.ones(self.a.size)
        self._pos_box = (rr - self._r0) * self._nx + (cc - self._c0)  # valid points in the box
        box = np.zeros((self._ny, self._nx))
        box[rr - self._r0, cc - self._c0] = self.a
        self._ga = sfft.fft2(box, s=(self._my, self._mx)).ravel()  # the aperture, M grid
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

    def _check(self, opd_nm: np.ndarray, basis: np.ndarray | None = None) -> np.ndarray:
        x = np.asarray(opd_nm)
        if x.ndim == 1:
            x = x[None, :]
        if basis is not None:
            if basis.ndim != 2 or basis.shape[1] != self.m or x.ndim != 2 \
                    or x.shape[1] != basis.shape[0]:
                raise TTError(f"rows of {x.shape[-1]} coefficients do not fit a basis of shape "
                              f"{basis.shape} over the {self.m} valid pupil points")
            return x
        if x.ndim != 2 or x.shape[1] != self.m:
            raise TTError(f"residual rows must be (frames, {self.m}) OPD values at the valid pupil "
                          f"points, got shape {x.shape}")
        return x

    def _threads(self) -> int:
        """Threads ``analyse`` runs on (``workers``, or the cores this process may use)."""
        if self.workers > 0:
            return self.workers
        try:
            return len(os.sched_getaffinity(0))  # the cores this process may use
        except AttributeError:  # not on every platform
            return os.cpu_count() or 1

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

    def image_pairs(self, opd_nm: np.ndarray, dtype: Any = np.float64
                    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`images` without and with the coronagraph, from one FFT per frame.

        ``dtype`` of the returned images (computed in float64 either way; ``float32`` stores
        them without a float64 copy of the whole stack).
        """
        x = self._check(opd_nm)
        psf = np.empty((x.shape[0], self.n, self.n), dtype=dtype)
        coro = np.empty_like(psf)
        step = self.batch_rows()
        buf = np.empty((min(step, x.shape[0]), self.n, self.n), dtype=np.complex128)
        for s in range(0, x.shape[0], step):
            e = self.pupil_fields(x[s:s + step])
            f = self._fft(e, buf)
            psf[s:s + step] = np.fft.fftshift(np.abs(f) ** 2, axes=(1, 2)) / self.peak
            f -= ((e @ self.a) / self._aa)[:, None, None] * self._fa
            coro[s:s + step] = np.fft.fftshift(np.abs(f) ** 2, axes=(1, 2)) / self.peak
        return psf, coro

    def _focal(self, opd_nm: np.ndarray, coronagraph: bool) -> np.ndarray:
        e = self.pupil_fields(opd_nm)
        f = self._fft(e)
        if coronagraph:
            c = (e @ self.a) / self._aa  # projection on the aperture (the coherent part)
            f -= c[:, None, None] * self._fa
        return f

    def analyse(self, opd_nm: np.ndarray, dark_zone: tuple[float, float] | None = None,
                progress: object | None = None, basis: np.ndarray | None = None) -> FocalFrames:
        """Long-exposure PSF and coronagraphic image, per-frame Strehl and dark-zone contrast.

        Parameters
        ----------
        opd_nm : array (k, m)
            Residual OPD (nm) at the valid pupil points, one row per frame; with ``basis``,
            ``(k, p)`` coefficients on it.
        dark_zone : (inner, outer), optional
            Annulus in λ/D for the per-frame mean raw contrast.
        progress : object with ``update(k)``, optional
        basis : array (p, m), optional
            OPD (nm) per unit coefficient at the valid points (e.g. influence functions): the
            OPD of a frame is ``row @ basis``, formed a block of frames at a time.
        """
        from threadpoolctl import threadpool_limits

        b = None if basis is None else np.asarray(basis, dtype=np.float64)
        # Blocks of frames run one per thread, so BLAS runs on one thread in each.
        with threadpool_limits(limits=1, user_api="blas"):
            return self._analyse(opd_nm, dark_zone, progress, b)

    def _analyse(self, opd_nm: np.ndarray, dark_zone: tuple[float, float] | None,
                 progress: object | None, basis: np.ndarray | None = None) -> FocalFrames:
        from concurrent.futures import ThreadPoolExecutor

        import scipy.fft as sfft

        x = self._check(opd_nm, basis)
        k = x.shape[0]
        if k == 0:
            raise TTError("no frames to propagate to the focal plane")
        v = self._dark_zone_weights(dark_zone) if dark_zone is not None else None
        step = min(_BLOCK_ROWS, k)
        starts = range(0, k, step)
        threads = max(1, min(self._threads(), len(starts)))
        basis_t = None if basis is None else basis.T  # a view: BLAS takes it transposed

        def one(s: int) -> tuple[Any, ...]:
            work = self._take_work()
            try:
                return self._block(x[s:s + step], basis_t, v, work)
            finally:
                self._free_work.append(work)  # list.append: atomic, no lock needed

        size = self._my * self._mx
        s_coro = np.zeros(size)  # Σ_k |G_k − c_k G_A|² on the M grid
        ce = np.zeros(self.m, dtype=np.complex128)  # Σ_k conj(c_k) (e_k − c_k a), pupil plane
        c2 = 0.0  # Σ_k |c_k|²
        strehl = np.empty(k)
        dz = np.empty(k) if v is not None else None
        # Blocks run on the threads (numpy, BLAS and the FFT release the GIL), but their sums
        # are added here in block order, so the result does not depend on the thread count.
        with ThreadPoolExecutor(threads) if threads > 1 else _Inline() as pool:
            results = _in_order(pool, one, starts, 2 * threads)
            for s, (sc_b, ce_b, c2_b, st_b, dz_b) in zip(starts, results, strict=True):
                s_coro += sc_b
                ce += ce_b
                c2 += c2_b
                strehl[s:s + step] = st_b
                if dz is not None:
                    dz[s:s + step] = dz_b
                if progress is not None:
                    progress.update(len(st_b))  # type: ignore[attr-defined]
        # The field is the coronagraphic one plus its coherent part, G = G_c + c G_A, so
        # Σ|G|² = Σ|G_c|² + Σ|c|² |G_A|² + 2 Re(conj(G_A) Σ conj(c) G_c), and the last sum is
        # the transform of Σ conj(c) e_c (linear): the PSF needs no second intensity per frame.
        box = np.zeros((self._ny, self._nx), dtype=np.complex128)
        box.reshape(-1)[self._pos_box] = ce
        cross = sfft.fft2(box, s=(self._my, self._mx)).ravel()
        s_psf = s_coro + c2 * np.abs(self._ga) ** 2 + 2 * (self._ga.conj() * cross).real
        scale = 1.0 / (k * self.peak)
        return FocalFrames(self._long_exposure(s_psf) * scale,
                           self._long_exposure(s_coro) * scale, strehl, dz, k)

    def _block(self, rows: np.ndarray, basis_t: np.ndarray | None, v: np.ndarray | None,
               local: SimpleNamespace) -> tuple[Any, ...]:
        """One block of frames: its coronagraphic M-grid intensity sum, the sums the PSF needs,
        and the per-frame values.

        Arrays are frames-last, ``(point, frame)``: placing the pupil points on the grid is
        then a copy of contiguous rows (six times faster than a scatter into frames-first rows),
        the FFTs run along the leading axes with the frames as contiguous lanes, and every
        elementwise pass runs over one contiguous array.
        """
        import scipy.fft as sfft
        from scipy.linalg import blas

        k = rows.shape[0]
        my, mx, wy, m = self._my, self._mx, self._ny, self.m
        size = my * mx
        single = self.precision == "float32"
        if getattr(local, "single", None) is not single:  # buffers of one block at a time
            local.single = single
            local.phase = np.empty(m * _BLOCK_ROWS)
            local.e = np.empty(m * _BLOCK_ROWS, dtype=np.complex128)
            local.grid = np.empty(size * _GRID_FRAMES,
                                  dtype=np.complex64 if single else np.complex128)
            # float32 FFTs: their intensities are squared and summed in float64 here
            local.i64 = np.empty(2 * size * _GRID_FRAMES) if single else None
            local.ones = np.ones(2 * _GRID_FRAMES)
        phase = local.phase[:m * k].reshape(m, k)
        k2 = 2 * np.pi / self.wavelength_nm
        if basis_t is not None:
            np.matmul(basis_t, rows.T, out=phase)
            phase *= k2
        else:
            np.multiply(rows.T, k2, out=phase, dtype=np.float64)  # float32 rows: in float64
        e = local.e[:m * k].reshape(m, k)
        np.cos(phase, out=e.real)
        np.sin(phase, out=e.imag)
        e *= self._a_col
        strehl = np.abs(self._ones_m @ e) ** 2 / self.peak  # on axis: |Σ e|² / |Σ a|²
        c = (self.a @ e) / self._aa  # (k,) each field's projection on the aperture
        # The perfect coronagraph in the pupil, e − a c (a rank-1 update, in place).
        r = blas.zgeru(x=c, y=self._a_c, a=e.T, alpha=-1.0, overwrite_a=1)
        if not np.shares_memory(r, e):
            e[...] = r.T
        ce = e @ c.conj()
        s_coro = np.zeros(size)
        dz = np.empty(k) if v is not None else None
        for s in range(0, k, _GRID_FRAMES):
            b = min(_GRID_FRAMES, k - s)
            g = local.grid[:size * b].reshape(my, mx, b)
            g.fill(0)
            g[:wy].reshape(wy * mx, b)[self._pos] = e[:, s:s + b]
            # Pruned, in place: along x on the pupil's rows only, then along y.
            r = sfft.fft(g[:wy], axis=1, workers=1, overwrite_x=True)
            if not np.shares_memory(r, g):  # scipy versions that do not transform in place
                g[:wy] = r
            r = sfft.fft(g, axis=0, workers=1, overwrite_x=True)
            if not np.shares_memory(r, g):
                g[...] = r
            if single:
                ic = local.i64[:2 * size * b].reshape(size, 2 * b)
                ic[...] = g.reshape(size, b).view(np.float32)  # (point, re/im of each frame)
            else:
                ic = g.reshape(size, b).view(np.float64)  # (point, re/im of each frame)
            np.square(ic, out=ic)
            s_coro += ic @ local.ones[:2 * b]
            if dz is not None:
                d = v @ ic
                dz[s:s + b] = d[0::2] + d[1::2]
        return s_coro, ce, float(np.sum(np.abs(c) ** 2)), strehl, dz

    def _take_work(self) -> SimpleNamespace:
        """Work arrays for one block, from the ones earlier blocks (and earlier ``analyse``
        calls) returned: a replay analyses several controllers' residuals with one
        ``FocalPlane``, and fresh arrays per call were new pages each time."""
        try:
            return self._free_work.pop()  # atomic: each set is used by one block at a time
        except IndexError:
            return SimpleNamespace()

    def _long_exposure(self, s: np.ndarray) -> np.ndarray:
        """(N, N) shifted image from its M-grid intensity sum: the autocorrelation (inverse
        M-grid transform) placed on the N grid's lags and transformed there."""
        import scipy.fft as sfft

        acorr = sfft.ifft2(s.reshape(self._my, self._mx), workers=self.workers)
        full = np.zeros((self.n, self.n), dtype=np.complex128)
        full[np.ix_(*self._lag_n)] = acorr[np.ix_(*self._lag_m)]
        img = sfft.fft2(full, workers=self.workers, overwrite_x=True).real
        np.maximum(img, 0.0, out=img)  # an intensity: rounding must not make it negative
        return np.fft.fftshift(img)

    def _dark_zone_weights(self, dark_zone: tuple[float, float]) -> np.ndarray:
        """Weights ``V`` on the M grid with ``V · |G|²`` = the frame's mean
        over the dark zone of its N-grid image (normalised to the perfect PSF's peak).

        That mean is ``Σ_τ A(τ) Ŵ(τ)`` (``A``: the field's autocorrelation, ``Ŵ``: the
        transform of the zone's weights), so ``V`` is the inverse M-grid transform of ``Ŵ`` on
        the lags. Computed once per dark zone.
        """
        import scipy.fft as sfft

        key = (float(dark_zone[0]), float(dark_zone[1]))
        if key not in self._dz_cache:
            sel = self.dark_zone_mask(dark_zone, shifted=False)
            what = sfft.fft2(sel / (sel.sum() * self.peak))
            wm = np.zeros((self._my, self._mx), dtype=np.complex128)
            wm[np.ix_(*self._lag_m)] = what[np.ix_(*self._lag_n)]
            v = sfft.ifft2(wm).real.ravel()  # real: the weights are real, so Ŵ is Hermitian
            self._dz_cache[key] = v
        return self._dz_cache[key]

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


def _lag_index(w: int, size: int) -> np.ndarray:
    """Indices of the lags 0 … w−1, −(w−1) … −1 on a periodic grid of ``size`` samples."""
    return np.r_[0:w, size - w + 1:size].astype(np.int64)


class _Inline:
    """A stand-in for ``ThreadPoolExecutor`` that runs each call on the calling thread."""

    def __enter__(self) -> _Inline:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def submit(self, fn: Any, *args: Any) -> Any:
        from concurrent.futures import Future

        f: Future = Future()
        f.set_result(fn(*args))
        return f


def _in_order(pool: Any, fn: Any, items: Any, ahead: int) -> Any:
    """``fn(item)`` of every item, in order, at most ``ahead`` submitted but not yet taken
    (bounds the memory of results waiting to be summed)."""
    from collections import deque

    queue: deque = deque()
    for item in items:
        queue.append(pool.submit(fn, item))
        if len(queue) >= ahead:
            yield queue.popleft().result()
    while queue:
        yield queue.popleft().result()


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
