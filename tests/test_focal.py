"""Focal-plane metrics against HCIPy (an independent Fraunhofer propagator and perfect coronagraph),
and the Strehl ratio against the extended Maréchal approximation exp(−σ²)."""

from __future__ import annotations

import numpy as np
import pytest

from telemetry_tools.errors import TTError
from telemetry_tools.optics.focal import FocalPlane, contrast_curve, parse_dark_zone
from telemetry_tools.optics.pupil import circular_mask

hcipy = pytest.importorskip("hcipy")


def smooth_screens(mask: np.ndarray, k: int, rms_rad: float, seed: int) -> np.ndarray:
    """``k`` random low-order phase screens (rad) at the valid points, each of RMS ``rms_rad``."""
    rng = np.random.default_rng(seed)
    n = mask.shape[0]
    f = np.fft.fftfreq(n)
    filt = 1.0 / (1e-2 + np.hypot(f[:, None], f[None, :])) ** (11 / 6)
    out = []
    for _ in range(k):
        s = np.fft.ifft2(np.fft.fft2(rng.standard_normal((n, n))) * filt).real[mask]
        s -= s.mean()
        out.append(s * rms_rad / s.std())
    return np.array(out)


def hcipy_images(mask: np.ndarray, phase: np.ndarray, fp: FocalPlane):
    """HCIPy's PSF and perfect-coronagraph image of each phase row, on our focal grid."""
    n = mask.shape[0]
    pupil_grid = hcipy.make_pupil_grid(n, 1.0)  # diameter 1 → focal coordinates in λ/D
    aperture = hcipy.Field(mask.ravel().astype(float), pupil_grid)
    N, q = fp.n, fp.q
    focal_grid = hcipy.CartesianGrid(hcipy.RegularCoords(1 / q, [N, N], [-(N // 2) / q] * 2))
    prop = hcipy.FraunhoferPropagator(pupil_grid, focal_grid, focal_length=1)
    coro = hcipy.PerfectCoronagraph(aperture, order=2)
    ref = prop(hcipy.Wavefront(aperture, 1.0)).power
    psfs, coros = [], []
    for ph in phase:
        full = np.zeros(n * n)
        full[mask.ravel()] = ph
        wf = hcipy.Wavefront(aperture * np.exp(1j * hcipy.Field(full, pupil_grid)), 1.0)
        psfs.append(np.asarray(prop(wf).power).reshape(N, N) / ref.max())
        coros.append(np.asarray(prop(coro(wf)).power).reshape(N, N) / ref.max())
    return np.array(psfs), np.array(coros), focal_grid, np.asarray(ref).reshape(N, N) / ref.max()


@pytest.mark.parametrize("n_pix, pad", [(24, 4), (20, 3)])
def test_psf_strehl_and_contrast_agree_with_hcipy(n_pix, pad):
    mask = circular_mask(n_pix)
    lam = 1650.0
    phase = smooth_screens(mask, 3, 0.4, seed=n_pix)
    fp = FocalPlane(mask, wavelength_nm=lam, pad=pad, workers=1)
    opd = phase * lam / (2 * np.pi)
    psf_h, coro_h, focal_grid, ref_h = hcipy_images(mask, phase, fp)
    np.testing.assert_allclose(fp.perfect_psf(), ref_h, rtol=1e-6, atol=1e-12)
    # Short exposures and the long exposure (their mean), PSF and coronagraph.
    np.testing.assert_allclose(fp.images(opd), psf_h, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(fp.images(opd, coronagraph=True), coro_h, rtol=1e-6, atol=1e-13)
    res = fp.analyse(opd, dark_zone=(3, 8))
    np.testing.assert_allclose(res.psf, psf_h.mean(0), rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(res.coronagraph, coro_h.mean(0), rtol=1e-6, atol=1e-13)
    # Strehl: HCIPy's image at the perfect PSF's peak over that peak.
    s_h = [hcipy.get_strehl_from_focal(hcipy.Field(p.ravel(), focal_grid),
                                       hcipy.Field(ref_h.ravel(), focal_grid)) for p in psf_h]
    np.testing.assert_allclose(res.strehl, s_h, rtol=1e-6)
    np.testing.assert_allclose(fp.strehl_frames(opd), s_h, rtol=1e-6)
    # Azimuthal contrast curve: HCIPy's radial profile of its coronagraphic image.
    centres_h, prof_h, _, _ = hcipy.radial_profile(hcipy.Field(coro_h.mean(0).ravel(), focal_grid),
                                                   0.5)
    r = np.asarray(focal_grid.as_("polar").r).reshape(fp.n, fp.n)
    np.testing.assert_allclose(fp.radius, r, rtol=0, atol=1e-12)
    centres, prof = contrast_curve(res.coronagraph, fp.radius, 0.5)
    np.testing.assert_allclose(centres, centres_h, rtol=1e-12)
    np.testing.assert_allclose(prof, prof_h, rtol=1e-6)
    # The dark-zone mean is the mean of the long-exposure image over the annulus.
    dz = fp.dark_zone_mask((3, 8))
    assert res.dark_zone.mean() == pytest.approx(coro_h.mean(0)[dz].mean(), rel=1e-6)


def test_flat_wavefront_is_perfect_and_fully_suppressed():
    mask = circular_mask(24)
    fp = FocalPlane(mask, 1650.0, pad=4)
    res = fp.analyse(np.zeros((2, int(mask.sum()))), dark_zone=(3, 10))
    assert res.strehl == pytest.approx([1.0, 1.0], rel=1e-12)
    assert res.psf[fp.n // 2, fp.n // 2] == pytest.approx(1.0, rel=1e-12)
    assert res.coronagraph.max() < 1e-14  # the perfect coronagraph removes a flat field
    # a pure piston is a global phase: same images
    res_p = fp.analyse(np.full((1, int(mask.sum())), 123.0), dark_zone=(3, 10))
    assert res_p.strehl[0] == pytest.approx(1.0, rel=1e-12)
    assert res_p.coronagraph.max() < 1e-14
    # q = pad samples per λ/D: the first dark ring of an Airy pattern sits at 1.22 λ/D
    x = fp.coordinates()
    cut = fp.perfect_psf()[fp.n // 2]
    right = cut[fp.n // 2:]
    first_min = x[fp.n // 2:][np.argmax(np.diff(right) > 0)]
    assert first_min == pytest.approx(1.22, abs=0.25)


@pytest.mark.parametrize("sigma", [0.05, 0.15, 0.3])
def test_strehl_follows_marechal(sigma):
    mask = circular_mask(32)
    lam = 1000.0
    phase = smooth_screens(mask, 200, sigma, seed=int(sigma * 100))
    fp = FocalPlane(mask, lam, pad=2)
    s = fp.analyse(phase * lam / (2 * np.pi)).strehl.mean()
    assert s == pytest.approx(np.exp(-sigma ** 2), rel=0.10)
    assert s < 1.0


def test_halo_grows_with_the_residual_and_sits_where_the_phase_has_power():
    """A sine ripple of k cycles across the pupil puts speckles at ±k λ/D."""
    n = 32
    mask = circular_mask(n)
    x = (np.arange(n) - (n - 1) / 2)[None, :].repeat(n, 0)[mask]
    fp = FocalPlane(mask, 1000.0, pad=4)
    k = 6
    opd = 20.0 * np.sin(2 * np.pi * k * x / n)[None, :]
    img = fp.analyse(opd).coronagraph
    iy, ix = np.unravel_index(np.argmax(img), img.shape)
    assert iy == fp.n // 2
    assert abs(abs(ix - fp.n // 2) / fp.q - k) < 0.3
    small = fp.analyse(opd / 2, dark_zone=(4, 8)).dark_zone.mean()
    big = fp.analyse(opd, dark_zone=(4, 8)).dark_zone.mean()
    assert big == pytest.approx(4 * small, rel=0.05)  # speckle intensity ∝ amplitude²


def test_bad_input_is_one_line():
    mask = circular_mask(16)
    with pytest.raises(TTError, match="dark zone"):
        FocalPlane(mask, 1650.0, pad=4).dark_zone_mask((3, 10))  # field is ±8 λ/D
    with pytest.raises(TTError, match="pad"):
        FocalPlane(mask, 1650.0, pad=1)
    with pytest.raises(TTError, match="wavelength"):
        FocalPlane(mask, -1.0)
    with pytest.raises(TTError, match="INNER:OUTER"):
        parse_dark_zone("3-10")
    with pytest.raises(TTError, match="inner < outer"):
        parse_dark_zone("10:3")
    assert parse_dark_zone("3:10") == (3.0, 10.0)
    with pytest.raises(TTError, match="valid pupil"):
        FocalPlane(mask, 1650.0).analyse(np.zeros((2, 5)))


def exact_frames(amp: np.ndarray, opd: np.ndarray, lam: float, n: int, dz: np.ndarray):
    """Per frame: the zero-padded 2-D FFT of the pupil field and of the perfect coronagraph's
    field ``E − A ⟨A, E⟩ / ⟨A, A⟩`` (the definitions, no algebra), normalised to the perfect
    PSF's peak; returns the long exposures, per-frame Strehl and dark-zone means."""
    valid = amp != 0
    a = amp[valid]
    peak = abs(a.sum()) ** 2
    psf, coro, strehl, dzm = np.zeros((n, n)), np.zeros((n, n)), [], []
    for row in opd:
        e = np.zeros(amp.shape, complex)
        e[valid] = a * np.exp(2j * np.pi * row / lam)
        i_psf = np.abs(np.fft.fft2(e, s=(n, n))) ** 2 / peak
        ec = e - amp * (np.vdot(a, e[valid]) / (a @ a))
        i_coro = np.fft.fftshift(np.abs(np.fft.fft2(ec, s=(n, n))) ** 2 / peak)
        psf += np.fft.fftshift(i_psf)
        coro += i_coro
        strehl.append(i_psf[0, 0])
        dzm.append(i_coro[dz].mean())
    return psf / len(opd), coro / len(opd), np.array(strehl), np.array(dzm)


def small_residuals(valid: np.ndarray, k: int, rms_nm: float, seed: int) -> np.ndarray:
    """Frames of a small, mostly high-order residual: a deep coronagraphic image (contrast
    ~1e-6 of the PSF peak), where rounding in the image shows first."""
    rng = np.random.default_rng(seed)
    ny, nx = valid.shape
    fy, fx = np.meshgrid(np.fft.fftfreq(ny), np.fft.fftfreq(nx), indexing="ij")
    filt = 1.0 / (0.05 + np.hypot(fy, fx))
    out = [np.fft.ifft2(np.fft.fft2(rng.standard_normal((ny, nx))) * filt).real[valid]
           for _ in range(k)]
    out = np.array(out)
    return out * rms_nm / out.std()


def offset_apodised_pupil() -> np.ndarray:
    """An obstructed, apodised, non-square pupil off-centre in a larger array."""
    amp = np.zeros((30, 36))
    yy, xx = np.mgrid[:23, :27]
    r = np.hypot((yy - 11) / 11.5, (xx - 13) / 13.5)
    amp[3:26, 5:32] = np.where((r <= 1) & (r > 0.3), 1.0 - 0.4 * r ** 2, 0.0)
    return amp


@pytest.mark.parametrize("which, pad, frames", [("circle", 4.0, 300), ("offset", 4.0, 150),
                                                ("offset", 2.5, 61), ("circle", 2.0, 40)])
def test_analyse_equals_the_per_frame_fft_of_each_field(which, pad, frames):
    """Long exposures from the autocorrelation grid, the coronagraph as a rank-1 update there,
    and the dark-zone weights: the same numbers as a zero-padded FFT per frame, to 1e-9 of every
    pixel (also the faint ones of a deep coronagraphic image) and 1e-11 of each frame's value.
    300 frames cross blocks and a partial FFT batch on more than one thread."""
    amp = circular_mask(24).astype(float) if which == "circle" else offset_apodised_pupil()
    lam = 1650.0
    valid = amp != 0
    opd = small_residuals(valid, frames, 3.0, seed=frames)
    fp = FocalPlane(amp, lam, pad=pad, workers=2)
    zone = (2.0, 0.9 * fp.extent)
    mask = fp.dark_zone_mask(zone)
    psf, coro, strehl, dzm = exact_frames(amp, opd, lam, fp.n, mask)
    assert coro.max() < 1e-2 * psf.max() and coro.min() < 1e-7 * psf.max()  # a deep image
    res = fp.analyse(opd, dark_zone=zone)
    np.testing.assert_allclose(res.strehl, strehl, rtol=1e-12)
    np.testing.assert_allclose(res.dark_zone, dzm, rtol=1e-11)
    np.testing.assert_allclose(res.psf, psf, rtol=1e-9, atol=1e-15 * psf.max())
    np.testing.assert_allclose(res.coronagraph, coro, rtol=1e-9, atol=1e-15 * coro.max())
    _, c_exact = contrast_curve(coro, fp.radius, 0.5, r_max=fp.extent)
    _, c_ours = contrast_curve(res.coronagraph, fp.radius, 0.5, r_max=fp.extent)
    np.testing.assert_allclose(c_ours, c_exact, rtol=1e-9, atol=1e-15 * coro.max())


def test_analyse_is_the_same_on_any_thread_count_and_with_a_basis():
    """Blocks are summed in block order (bitwise the same on 1 or 2 threads); coefficients on a
    basis (DM influence functions) give the OPD path's numbers."""
    mask = circular_mask(20)
    m = int(mask.sum())
    rng = np.random.default_rng(5)
    basis = rng.standard_normal((30, m)) * 5.0
    coeffs = rng.standard_normal((270, 30))
    one = FocalPlane(mask, 1650.0, pad=4, workers=1).analyse(coeffs @ basis, dark_zone=(2, 8))
    two = FocalPlane(mask, 1650.0, pad=4, workers=2).analyse(coeffs @ basis, dark_zone=(2, 8))
    for f in ("psf", "coronagraph", "strehl", "dark_zone"):
        assert np.array_equal(getattr(one, f), getattr(two, f)), f
    b = FocalPlane(mask, 1650.0, pad=4).analyse(coeffs, dark_zone=(2, 8), basis=basis)
    for f in ("psf", "coronagraph", "strehl", "dark_zone"):
        np.testing.assert_allclose(getattr(b, f), getattr(one, f), rtol=1e-10,
                                   atol=1e-15 * getattr(one, f).max(), err_msg=f)
    with pytest.raises(TTError, match="basis"):
        FocalPlane(mask, 1650.0).analyse(coeffs[:, :29], basis=basis)
    # Short exposures: both images from one FFT, as images() gives them one at a time.
    psf, coro = FocalPlane(mask, 1650.0).image_pairs(coeffs[:3] @ basis)
    fp = FocalPlane(mask, 1650.0)
    np.testing.assert_allclose(psf, fp.images(coeffs[:3] @ basis), rtol=1e-12, atol=1e-16)
    np.testing.assert_allclose(coro, fp.images(coeffs[:3] @ basis, coronagraph=True),
                               rtol=1e-9, atol=1e-16)


@pytest.mark.parametrize("which, rms_nm, basis", [("circle", 3.0, False), ("circle", 3.0, True),
                                                  ("offset", 60.0, False)])
def test_float32_ffts_stay_within_1e4_of_float64(which, rms_nm, basis):
    """``precision="float32"`` (complex64 intensity-grid FFTs, an option of ``FocalConfig``): the
    per-frame Strehl is float64's bit for bit (it needs no FFT), and the per-frame dark-zone
    contrast, its mean and median, the long-exposure PSF, coronagraphic image and contrast
    curve stay within 1e-4 relative of float64 (and of the exact per-frame FFTs) on a deep
    coronagraphic image and on a strong residual (Strehl ~0.5); the bound holds with room
    (measured ~1e-7)."""
    amp = circular_mask(24).astype(float) if which == "circle" else offset_apodised_pupil()
    lam = 1650.0
    valid = amp != 0
    opd = small_residuals(valid, 300, rms_nm, seed=7)
    kw: dict = {}
    rows = opd
    if basis:  # coefficients on a basis that spans the residuals: the DM-log path
        b = np.linalg.qr(opd[:200].T)[0].T * 10.0  # (200, m) orthogonal rows
        rows, kw = np.linalg.lstsq(b.T, opd.T, rcond=None)[0].T, {"basis": b}
        opd = rows @ b  # what the basis spans (the first 200 frames exactly)
    f64 = FocalPlane(amp, lam, pad=4.0, workers=2)
    f32 = FocalPlane(amp, lam, pad=4.0, workers=2, precision="float32")
    zone = (2.0, 0.9 * f64.extent)
    a, s = f64.analyse(rows, dark_zone=zone, **kw), f32.analyse(rows, dark_zone=zone, **kw)
    assert np.array_equal(s.strehl, a.strehl)
    np.testing.assert_allclose(s.dark_zone, a.dark_zone, rtol=1e-4)
    assert np.median(s.dark_zone) == pytest.approx(np.median(a.dark_zone), rel=1e-4)
    assert s.dark_zone.mean() == pytest.approx(a.dark_zone.mean(), rel=1e-4)
    for f in ("psf", "coronagraph"):
        x, y = getattr(s, f), getattr(a, f)
        assert np.abs(x - y).max() < 1e-4 * y.max(), f
    _, c64 = contrast_curve(a.coronagraph, f64.radius, 0.5, r_max=f64.extent)
    _, c32 = contrast_curve(s.coronagraph, f64.radius, 0.5, r_max=f64.extent)
    np.testing.assert_allclose(c32, c64, rtol=1e-4)
    # Against the definitions (zero-padded FFT per frame), the same bound.
    psf, coro, _, dzm = exact_frames(amp, opd, lam, f64.n, f64.dark_zone_mask(zone))
    np.testing.assert_allclose(s.dark_zone, dzm, rtol=1e-4)
    assert np.abs(s.coronagraph - coro).max() < 1e-4 * coro.max()
    # Rounding does show (the test would see a float32 path that is not one).
    assert not np.array_equal(s.dark_zone, a.dark_zone)
    with pytest.raises(TTError, match="precision"):
        FocalPlane(amp, lam, precision="float16")


def test_image_pairs_in_float32_are_the_float64_images_rounded_without_a_float64_stack():
    """Short exposures kept for the recording: ``dtype=float32`` gives float64's images
    rounded (bit for bit what ``astype`` gave) and allocates less than the float64 stack
    (one reused FFT buffer, no float64 copies of the images)."""
    import tracemalloc

    mask = circular_mask(24)
    opd = small_residuals(mask, 600, 20.0, seed=2)
    fp = FocalPlane(mask, 1650.0)
    psf, coro = fp.image_pairs(opd)
    tracemalloc.start()
    try:
        p32, c32 = fp.image_pairs(opd, dtype=np.float32)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert p32.dtype == c32.dtype == np.float32
    assert np.array_equal(p32, psf.astype(np.float32))
    assert np.array_equal(c32, coro.astype(np.float32))
    # both float32 stacks and the batch buffers: less than the two float64 stacks alone
    assert peak < 0.75 * (psf.nbytes + coro.nbytes), (peak, psf.nbytes)


def test_analyse_reuses_its_work_arrays_from_call_to_call_and_across_precisions():
    """One ``FocalPlane`` analyses every controller's residuals: the second call takes the
    first call's work arrays (no new pages) and gives the same numbers bit for bit; switching
    the precision rebuilds them."""
    mask = circular_mask(20)
    rng = np.random.default_rng(8)
    opd = rng.standard_normal((300, int(mask.sum()))) * 20.0
    fp = FocalPlane(mask, 1650.0, pad=4, workers=2)
    first = fp.analyse(opd, dark_zone=(2, 8))
    kept = {id(w.e) for w in fp._free_work}
    assert 1 <= len(kept) <= 2  # one set per block running at once
    again = fp.analyse(opd, dark_zone=(2, 8))
    assert {id(w.e) for w in fp._free_work} == kept
    for f in ("psf", "coronagraph", "strehl", "dark_zone"):
        assert np.array_equal(getattr(first, f), getattr(again, f)), f
    fp.precision = "float32"
    single = fp.analyse(opd, dark_zone=(2, 8))
    ref = FocalPlane(mask, 1650.0, pad=4, workers=2, precision="float32").analyse(
        opd, dark_zone=(2, 8))
    assert all(w.grid.dtype == np.complex64 for w in fp._free_work)
    for f in ("psf", "coronagraph", "strehl", "dark_zone"):
        assert np.array_equal(getattr(single, f), getattr(ref, f)), f
