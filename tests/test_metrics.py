"""Metrics: per-frame RMS with piston removed, summaries, Welch PSDs, gains."""

from __future__ import annotations

import numpy as np
import pytest

from telemetry_tools.control import metrics as mt
from telemetry_tools.control.metrics import gain, psd, rms, summary
from telemetry_tools.errors import TTError


def test_rms_known_values_and_piston():
    frame = np.array([[1.0, -1.0, 1.0, -1.0]])
    assert rms(frame)[0] == 1.0
    assert rms(frame + 7.0)[0] == pytest.approx(1.0, rel=1e-15)       # piston removed
    assert rms(frame + 7.0, remove_piston=False)[0] == pytest.approx(np.sqrt(50.0), rel=1e-15)
    assert rms(np.full((3, 5), 4.0)).tolist() == [0.0, 0.0, 0.0]


def test_rms_matches_std_across_blocks_float32(monkeypatch):
    rng = np.random.default_rng(2)
    X = (rng.standard_normal((5000, 300)) * 30 + 1e4).astype(np.float32)  # big piston
    monkeypatch.setattr(mt, "_BLOCK_BYTES", 8 * 300 * 777)   # 777 rows per block: 7 blocks
    r = rms(X)
    assert r.shape == (5000,) and r.dtype == np.float64
    np.testing.assert_allclose(r, X.astype(np.float64).std(axis=1), rtol=1e-12)
    r0 = rms(X, remove_piston=False)
    np.testing.assert_allclose(r0, np.sqrt((X.astype(np.float64) ** 2).mean(axis=1)), rtol=1e-12)


def test_rms_mask_selects_points():
    rng = np.random.default_rng(4)
    X = rng.standard_normal((20, 16))
    mask = np.zeros(16, bool)
    mask[[1, 3, 4, 9, 15]] = True
    np.testing.assert_allclose(rms(X, mask=mask), X[:, mask].std(axis=1), rtol=1e-14)
    np.testing.assert_allclose(rms(X, mask=mask.reshape(4, 4)), X[:, mask].std(axis=1))
    with pytest.raises(TTError, match="mask has 3 points"):
        rms(X, mask=np.ones(3, bool))
    with pytest.raises(TTError, match="no valid points"):
        rms(X, mask=np.zeros(16, bool))
    with pytest.raises(TTError):
        rms(np.zeros((2, 3, 4)))


def test_summary_statistics():
    s = summary(np.arange(1, 101, dtype=float))
    assert s == {"median_rms_nm": 50.5, "mean_rms_nm": 50.5,
                 "p90_rms_nm": pytest.approx(90.1), "frames": 100}
    s = summary(np.array([3.0, 1.0, 2.0, 100.0]))
    assert s["median_rms_nm"] == 2.5 and s["mean_rms_nm"] == 26.5
    with pytest.raises(TTError, match="no evaluation frames"):
        summary(np.array([]))
    with pytest.raises(TTError, match="1 of 3"):
        summary(np.array([1.0, np.nan, 2.0]))


def test_psd_white_noise_level_parseval_and_tone():
    rng = np.random.default_rng(9)
    rate, sigma = 1000.0, 3.0
    x = rng.standard_normal(200_000) * sigma
    f, p = psd(x, rate, nperseg=1024)
    assert f[0] == 0.0 and f[-1] == rate / 2 and p.shape == f.shape
    # one-sided white level = 2 sigma^2 / rate; Parseval: the integral is the variance
    assert np.median(p[5:-5]) == pytest.approx(2 * sigma**2 / rate, rel=0.03)
    assert np.trapezoid(p, f) == pytest.approx(sigma**2, rel=0.02)
    t = np.arange(20_000) / rate
    tone = np.stack([np.sin(2 * np.pi * 62.5 * t), 2 * np.sin(2 * np.pi * 250 * t)], axis=1)
    f, p = psd(tone, rate)
    assert p.shape == (f.size, 2)
    assert f[np.argmax(p[:, 0])] == pytest.approx(62.5, abs=rate / 1024)
    assert f[np.argmax(p[:, 1])] == pytest.approx(250.0, abs=rate / 1024)
    assert np.trapezoid(p[:, 1], f) == pytest.approx(2.0, rel=0.02)        # mean square of 2 sin
    with pytest.raises(TTError):
        psd(x, 0.0)
    with pytest.raises(TTError):
        psd(x[:1], rate)
    with pytest.raises(TTError):
        psd(x[:100], rate, nperseg=200)


def test_gain():
    assert gain(24.0, 4.8) == pytest.approx(5.0)
    assert gain({"median_rms_nm": 57.0}, {"median_rms_nm": 24.0}) == pytest.approx(57 / 24)
    assert gain({"mean_rms_nm": 10.0}, {"mean_rms_nm": 5.0}, key="mean_rms_nm") == 2.0
    assert gain(1.0, 0.0) == float("inf")
    with pytest.raises(TTError, match="no 'p90_rms_nm'"):
        gain({"median_rms_nm": 1.0}, {"median_rms_nm": 1.0}, key="p90_rms_nm")
