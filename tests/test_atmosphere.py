"""Physics of the frozen-flow simulator: structure functions, layers, motion, seeds, memory."""

import math
import tracemalloc

import numpy as np
import pytest
from scipy import integrate, special

from telemetry_tools.errors import TTError
from telemetry_tools.optics.atmosphere import FrozenFlow
from telemetry_tools.optics.screens import _ExtrudedScreen
from telemetry_tools.optics.turbulence import KOLMOGOROV, Layer, structure_function

# Cn2 power spectrum of phase: W(f) = C r0^(-5/3) (f^2 + 1/L0^2)^(-11/6), f in cycles/m.
PSD_C = (math.gamma(11 / 6) ** 2 / (2 * math.pi ** (11 / 3))
         * (24 / 5 * math.gamma(6 / 5)) ** (5 / 6))


def sf_from_psd(r, r0, L0):  # noqa: N803
    """D(r) = 2 int (1 - J0(2 pi f r)) W(f) 2 pi f df, integrated numerically (independent of
    the closed forms in the module); beyond f = 200 / r the J0 term is dropped and the rest is
    integrated analytically."""
    k2 = 0.0 if math.isinf(L0) else 1.0 / L0**2
    amp = PSD_C * r0 ** (-5 / 3)

    def integrand(f):
        x = 2 * np.pi * f * r
        # 1 - J0(x) without cancellation at small x (series to x^6)
        one_minus_j0 = x * x / 4 - x**4 / 64 + x**6 / 2304 if x < 0.05 else 1 - special.j0(x)
        return 4 * np.pi * amp * one_minus_j0 * f * (f * f + k2) ** (-11 / 6)

    # f = t^3 on [0, 1/r] removes the integrable f^(-2/3) singularity at 0 (Kolmogorov).
    total = integrate.quad(lambda t: integrand(t**3) * 3 * t * t, 0.0, r ** (-1 / 3),
                           epsabs=0, epsrel=1e-10, limit=200)[0]
    edges = np.arange(1, 201) / r
    total += sum(integrate.quad(integrand, a, b, epsabs=0, epsrel=1e-10)[0]
                 for a, b in zip(edges[:-1], edges[1:], strict=True))
    return total + 4 * np.pi * amp * 0.6 * (edges[-1] ** 2 + k2) ** (-5 / 6)


def mean_sf(frames, lags):
    """Structure function of frames (k, n, n) at pixel lags, averaged over x and y."""
    out = []
    for s in lags:
        dx = np.mean((frames[:, :, s:] - frames[:, :, :-s]) ** 2)
        dy = np.mean((frames[:, s:, :] - frames[:, :-s, :]) ** 2)
        out.append(0.5 * (dx + dy))
    return np.array(out)


def bilinear_expectation(lags, dx, r0, L0=math.inf):  # noqa: N803
    """Mean (x, y) structure function of frames that are bilinear interpolations of a pixel
    screen at a uniformly distributed fraction f along x (wind along x): each value is
    (1-f) a + f b, so D_x(s) = <(1-f)^2 + f^2> D(s) + <2f(1-f)> (D(s-1) + D(s+1) - 2 D(1)) / 2
    and D_y(s) = <(1-f)^2 + f^2> D(s) + <2f(1-f)> (D(sqrt(s^2+1)) - D(1)), with averages 2/3, 1/3.
    """
    s = np.asarray(lags, dtype=float)

    def d(r):
        return structure_function(np.asarray(r) * dx, r0, L0)

    d_x = 2 / 3 * d(s) + 1 / 6 * (d(s - 1) + d(s + 1) - 2 * d(1))
    d_y = 2 / 3 * d(s) + 1 / 3 * (d(np.sqrt(s * s + 1)) - d(1))
    return 0.5 * (d_x + d_y)


def box_expectation(lags, dx, r0, h, L, L0=math.inf):  # noqa: N803
    """Mean (x, y) structure function of frames whose samples are averages of L point samples
    h pixels apart along x (the wind), point samples across it (``motion = "box"``): with
    triangular weights w_d = (L - |d|) / L^2 on the fine lags d h,
    D_x(s) = sum w_d (D(s + d h) - D(|d| h)) and D_y(s) = sum w_d (D(sqrt(s^2 + (d h)^2)) - D(|d| h)).
    """
    s = np.asarray(lags, dtype=float)[:, None]
    d = np.arange(-(L - 1), L)[None, :]
    w = (L - np.abs(d)) / L**2

    def sf(r):
        return structure_function(np.abs(r) * dx, r0, L0)

    d_x = np.sum(w * (sf(s + d * h) - sf(d * h)), axis=1)
    d_y = np.sum(w * (sf(np.hypot(s, d * h)) - sf(d * h)), axis=1)
    return 0.5 * (d_x + d_y)


def fresh_screens(n, r0, direction=0.0, L0=math.inf, frames=600, seeds=(0, 1, 2), rows=None,
                  motion="box"):
    """Frames ~ one pupil apart (rate 1 Hz, ~10 m/s), so each frame shows new turbulence.
    ``rows`` = pupil pixels moved per frame (a fraction gives sub-pixel positions). Returns the
    frames and the first screen (its fine pitch ``h`` and box length ``L``)."""
    dx = 10.0 / n
    rows = n + 0.37 if rows is None else rows
    out = []
    for seed in seeds:
        flow = FrozenFlow([Layer(r0=r0, L0=L0, speed=rows * dx, direction=direction)],
                          diameter=10.0, n_pix=n, rate=1.0, seed=seed, motion=motion)
        out.append(flow.step(frames))
    return np.concatenate(out), flow._screens[0]


# -- closed forms --------------------------------------------------------------------------------

def test_psd_integral_reproduces_kolmogorov_constant():
    assert KOLMOGOROV == pytest.approx(6.8839, abs=1e-4)
    for r in (0.05, 0.4, 2.0):
        assert sf_from_psd(r, 0.1, math.inf) == pytest.approx(KOLMOGOROV * (r / 0.1) ** (5 / 3),
                                                              rel=1e-3)


@pytest.mark.parametrize("L0", [2.0, 10.0, 50.0])
def test_von_karman_closed_form_matches_psd_integral(L0):  # noqa: N803
    for r in (0.05, 0.5, 2.5, 10.0):
        assert structure_function(r, 0.15, L0) == pytest.approx(sf_from_psd(r, 0.15, L0), rel=1e-3)
    # and it tends to Kolmogorov for r << L0
    assert structure_function(1e-4 * L0, 0.15, L0) == pytest.approx(
        structure_function(1e-4 * L0, 0.15), rel=0.1)


# -- the extrusion recursion itself, exactly (no Monte Carlo noise) -------------------------------

def exact_statistics(screen, rows):
    """Propagate the covariance of the last depth_max+1 rows through the extrusion recursion
    x = A z + B xi exactly, from the first row. Returns the covariance of the newest rows."""
    W, dm = screen.W, screen.depth_max
    M = dm + 1
    S = np.zeros((M * W, M * W))
    levels = sorted(set(screen.st_d.tolist()))
    for q in range(rows):
        depth = max([d for d in levels if d <= q], default=0) if q < dm else dm
        A, B = screen._kriging(depth)
        if depth == 0:
            xx, xs = B @ B.T, np.zeros((W, M * W))
        else:
            sel = screen.st_d <= depth
            zi = (screen.st_d[sel] - 1) * W + screen.st_c[sel]
            xs = A @ S[zi]
            xx = xs[:, zi] @ A.T + B @ B.T
        new = np.empty_like(S)
        new[:W, :W] = xx
        new[:W, W:] = xs[:, :-W]
        new[W:, :W] = xs[:, :-W].T
        new[W:, W:] = S[:-W, :-W]
        S = 0.5 * (new + new.T)
    return S


@pytest.mark.parametrize("n, direction, L0_px, speed, motion", [
    (12, 0.0, math.inf, 1.0, "bilinear"), (10, 30.0, math.inf, 1.0, "bilinear"),
    (12, 0.0, 15.0, 1.0, "bilinear"),
    (6, 0.0, math.inf, 1.0, "box"), (5, 30.0, math.inf, 0.5, "box"), (6, 0.0, 8.0, 1.0, "box")])
def test_extruded_screen_statistics_are_exact_to_one_percent(n, direction, L0_px, speed,  # noqa: N803
                                                             motion):
    """Second-order statistics of the recursion itself, computed exactly: where the pupil starts
    (row 2 depth_max) every lag the pupil can see, and later every lag the stencil spans, are
    within 1.2 % of the model structure function along and across the wind. With box motion the
    rows are fine rows h pixels apart (lag d rows = d h pixels)."""
    screen = _ExtrudedScreen(n, 1.0, 1.0, L0_px, speed, direction, 1.0,
                             np.random.SeedSequence(0), motion=motion)
    W, dm, h = screen.W, screen.depth_max, screen.h
    assert screen.row0 == 2 * dm
    assert (h == 1.0) == (motion == "bilinear")
    for rows, max_lag in ((screen.row0 + 1, min(dm, int(2 * n / h))), (4 * dm, dm)):
        S = exact_statistics(screen, rows)
        d = np.diag(S)
        c = np.arange(W)
        along = [np.mean(d[c] + d[lag * W + c] - 2 * S[c, lag * W + c])
                 / structure_function(lag * h, 1.0, L0_px) for lag in range(1, max_lag + 1)]
        across = [np.mean(d[c[:-lag]] + d[c[lag:]] - 2 * S[c[:-lag], c[lag:]])
                  / structure_function(lag, 1.0, L0_px) for lag in range(1, W)]
        np.testing.assert_allclose(along, 1.0, atol=0.012)
        np.testing.assert_allclose(across, 1.0, atol=0.012)


# -- frames: structure functions ----------------------------------------------------------------

@pytest.mark.parametrize("motion", ["box", "bilinear"])
def test_kolmogorov_structure_function_of_frames_48px(motion):
    """Mean structure function of sub-pixel-shifted frames (no mask, no PTT removal) within 10 %
    of 6.88 (r/r0)^(5/3) from 2 samples to D/4, and within 4 % of what the motion's sampling of
    an exact screen gives (box average along the wind, or bilinear interpolation of a pixel
    screen), at every lag from 1 sample to D/2."""
    n, r0 = 48, 0.15
    frames, screen = fresh_screens(n, r0, frames=100, seeds=range(40), motion=motion)
    lags = np.arange(2, n // 4 + 1)
    ratio = mean_sf(frames, lags) / structure_function(lags * 10.0 / n, r0)
    assert np.all(np.abs(ratio - 1) < 0.10), ratio.round(3)
    lags = np.arange(1, n // 2 + 1)
    want = (box_expectation(lags, 10.0 / n, r0, screen.h, screen.L) if motion == "box"
            else bilinear_expectation(lags, 10.0 / n, r0))
    ratio = mean_sf(frames, lags) / want
    assert np.all(np.abs(ratio - 1) < 0.04), ratio.round(3)


@pytest.mark.parametrize("motion", ["box", "bilinear"])
def test_kolmogorov_structure_function_diagonal_wind_24px(motion):
    """Wind at 45 deg: the sampling smooths the smallest lags (about -9 % at 2 samples with
    bilinear interpolation in both axes), beyond that within 10 %."""
    n, r0 = 24, 0.10
    frames, _ = fresh_screens(n, r0, direction=45.0, frames=150, seeds=range(40), motion=motion)
    lags = np.arange(2, n // 4 + 1)
    ratio = mean_sf(frames, lags) / structure_function(lags * 10.0 / n, r0)
    assert np.all(np.abs(ratio[1:] - 1) < 0.10), ratio.round(3)
    assert abs(ratio[0] - 1) < 0.15, ratio.round(3)


def test_von_karman_saturation_of_frames():
    """L0 = 4 m on a 10 m pupil: the structure function saturates as the von Kármán one
    (numerical PSD integral, box-averaged along the wind as the frames are), far below
    Kolmogorov."""
    n, r0, L0 = 48, 0.10, 4.0  # noqa: N806
    frames, screen = fresh_screens(n, r0, L0=L0, rows=float(n), frames=100, seeds=range(10))
    lags = np.array([1, 2, 4, 8, 12, 16, 24])
    got = mean_sf(frames, lags)
    r = lags * 10.0 / n
    want = np.array([sf_from_psd(x, r0, L0) for x in r])
    # the box average relative to point samples, from the closed form
    box = box_expectation(lags, 10.0 / n, r0, screen.h, screen.L, L0) / \
        structure_function(r, r0, L0)
    np.testing.assert_allclose(got / (want * box), 1.0, atol=0.05)
    kolmo = structure_function(r, r0)
    assert got[-1] / kolmo[-1] < 0.03            # saturated at D/2
    assert got[-1] / got[-2] < 1.1               # flat between D/3 and D/2


def test_von_karman_sub_pixel_frames_realistic_outer_scale():
    """L0 = 25 m, sub-pixel frames: within 10 % of the von Kármán structure function (numerical
    PSD integral) from 2 samples to D/4, and within 4 % of its box-average expectation up to
    D/2. Thirty screens: with ten, the large-scale power of one screen moves the D/2 point by
    4 % (sampling, not bias)."""
    n, r0, L0 = 48, 0.10, 25.0  # noqa: N806
    frames, screen = fresh_screens(n, r0, L0=L0, frames=60, seeds=range(30))
    lags = np.arange(2, n // 4 + 1)
    want = np.array([sf_from_psd(x, r0, L0) for x in lags * 10.0 / n])
    ratio = mean_sf(frames, lags) / want
    assert np.all(np.abs(ratio - 1) < 0.10), ratio.round(3)
    lags = np.arange(1, n // 2 + 1)
    ratio = mean_sf(frames, lags) / box_expectation(lags, 10.0 / n, r0, screen.h, screen.L, L0)
    assert np.all(np.abs(ratio - 1) < 0.04), ratio.round(3)


def test_layers_combine_as_r0_to_minus_five_thirds():
    n = 24
    r0s = [0.25, 0.30, 0.20]
    dirs = [0.0, 90.0, 180.0]
    dx = 10.0 / n
    layers = [Layer(r0=r, speed=n * dx, direction=d) for r, d in zip(r0s, dirs, strict=True)]
    r0_total = sum(r ** (-5 / 3) for r in r0s) ** (-3 / 5)
    frames = []
    for seed in range(30):
        flow = FrozenFlow(layers, diameter=10.0, n_pix=n, rate=1.0, seed=seed)
        assert flow.r0_ == pytest.approx(r0_total, rel=1e-12)
        frames.append(flow.step(60))
    frames = np.concatenate(frames)
    lags = np.arange(2, n // 4 + 1)
    ratio = mean_sf(frames, lags) / structure_function(lags * dx, r0_total)
    assert np.all(np.abs(ratio - 1) < 0.10), ratio.round(3)


def test_weights_share_a_total_r0():
    weights = [0.5, 0.3, 0.2]
    layers = [Layer(weight=w, speed=5.0 + i, direction=30 * i) for i, w in enumerate(weights)]
    flow = FrozenFlow(layers, r0=0.12, n_pix=16, seed=3)
    np.testing.assert_allclose(flow.r0_layers_, [0.12 * w ** (-3 / 5) for w in weights])
    assert flow.r0_ == pytest.approx(0.12, rel=1e-12)
    explicit = FrozenFlow([Layer(r0=r, speed=ly.speed, direction=ly.direction)
                           for r, ly in zip(flow.r0_layers_, layers, strict=True)], n_pix=16, seed=3)
    np.testing.assert_allclose(flow.step(50), explicit.step(50), rtol=1e-12, atol=1e-12)
    # weights are fractions: scaling them all changes nothing
    scaled = FrozenFlow([Layer(weight=10 * w) for w in weights], r0=0.12, n_pix=16)
    np.testing.assert_allclose(scaled.r0_layers_, flow.r0_layers_)


def test_amplitude_scales_as_r0_to_minus_five_sixths():
    # (to 1e-6: the fine-row kriging systems are solved afresh for each r0, and their
    # conditioning, ~1e8 for rows 1/40 px apart, shows in the last digits)
    a = FrozenFlow([Layer(r0=0.1, speed=10.0)], n_pix=24, seed=9).step(300)
    b = FrozenFlow([Layer(r0=0.2, speed=10.0)], n_pix=24, seed=9).step(300)
    np.testing.assert_allclose(a, b * 2 ** (5 / 6), rtol=1e-6, atol=1e-6 * np.abs(a).max())


# -- frames: Taylor frozen flow -------------------------------------------------------------------

def flow_1px(n, direction, px_per_frame, seed=2, motion="box"):
    dx = 10.0 / n
    return FrozenFlow([Layer(r0=0.1, speed=px_per_frame * dx * 1000.0, direction=direction)],
                      diameter=10.0, n_pix=n, rate=1000.0, seed=seed, motion=motion)


@pytest.mark.parametrize("motion", ["box", "bilinear"])
@pytest.mark.parametrize("direction, di, dj", [(0.0, 0, 1), (90.0, 1, 0), (180.0, 0, -1),
                                               (270.0, -1, 0), (45.0, 1, 1), (135.0, 1, -1),
                                               (-45.0, -1, 1)])
def test_frame_t_plus_k_is_frame_t_moved_by_v_k_dt(direction, di, dj, motion):
    """Motion of v k dt = 3 pixels along each axis the wind has: frame t+k equals frame t shifted
    by (3 di, 3 dj) pixels on the overlap (the same screen points, so to rounding). With box
    motion this is exact because 3 pixels are a whole number of fine rows (3 / h = 24 or 36)
    and the screen moves by exactly j fine rows per frame."""
    n, shift = 24, 3
    step = 0.25 if di == 0 or dj == 0 else 0.25 * math.sqrt(2)   # pixels per frame along the wind
    k = 12                                                        # 12 frames = 3 px per axis
    flow = flow_1px(n, direction, step, motion=motion)
    frames = flow.step(80)
    for t in (0, 7, 50):
        a, b = frames[t], frames[t + k]
        si, sj = shift * di, shift * dj
        moved = b[max(si, 0):n + min(si, 0), max(sj, 0):n + min(sj, 0)]
        orig = a[max(-si, 0):n + min(-si, 0), max(-sj, 0):n + min(-sj, 0)]
        scale = np.abs(a).max()
        np.testing.assert_allclose(moved, orig, atol=1e-10 * scale)
        assert np.abs(b - a).max() > 1e-3 * scale     # it did move


def test_sub_pixel_motion_is_bilinear_interpolation_between_pixels():
    """Wind along +x at 0.25 px/frame: frame 0 sits on whole pixels, and frame 1 is exactly
    0.75 frame0 + 0.25 frame0 moved one pixel (legacy motion = "bilinear")."""
    flow = flow_1px(24, 0.0, 0.25, motion="bilinear")
    f = flow.step(5)
    np.testing.assert_allclose(f[1][:, 1:], 0.75 * f[0][:, 1:] + 0.25 * f[0][:, :-1],
                               atol=1e-10 * np.abs(f).max())
    np.testing.assert_allclose(f[2][:, 1:], 0.5 * f[0][:, 1:] + 0.5 * f[0][:, :-1],
                               atol=1e-10 * np.abs(f).max())


@pytest.mark.parametrize("motion", ["box", "bilinear"])
def test_general_direction_moves_by_v_k_dt_to_interpolation_accuracy(motion):
    """30 deg wind, 0.6 px per frame: frame t+k matches frame t interpolated at x - v k dt far
    better than frame t itself or frame t moved the wrong way."""
    from scipy.ndimage import map_coordinates

    n, k, e = 48, 5, 0.6
    flow = flow_1px(n, 30.0, e, motion=motion)
    frames = flow.step(40)
    th = math.radians(30.0)
    shift_x, shift_y = e * k * math.cos(th), e * k * math.sin(th)
    ii, jj = np.mgrid[8:n - 8, 8:n - 8].astype(float)
    for t in (0, 13, 31):
        a, b = frames[t], frames[t + k]
        right = map_coordinates(a, [ii - shift_y, jj - shift_x], order=1)
        wrong = map_coordinates(a, [ii + shift_y, jj + shift_x], order=1)
        target = b[8:n - 8, 8:n - 8]
        err = np.sqrt(np.mean((target - right) ** 2))
        still = np.sqrt(np.mean((target - a[8:n - 8, 8:n - 8]) ** 2))
        backwards = np.sqrt(np.mean((target - wrong) ** 2))
        assert err < 0.25 * still and err < 0.2 * backwards, (err, still, backwards)


@pytest.mark.parametrize("direction", [0.0, 90.0, 180.0, 270.0, 30.0, -135.0])
@pytest.mark.parametrize("px_per_frame", [0.005, 0.024, 0.37, 3.0])
def test_box_render_equals_a_direct_box_average(direction, px_per_frame):
    """motion = "box": each sample is the mean of L fine rows starting at R(F) + o_p, R(F) =
    F j (whole fine rows per frame; rounded below 1/64 px per frame), interpolated linearly
    across the wind at a weight fixed in time; the pitch is h = e / j <= 1/8 px."""
    s = _ExtrudedScreen(10, 1.0, 1.0, math.inf, px_per_frame, direction, 1.0,
                        np.random.SeedSequence(5))
    assert s.h <= 1 / 8 and s.L == round(1 / s.h)
    if px_per_frame >= 1 / 64:
        assert s.j >= 1 and s.h * s.j == pytest.approx(px_per_frame, rel=1e-12)
    out = np.empty((20, 10, 10))
    for f0 in (0, 20, 40):
        s.render(f0, 20, out, add=False)
        for f in (f0, f0 + 11, f0 + 19):
            r = s.j * f if s.j else math.floor(f * s.e)
            ref = np.empty(100)
            for p in range(100):
                rows = s.buf[r + s.o[p] - s.bs:r + s.o[p] - s.bs + s.L]
                col = rows[:, s.c0[p]] * (1 - s.g[p]) + rows[:, s.c0[p] + 1] * s.g[p]
                ref[p] = col.mean()
            np.testing.assert_allclose(out[f - f0].ravel(), ref, atol=1e-12 * np.abs(ref).max())


def test_render_paths_agree_with_direct_bilinear_interpolation():
    """The axis-aligned fast path, the slow-wind and the fast-wind general paths all equal a
    direct per-pixel bilinear interpolation of the stored screen rows."""
    def reference(s, frame):
        out = np.empty(s.n * s.n)
        for p in range(s.n * s.n):
            a = frame * s.e + s.ib[p] + s.fb[p]
            r = math.floor(a)
            f = a - r
            rows = s.buf[r - s.bs:r - s.bs + 2]
            v = rows[:, s.c0[p]] * (1 - s.g[p]) + rows[:, s.c0[p] + 1] * s.g[p]
            out[p] = v[0] + f * (v[1] - v[0])
        return out.reshape(s.n, s.n)

    for direction in (0.0, 90.0, 180.0, 270.0, 30.0, -135.0):
        for rows_per_frame in (0.37, 30.0):
            s = _ExtrudedScreen(10, 1.0, 1.0, math.inf, rows_per_frame, direction, 1.0,
                                np.random.SeedSequence(5), motion="bilinear")
            out = np.empty((20, 10, 10))
            for f0 in (0, 20, 40):
                s.render(f0, 20, out, add=False)
                for f in (f0, f0 + 11, f0 + 19):
                    ref = reference(s, f)
                    np.testing.assert_allclose(out[f - f0], ref, atol=1e-12 * np.abs(ref).max())
            if s.axis_aligned:            # the general path on the same screen agrees too
                g = _ExtrudedScreen(10, 1.0, 1.0, math.inf, rows_per_frame, direction, 1.0,
                                    np.random.SeedSequence(5), motion="bilinear")
                g.axis_aligned = False
                out_g = np.empty_like(out)
                a = _ExtrudedScreen(10, 1.0, 1.0, math.inf, rows_per_frame, direction, 1.0,
                                    np.random.SeedSequence(5), motion="bilinear")
                for f0 in (0, 20, 40):
                    g.render(f0, 20, out_g, add=False)
                    a.render(f0, 20, out, add=False)
                    np.testing.assert_allclose(out_g, out, atol=1e-12 * np.abs(out).max())


# -- seeds, blocks, memory -----------------------------------------------------------------------

def two_layer(seed, n=24):
    return FrozenFlow([Layer(r0=0.15, speed=11.0), Layer(r0=0.3, speed=25.0, direction=60.0,
                                                         L0=30.0)],
                      diameter=10.0, n_pix=n, rate=1000.0, seed=seed)


def test_same_seed_same_bytes_any_blocking():
    a = two_layer(11).step(3000)
    b = two_layer(11).step(3000)
    assert a.tobytes() == b.tobytes()
    flow = two_layer(11)
    pieces = [flow.step(k) for k in (1, 6, 500, 0, 1493, 1000)]
    assert np.concatenate(pieces).tobytes() == a.tobytes()
    assert flow.frame == 3000 and flow.t == pytest.approx(3.0)
    flow.reset()
    assert flow.step(100).tobytes() == a[:100].tobytes()


def test_different_seed_different_screens():
    a = two_layer(1).step(200)
    b = two_layer(2).step(200)
    assert not np.allclose(a, b)
    # piston and tilt removed (a few large-scale modes dominate 200 overlapping frames)
    n = a.shape[1]
    c = np.arange(n) - (n - 1) / 2
    yy, xx = np.meshgrid(c, c, indexing="ij")
    basis = np.linalg.qr(np.stack([np.ones(n * n), xx.ravel(), yy.ravel()], axis=1))[0]

    def flat(x):
        x = x.reshape(len(x), -1)
        return (x - (x @ basis) @ basis.T).ravel()

    assert abs(np.corrcoef(flat(a), flat(b))[0, 1]) < 0.5
    # the layers of one flow are independent streams too
    one = FrozenFlow([Layer(r0=0.1), Layer(r0=0.1)], n_pix=16, seed=5)
    s0, s1 = one._screens
    assert not np.allclose(s0.buf[:10], s1.buf[:10])


def test_memory_is_bounded_for_long_runs():
    """2.4 screen rows per frame for 30 000 frames (72 000 rows, 30 s at 1 kHz): the internal
    arrays keep their size and traced allocations do not grow."""
    flow = FrozenFlow([Layer(r0=0.1, speed=1000.0)], diameter=10.0, n_pix=24, rate=1000.0)
    flow.step(1000)
    nbytes, shape = flow.nbytes, flow._screens[0].buf.shape
    tracemalloc.start()
    try:
        flow.step(500)
        base, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for _ in range(58):
            flow.step(500)
        current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    s = flow._screens[0]
    assert s.Q > 70_000 and s.bs > 69_000          # rows were drawn and old ones dropped
    assert flow.nbytes == nbytes and s.buf.shape == shape
    assert current - base < 200_000
    assert peak - base < 500 * 24 * 24 * 8 * 6     # a few block-sized temporaries, no growth


def test_frames_stay_finite_and_stationary_over_a_long_run():
    """After 100 000 frames at 1 px/frame (800 000 fine rows) the small-scale statistics are
    those of the start and of the model. 8 000 frames (500 fresh 16 px screens) each: single
    2 000-frame stretches scatter by +-10 % around the mean (Kolmogorov large scales), in both
    motions."""
    n = 16
    dx = 10.0 / n
    flow = FrozenFlow([Layer(r0=0.1, speed=dx)], diameter=10.0, n_pix=n, rate=1.0, seed=8)
    early = flow.step(8000)
    flow.step(100_000 - 16_000)
    late = flow.step(8000)
    assert np.all(np.isfinite(late))
    lags = np.array([1, 2, 4])
    s = flow._screens[0]
    model = box_expectation(lags, dx, 0.1, s.h, s.L)
    e, lt = mean_sf(early, lags), mean_sf(late, lags)
    np.testing.assert_allclose(lt / e, 1.0, atol=0.1)
    np.testing.assert_allclose(lt / model, 1.0, atol=0.1)


# -- validation ----------------------------------------------------------------------------------

@pytest.mark.parametrize("make", [
    lambda: Layer(r0=-0.1),
    lambda: Layer(r0=0.0),
    lambda: Layer(r0=0.1, weight=0.5),
    lambda: Layer(weight=-1),
    lambda: Layer(L0=0.0),
    lambda: Layer(speed=-1.0),
    lambda: Layer(speed=float("nan")),
    lambda: Layer(direction=float("inf")),
    lambda: Layer(r0="big"),
    lambda: FrozenFlow([Layer(r0=0.1)], r0=0.1),
    lambda: FrozenFlow([Layer(weight=1.0)]),
    lambda: FrozenFlow([Layer(r0=0.1), Layer(weight=1.0)], r0=0.1),
    lambda: FrozenFlow([], r0=0.1),
    lambda: FrozenFlow([Layer(r0=0.1)], rate=0.0),
    lambda: FrozenFlow([Layer(r0=0.1)], diameter=-10.0),
    lambda: FrozenFlow([Layer(r0=0.1)], n_pix=1),
    lambda: FrozenFlow([Layer(r0=0.1)], seed=-1),
    lambda: FrozenFlow([Layer(r0=0.1)]).step(-1),
])
def test_bad_parameters_are_one_line_tterrors(make):
    with pytest.raises(TTError) as info:
        make()
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("layer", [
    {"speed": 30.0},                                   # 0.048 px a frame, j = 1: the bench's
    {"speed": 100.0, "direction": 60.0, "L0": 30.0},   # j = 2, general direction
    {"speed_schedule": ((0.0, 12.0), (2.0, 48.0), (2.0, 24.0), (8.0, 24.0))},
    {"speed": 30.0, "direction_schedule": ((0.0, 0.0), (8.0, 120.0))},
])
def test_box_sums_formed_once_give_the_same_bytes_any_blocking(layer):
    """Each box sum of L fine rows is formed once, when a block first reads it, and kept (moved
    with the screen rows when old rows are dropped); a later block reading it again must read
    the sum a fresh one would give. Blocks of 1, 7, 455 (the bench's sub-block), 0 and 1 000
    frames, through several compactions of the row buffer, give the bytes of one call, and every
    frame read back equals the mean of its stored fine rows formed from scratch."""
    def flow():
        return FrozenFlow([Layer(r0=0.1, **layer)], diameter=10.0, n_pix=16, rate=1000.0,
                          seed=9)

    whole = flow().step(8000)
    f = flow()
    s = f._screens[0]
    pieces, compactions, bs = [], 0, s.bs
    for k in (1, 7, 455, 0, 1000, 1, 3000, 3536):
        pieces.append(f.step(k))
        compactions += s.bs != bs
        bs = s.bs
        # the last frame of this block, from the rows as stored now
        if k and s.rotation is None:
            F = f.frame - 1
            R = int(s.box_starts(F, 1)[0])
            ref = np.empty(256)
            for p in range(256):
                rows = s.buf[R + s.o[p] - s.bs:R + s.o[p] - s.bs + s.L]
                S = rows[0].copy()
                for t in range(1, s.L):
                    S += rows[t]
                S *= 1.0 / s.L
                ref[p] = S[s.c0[p]] + s.g[p] * (S[s.c0[p] + 1] - S[s.c0[p]]) \
                    if not s.axis_aligned else S[s._box_idx[p] % s.W]
            np.testing.assert_allclose(pieces[-1][-1].ravel(), ref, rtol=0,
                                       atol=1e-13 * np.abs(ref).max())
    assert np.concatenate(pieces).tobytes() == whole.tobytes()
    assert compactions >= 1
