"""Hold and integrator baselines: analytic responses, the closed-loop convention, frozen flow."""

from __future__ import annotations

import numpy as np
import pytest

from telemetry_tools.control.baselines import GainScan, Hold, Integrator, gain_scan
from telemetry_tools.control.metrics import rms
from telemetry_tools.errors import TTError


def frozen_flow(frames: int, n_pix: int = 24, grid: int = 64, shift=(0.05, 0.0),
                corr: float = 6.0, seed: int = 1) -> np.ndarray:
    """A smooth periodic random field translated ``shift`` pixels per frame, seen through a
    circular pupil of ``n_pix`` pixels: ``(frames, m)`` float64 (m = 448 at 24 px).

    Sub-pixel translation is exact (a Fourier phase ramp on the periodic field).
    """
    rng = np.random.default_rng(seed)
    k = np.fft.fftfreq(grid)
    kx, ky = np.meshgrid(k, k)
    amp = np.exp(-0.5 * (kx**2 + ky**2) * (2 * np.pi * corr) ** 2)
    spec = amp * (rng.standard_normal((grid, grid)) + 1j * rng.standard_normal((grid, grid)))
    y, x = np.mgrid[:n_pix, :n_pix] + 0.5 - n_pix / 2
    mask = np.hypot(x, y) <= n_pix / 2
    shift = np.asarray(shift, dtype=float)
    out = np.empty((frames, int(mask.sum())))
    for s in range(0, frames, 256):
        t = np.arange(s, min(s + 256, frames))[:, None, None]
        ramp = np.exp(-2j * np.pi * t * (kx * shift[0] + ky * shift[1]))
        f = np.fft.ifft2(spec * ramp).real[:, :n_pix, :n_pix]
        out[s:s + len(t)] = f[:, mask]
    return out * (100.0 / out.std())  # ~100 nm rms


def closed_loop_transfer(f: float, rate: float, gain: float, lag: int, leak: float = 0.0):
    """E/X = 1 / (1 + g z^-lag / (1 - (1 - leak) z^-1)) at z = exp(2 pi i f / rate)."""
    zi = np.exp(-2j * np.pi * f / rate)
    return 1.0 / (1.0 + gain * zi**lag / (1.0 - (1.0 - leak) * zi))


# ---------------------------------------------------------------- hold

@pytest.mark.parametrize("lag", [1, 2, 3])
def test_hold_ramp_residual_is_lag_times_slope(lag):
    t = np.arange(200, dtype=np.float64)[:, None]
    slope = np.array([0.25, -1.5, 3.0])
    X = 7.0 + slope * t
    r = Hold(lag).residuals(X, 10, 150)
    assert r.shape == (140, 3)
    assert np.array_equal(r, np.broadcast_to(lag * slope, r.shape))


def test_hold_constant_input_zero_and_definition():
    X = np.tile(np.array([1.0, -2.0, 5.0]), (50, 1))
    assert not Hold(2).residuals(X, 0, 48).any()
    rng = np.random.default_rng(3)
    Y = rng.standard_normal((100, 7)).astype(np.float32)
    r = Hold(3).residuals(Y, 5, 97)
    assert r.dtype == np.float64
    np.testing.assert_array_equal(r, Y[8:100].astype(np.float64) - Y[5:97])
    np.testing.assert_array_equal(Hold(3).predictions(Y, 5, 97), Y[5:97])


# ---------------------------------------------------------------- integrator: analytic cases

def test_integrator_step_response_matches_closed_loop_poles():
    g, T = 0.2, 300
    amp = np.array([1.0, -3.0, 0.5])
    X = np.tile(amp, (T, 1))
    e = Integrator(gain=g, lag=2).residuals(X, 0, T - 2)  # targets tau = 2 .. T-1
    # Step response of e_tau - e_{tau-1} + g e_{tau-2} = 0 with e_0 = e_1 = 1 (flat mirror for
    # the first lag frames): roots of z^2 - z + g.
    r1, r2 = (1 + np.sqrt(1 - 4 * g)) / 2, (1 - np.sqrt(1 - 4 * g)) / 2
    A, B = (1 - r2) / (r1 - r2), (r1 - 1) / (r1 - r2)
    tau = np.arange(2, T)[:, None]
    expected = (A * r1**tau + B * r2**tau) * amp
    np.testing.assert_allclose(e, expected, rtol=1e-10, atol=1e-15)
    # decays at the slow pole's rate and is gone after a few hundred frames
    assert e[40, 0] / e[39, 0] == pytest.approx(r1, rel=1e-9)
    assert np.abs(e[-1]).max() < 1e-14   # down to the rounding of x - c


def test_gain_one_with_two_frame_delay_is_marginally_unstable():
    T = 10_000
    X = np.ones((T, 2))
    e1 = Integrator(gain=1.0, lag=2).residuals(X, 0, T - 2)[:, 0]
    # z^2 - z + 1 = 0 has roots exp(+-i pi/3): a period-6 oscillation 1, 1, 0, -1, -1, 0 forever
    pattern = np.array([1.0, 1, 0, -1, -1, 0])
    np.testing.assert_allclose(e1[-12:], pattern[np.arange(T - 12, T) % 6], atol=1e-9)
    assert np.abs(e1[-600:]).max() == pytest.approx(1.0, abs=1e-9)
    e02 = Integrator(gain=0.2, lag=2).residuals(X, 0, T - 2)[:, 0]
    assert np.abs(e02[200:]).max() < 1e-12
    e11 = Integrator(gain=1.1, lag=2).residuals(X, 0, 998)[:, 0]
    assert np.abs(e11[-50:]).max() > 1e10   # |z| = sqrt(1.1) > 1: grows
    # lag 1: z - 1 + g; gain 1 is deadbeat (error zero after one frame)
    assert not Integrator(gain=1.0, lag=1).residuals(X, 0, 100)[:, 0].any()


@pytest.mark.parametrize("gain,lag,leak", [(0.2, 2, 0.0), (0.5, 2, 0.0), (0.3, 1, 0.0),
                                           (0.15, 3, 0.0), (0.2, 2, 0.02), (0.6, 1, 0.1)])
def test_integrator_sinusoid_matches_transfer_function(gain, lag, leak):
    rate, T, skip = 1000.0, 4000, 1000
    tau = np.arange(T)
    integ = Integrator(gain=gain, lag=lag, leak=leak)
    for f in (4.0, 50.0, 125.0, 333.0):
        phases = np.array([0.0, 1.0, 2.5])
        X = np.sin(2 * np.pi * f * tau[:, None] / rate + phases)
        e = integ.residuals(X, 0, T - lag)[skip - lag:]        # targets tau = skip .. T-1
        tt = tau[skip:]
        basis = np.stack([np.sin(2 * np.pi * f * tt / rate), np.cos(2 * np.pi * f * tt / rate)], 1)
        coef, *_ = np.linalg.lstsq(basis, e, rcond=None)      # e = s*sin + c*cos per column
        coef_x, *_ = np.linalg.lstsq(basis, X[skip:], rcond=None)
        # x = s sin + c cos = Re[(c - i s) e^{i w t}]: the complex amplitude is c - i s
        resp = (coef[1] - 1j * coef[0]) / (coef_x[1] - 1j * coef_x[0])
        H = closed_loop_transfer(f, rate, gain, lag, leak)
        np.testing.assert_allclose(np.abs(resp), abs(H), rtol=1e-3)
        np.testing.assert_allclose(resp, H, rtol=1e-3)


@pytest.mark.parametrize("lag", [1, 2, 3])
def test_integrator_ramp_steady_error_is_slope_over_gain(lag):
    g, slope = 0.25, 0.4
    X = slope * np.arange(600, dtype=float)[:, None] * np.ones(2)
    e = Integrator(gain=g, lag=lag).residuals(X, 0, 600 - lag)
    np.testing.assert_allclose(e[-50:], slope / g, rtol=1e-9)


def test_leaky_integrator_constant_error_fraction():
    g, leak = 0.2, 0.05
    X = np.full((800, 3), 10.0)
    e = Integrator(gain=g, leak=leak, lag=2).residuals(X, 0, 798)
    # H(z=1) = leak / (leak + g)
    np.testing.assert_allclose(e[-20:], 10.0 * leak / (leak + g), rtol=1e-9)


def test_integrator_agrees_with_scipy_lfilter_and_float32():
    from scipy.signal import lfilter

    rng = np.random.default_rng(11)
    X = rng.standard_normal((3000, 40)).astype(np.float32)
    g, leak, lag = 0.3, 0.01, 2
    a = 1 - leak
    ref = lfilter([1.0, -a, 0.0], [1.0, -a, g], X.astype(np.float64), axis=0)
    e = Integrator(gain=g, leak=leak, lag=lag).residuals(X, 100, 2998)
    assert e.dtype == np.float64
    np.testing.assert_allclose(e, ref[102:3000], rtol=1e-10, atol=1e-12)
    e64 = Integrator(gain=g, leak=leak, lag=lag).residuals(X.astype(np.float64), 100, 2998)
    np.testing.assert_array_equal(e, e64)
    c = Integrator(gain=g, leak=leak, lag=lag).commands(X, 100, 2998)
    np.testing.assert_allclose(c + e, X[102:3000], rtol=0, atol=1e-12)


def test_integrator_warmup_convention():
    rng = np.random.default_rng(5)
    X = rng.standard_normal((500, 6))
    g = 0.4
    # closed at t0 with a flat mirror: c_{t0+2} = c_{t0+1} + g e_{t0} = g x_{t0},
    # c_{t0+3} = c_{t0+2} + g e_{t0+1} = g (x_{t0} + x_{t0+1})
    e = Integrator(gain=g, lag=2, warmup=0).residuals(X, 200, 300)
    np.testing.assert_allclose(e[0], X[202] - g * X[200], rtol=1e-14)
    np.testing.assert_allclose(e[1], X[203] - g * (X[200] + X[201]), rtol=1e-14)
    # a long warm-up forgets where the loop was closed (poles |z| ~ 0.77 here)
    full = Integrator(gain=g, lag=2).residuals(X, 200, 300)
    warm = Integrator(gain=g, lag=2, warmup=150).residuals(X, 200, 300)
    np.testing.assert_allclose(warm, full, atol=1e-12)
    assert np.abs(e - full).max() > 1e-2


# ---------------------------------------------------------------- frozen flow

def test_integrator_vs_hold_on_frozen_flow():
    X = frozen_flow(2500).astype(np.float32)
    t0, t1 = 500, 2498
    hold = np.median(rms(Hold(2).residuals(X, t0, t1)))
    integ = np.median(rms(Integrator(0.2, lag=2).residuals(X, t0, t1)))
    # low temporal frequency: |E_int| ~ w/g, |E_hold| ~ 2w, so the ratio is 1/(2g) = 2.5
    # (DESIGN: 57 nm vs 24 nm = 2.4 on the paper's Kolmogorov case)
    assert integ / hold == pytest.approx(2.5, rel=0.04)
    integ01 = np.median(rms(Integrator(0.1, lag=2).residuals(X, t0, t1)))
    assert integ01 / hold == pytest.approx(5.0, rel=0.04)
    # the hold residual is lag * velocity * gradient: halving the lag halves it
    hold1 = np.median(rms(Hold(1).residuals(X, t0, t1)))
    assert hold / hold1 == pytest.approx(2.0, rel=0.01)


def test_reference_case_on_the_simulator():
    """DESIGN reference: 48 px, r0 = 15 cm, 11 m/s, 10 m, 1 kHz, lag 2, PTT removed:
    no prediction 24.0 nm, integrator g = 0.2 57 nm (2.4x worse)."""
    from telemetry_tools.optics.atmosphere import FrozenFlow
    from telemetry_tools.optics.pupil import circular_mask, mode_basis, remove_modes
    from telemetry_tools.optics.turbulence import WAVELENGTH_NM, Layer

    flow = FrozenFlow([Layer(speed=11.0)], r0=0.15, diameter=10.0, n_pix=48, rate=1000.0, seed=3)
    mask = circular_mask(48)
    X = flow.step(3000)[:, mask] * (WAVELENGTH_NM / (2 * np.pi))
    X = remove_modes(X, mode_basis(mask)).astype(np.float32)
    hold = np.median(rms(Hold(2).residuals(X, 500, 2998)))
    integ = np.median(rms(Integrator(0.2, lag=2).residuals(X, 500, 2998)))
    assert hold == pytest.approx(24.0, rel=0.15)       # one 3 s realisation: loose
    assert integ == pytest.approx(57.0, rel=0.15)
    assert integ / hold == pytest.approx(57.0 / 24.0, rel=0.05)


def test_gain_scan_matches_single_gain_runs_and_finds_interior_best():
    X = frozen_flow(1500)
    gains = np.array([0.05, 0.2, 0.4, 0.6, 0.8, 1.0, 1.1])
    res = gain_scan(X, 300, 1498, gains=gains, lag=2)
    assert isinstance(res, GainScan)
    for g, med in zip(gains[:-1], res.median_rms_nm[:-1], strict=True):
        ref = np.median(rms(Integrator(g, lag=2).residuals(X, 300, 1498)))
        assert med == pytest.approx(ref, rel=1e-12)
    assert res.median_rms_nm[-1] > 1e3 * res.median_rms_nm.min()   # 1.1 diverges
    assert res.best_gain in gains[1:-2]
    assert res.median_rms_nm[list(gains).index(res.best_gain)] == res.median_rms_nm.min()
    # leak and warmup pass through
    res2 = gain_scan(X, 300, 1498, gains=[0.3], leak=0.05, lag=1, warmup=100)
    ref2 = np.median(rms(Integrator(0.3, leak=0.05, lag=1, warmup=100).residuals(X, 300, 1498)))
    assert res2.median_rms_nm[0] == pytest.approx(ref2, rel=1e-12)


def test_gain_scan_small_blocks(monkeypatch):
    import telemetry_tools.control.baselines as bl

    X = frozen_flow(600, n_pix=12)
    full = gain_scan(X, 100, 598, gains=[0.1, 0.5])
    monkeypatch.setattr(bl, "_SCAN_BLOCK_BYTES", 8 * 2 * X.shape[1] * 7)  # 7 frames per block
    small = gain_scan(X, 100, 598, gains=[0.1, 0.5])
    np.testing.assert_allclose(small.median_rms_nm, full.median_rms_nm, rtol=1e-14)


# ---------------------------------------------------------------- bad input

@pytest.mark.parametrize("make", [
    lambda X: Hold(2).residuals(X, 0, 99),                      # t1 + lag > T
    lambda X: Hold(0).residuals(X, 0, 10),
    lambda X: Hold(2).residuals(X, 10, 10),
    lambda X: Hold(2).residuals(X[:, 0], 0, 10),
    lambda X: Integrator(gain=-0.1).residuals(X, 0, 10),
    lambda X: Integrator(leak=1.5).residuals(X, 0, 10),
    lambda X: Integrator(lag=1.5).residuals(X, 0, 10),
    lambda X: Integrator(warmup=-1).residuals(X, 0, 10),
    lambda X: Integrator().residuals(X, -1, 10),
    lambda X: gain_scan(X, 0, 10, gains=[]),
    lambda X: gain_scan(X, 0, 10, gains=[0.2, np.nan]),
])
def test_bad_input_raises_one_line(make):
    X = np.zeros((100, 4))
    with pytest.raises(TTError) as info:
        make(X)
    assert "\n" not in str(info.value)


def test_range_message_says_what_fits():
    with pytest.raises(TTError, match="use t1 <= 98"):
        Integrator(lag=2).residuals(np.zeros((100, 4)), 0, 99)
