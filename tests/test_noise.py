"""Measurement noise on simulated frozen flow (issue 11, item 1): measured - truth has the
requested RMS and spatial spectrum; seeded; bytes independent of the block size."""

import numpy as np
import pytest

from telemetry_tools.errors import TTError
from telemetry_tools.optics import pupil
from telemetry_tools.optics.turbulence import Layer
from telemetry_tools.scenarios.frozen_flow import Noise, Scenario, load_scenario
from telemetry_tools.sim.frozen_flow import simulate


def noisy(rms=3.0, spectrum="white", frames=600, n=24, seed=4, modes=pupil.PTT):
    return Scenario(layers=(Layer(r0=0.1, speed=10.0),), n_pix=n, frames=frames, seed=seed,
                    remove_modes=modes, noise=Noise(rms=rms, spectrum=spectrum, truth=True))


def run(sc, block=1000):
    pairs = list(simulate(sc, block=block, truth=True))
    return (np.concatenate([p[0] for p in pairs]).astype(np.float64),
            np.concatenate([p[1] for p in pairs]).astype(np.float64))


def radial_psd(d, n_sub):
    """Radially averaged periodogram of the central n_sub x n_sub patch (Hann window), in bins
    of |k| (cycles per sample), and the bin centres."""
    n = d.shape[1]
    a = (n - n_sub) // 2
    w = np.hanning(n_sub)[:, None] * np.hanning(n_sub)[None, :]
    patch = d[:, a:a + n_sub, a:a + n_sub] * w
    p = np.mean(np.abs(np.fft.fft2(patch)) ** 2, axis=0)
    f = np.fft.fftfreq(n_sub)
    k = np.hypot(f[:, None], f[None, :])
    edges = np.linspace(0.05, 0.5, 10)
    idx = np.digitize(k, edges)
    centres = 0.5 * (edges[1:] + edges[:-1])
    return centres, np.array([p[idx == i].mean() for i in range(1, len(edges))])


@pytest.mark.parametrize("spectrum", ["white", "shack-hartmann"])
def test_measured_minus_truth_has_the_requested_rms(spectrum):
    sc = noisy(rms=3.0, spectrum=spectrum)
    measured, truth = run(sc)
    mask = pupil.circular_mask(24)
    d = (measured - truth)[:, mask]
    rms = np.sqrt(np.mean(d ** 2, axis=1))
    assert np.mean(rms ** 2) ** 0.5 == pytest.approx(3.0, rel=0.03)
    assert np.all((measured - truth)[:, ~mask] == 0)
    # the truth is the noise-free stream, and the noise keeps PTT out of the measurement
    clean = np.concatenate(list(simulate(sc.replace(noise=None), block=1000)))
    np.testing.assert_array_equal(truth, clean)
    B = pupil.mode_basis(mask, pupil.PTT)
    assert np.abs(d @ B).max() < 1e-3 * 3.0 * np.sqrt(mask.sum())
    # independent frame to frame
    c = np.mean(np.sum(d[1:] * d[:-1], axis=1)) / np.mean(np.sum(d * d, axis=1))
    assert abs(c) < 0.05


def test_white_noise_is_flat_and_shack_hartmann_rises_as_one_over_k_squared():
    """Log-log slope of the noise's radially averaged spectrum on a 16 px patch inside the
    pupil: ~0 for white noise; ~-2 for the Shack-Hartmann model (reconstruction from white
    slope noise: P(k) ~ 1/k^2)."""
    mask = pupil.circular_mask(24)
    out = {}
    for spectrum in ("white", "shack-hartmann"):
        measured, truth = run(noisy(rms=3.0, spectrum=spectrum, frames=1500))
        k, p = radial_psd((measured - truth) * mask, 16)
        out[spectrum] = np.polyfit(np.log(k), np.log(p), 1)[0]
    assert abs(out["white"]) < 0.2, out
    assert -2.4 < out["shack-hartmann"] < -1.6, out


def test_noise_is_seeded_and_blocking_does_not_change_the_bytes():
    sc = noisy(spectrum="shack-hartmann", frames=700)
    a_meas, a_truth = run(sc, block=1000)
    b_meas, b_truth = run(sc, block=37)
    assert a_meas.tobytes() == b_meas.tobytes() and a_truth.tobytes() == b_truth.tobytes()
    plain = np.concatenate(list(simulate(sc, block=91)))
    assert plain.astype(np.float64).tobytes() == a_meas.tobytes()
    c_meas, c_truth = run(noisy(spectrum="shack-hartmann", frames=700, seed=5))
    da, dc = (a_meas - a_truth).ravel(), (c_meas - c_truth).ravel()
    assert abs(np.corrcoef(da, dc)[0, 1]) < 0.05           # another seed, other noise


def test_noise_table_in_toml_and_bad_values_are_one_line():
    text = """
n_pix = 16
frames = 10
[noise]
rms = 1.5
spectrum = "shack-hartmann"
truth = true
[[layers]]
r0 = 0.1
"""
    sc = load_scenario(text)
    assert sc.noise == Noise(rms=1.5, spectrum="shack-hartmann", truth=True)
    assert load_scenario(sc.to_toml()) == sc
    for bad, word in (("rms = -1.0", "noise.rms"), ('spectrum = "pink"', "spectrum"),
                      ("colour = 1", "unknown key"), ('truth = "yes"', "truth")):
        with pytest.raises(TTError) as info:
            load_scenario(text.replace("rms = 1.5", bad) if "rms" in bad or "colour" in bad
                          else text.replace('spectrum = "shack-hartmann"', bad)
                          if "spectrum" in bad else text.replace("truth = true", bad))
        assert "\n" not in str(info.value) and word in str(info.value), str(info.value)
