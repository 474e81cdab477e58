"""Sub-pixel motion without interpolation artifacts (issue 11, item 0).

The legacy ``motion = "bilinear"`` screen is cyclostationary: within one pixel period a sample
changes linearly in time, so a linear predictor is nearly perfect between pixel crossings and
fails at each one. The ``"box"`` motion (a fine screen moved by whole fine rows, averaged over
each pupil pixel along the wind) must give statistics that do not depend on the sub-pixel offset.
"""

import math

import numpy as np
import pytest

from telemetry_tools.control.eof import EOF
from telemetry_tools.optics import pupil
from telemetry_tools.optics.turbulence import Layer
from telemetry_tools.scenarios.frozen_flow import Scenario
from telemetry_tools.sim.frozen_flow import simulate

LAG = 2
TRAIN, EVAL, N_HIST = 24_000, 4_000, 1
BINS = 6


def default_like(direction, motion):
    """The default scenario (24 px, D/r0 = 100, 10 m/s, 1 kHz, PTT removed), shortened."""
    return Scenario(layers=(Layer(r0=0.10, speed=10.0, direction=direction),), diameter=10.0,
                    n_pix=24, rate=1000.0, frames=TRAIN + EVAL + 10, lag=LAG, seed=20240601,
                    motion=motion)


def residuals(sc):
    """Residuals (frames, valid points) in nm of the hold x(t+lag) - x(t) and of an EOF (n = 2,
    the paper's alpha = 1 rad^2) trained on the first frames, over the evaluation frames; the
    frames' indices; and each valid point's along-wind coordinate (pixels)."""
    mask = pupil.circular_mask(sc.n_pix, sc.obstruction).ravel()
    x = np.concatenate([b.reshape(len(b), -1)[:, mask] for b in simulate(sc, block=5000)])
    x = x.astype(np.float64)
    eof = EOF(n=N_HIST, lag=LAG, alpha=6333.0).fit(x[:TRAIN])
    t = np.arange(TRAIN, len(x) - LAG)                    # prediction times
    pred = eof.predict(x[TRAIN - N_HIST + 1:len(x) - LAG])
    n = sc.n_pix
    c = np.arange(n) - (n - 1) / 2
    yy, xx = np.meshgrid(c, c, indexing="ij")
    th = math.radians(sc.layers[0].direction)
    u = (xx * math.cos(th) + yy * math.sin(th)).ravel()[mask]
    return t + LAG, x[t + LAG] - x[t], x[t + LAG] - pred, u


def binned_spread(frames, res, u, e):
    """max/min - 1 of the RMS of the residual samples binned by their own fractional pixel
    offset (the screen position under that point, frac(F e - u)), and the per-bin RMS."""
    frac = (frames[:, None] * e - u[None, :]) % 1.0
    b = np.minimum((frac * BINS).astype(int), BINS - 1).ravel()
    sq = (res ** 2).ravel()
    rms = np.sqrt(np.bincount(b, sq, BINS) / np.bincount(b, None, BINS))
    return rms.max() / rms.min() - 1.0, rms


def frame_rms(res):
    return np.sqrt(np.mean(res ** 2, axis=1))


def line_strength(rms, e):
    """Periodogram power at the pixel-crossing frequency e (cycles/frame, +-1 bin) over the
    median power of the band [e/2, 2e] around it."""
    r = rms - rms.mean()
    p = np.abs(np.fft.rfft(r * np.hanning(len(r)))) ** 2
    f = np.fft.rfftfreq(len(r))
    k = int(round(e * len(r)))
    band = (f > e / 2) & (f < 2 * e) & (np.abs(np.arange(len(f)) - k) > 2)
    return p[k - 1:k + 2].max() / np.median(p[band])


E_PX = 10.0 / (10.0 / 24) / 1000.0      # pupil pixels per frame in the default scenario


@pytest.mark.parametrize("direction", [0.0, 30.0, 90.0])
def test_box_motion_statistics_do_not_depend_on_the_sub_pixel_offset(direction):
    """Hold and EOF residuals binned by the fractional pixel offset under each sample vary by
    <= 5 % and <= 30 % across bins (measured: 1.2 % and 1.4 %), and the EOF's per-frame RMS has
    no artifact line at the crossing frequency. (At axis-aligned winds a frozen screen moving
    one pixel every 1/e frames over a pixel grid makes every per-frame RMS series nearly periodic
    with that period in each realisation, with a random phase: the hold shows it in both modes
    (line ~300-1000 x the background); what must go is the phase-locked artifact, ~9 000 x with
    bilinear motion against ~40 x here.)"""
    frames, hold, eof, u = residuals(default_like(direction, "box"))
    hold_spread, hold_bins = binned_spread(frames, hold, u, E_PX)
    eof_spread, eof_bins = binned_spread(frames, eof, u, E_PX)
    assert hold_spread <= 0.05, hold_bins
    assert eof_spread <= 0.30, eof_bins
    assert line_strength(frame_rms(eof), E_PX) < 100.0
    # the predictor works (it beats the hold), so the flatness is not that of a useless filter
    assert np.median(frame_rms(eof)) < 0.7 * np.median(frame_rms(hold))


@pytest.mark.parametrize("direction", [0.0, 90.0])
def test_legacy_bilinear_motion_fails_the_same_test(direction):
    """The same measurement on motion = "bilinear": the EOF residual varies by ~40 % across
    offset bins on this short run (0.19 to 6.2 nm on the 70 000-frame default log) with a
    line ~9 000 x the background at the crossing frequency. (At 30 deg the pupil mixes offsets:
    per-sample bins still vary by ~22 %, the per-frame RMS shows no line.)"""
    frames, hold, eof, u = residuals(default_like(direction, "bilinear"))
    eof_spread, eof_bins = binned_spread(frames, eof, u, E_PX)
    assert eof_spread > 0.30, eof_bins
    assert line_strength(frame_rms(eof), E_PX) > 1000.0
