"""Turbulence that changes (issue 11, item 2): speed / r0 schedules and boiling; noisy and
evolving scenarios through ``tt ingest`` (the /truth/phase channel, one-line errors)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from test_atmosphere import box_expectation, mean_sf

from telemetry_tools.cli import main
from telemetry_tools.log.reader import LogReader
from telemetry_tools.optics import pupil
from telemetry_tools.optics.atmosphere import FrozenFlow
from telemetry_tools.optics.turbulence import (
    Layer,
    schedule_integral,
    schedule_values,
    structure_function,
)
from telemetry_tools.scenarios.frozen_flow import load_scenario

SAMPLE_DATA = Path(__file__).resolve().parents[1] / "sample_data"


def shift_x(a, b, max_shift=12):
    """Displacement (pixels along +x) that maps frame a onto frame b: the peak of the
    normalised cross-correlation of their x-gradients over whole-pixel shifts, refined by a
    parabola through the peak and its neighbours."""
    ga, gb = np.diff(a, axis=1), np.diff(b, axis=1)
    m = ga.shape[1]

    def corr(s):
        x, y = ga[:, :m - s], gb[:, s:]
        x, y = x - x.mean(), y - y.mean()
        return np.sum(x * y) / np.sqrt(np.sum(x * x) * np.sum(y * y))

    c = np.array([corr(s) for s in range(max_shift + 2)])
    j = int(np.argmax(c[:max_shift + 1]))
    if j == 0:
        return 0.0
    y0, y1, y2 = c[j - 1], c[j], c[j + 1]
    return j + 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)


def test_schedules_interpolate_hold_and_step():
    sch = ((1.0, 5.0), (2.0, 15.0), (2.0, 20.0), (3.0, 20.0))
    t = np.array([0.0, 1.0, 1.5, 1.999, 2.0, 2.5, 4.0])
    np.testing.assert_allclose(schedule_values(sch, t), [5, 5, 10, 14.99, 20, 20, 20])
    # the integral is the area under that curve (5 until 1 s, a ramp to 15, a step to 20)
    np.testing.assert_allclose(schedule_integral(sch, np.array([0.5, 1.0, 2.0, 3.0, 4.0])),
                               [2.5, 5.0, 15.0, 35.0, 55.0])


def test_a_wind_ramp_is_seen_as_the_requested_speed_at_each_time():
    """Speed ramps 4 -> 16 m/s over 2 s, then steps to 8 m/s: the cross-correlation peak of
    frames k apart (k = the frames for ~6 px at the scheduled speed) gives the displacement the
    schedule integrates to 0.2 px, i.e. the speed to ~3 %, at every time tested."""
    n, rate, dx = 32, 1000.0, 10.0 / 32
    sch = ((0.0, 4.0), (2.0, 16.0), (2.0, 8.0), (3.0, 8.0))
    flow = FrozenFlow([Layer(r0=0.1, speed_schedule=sch)], diameter=10.0, n_pix=n, rate=rate,
                      seed=3)
    frames = flow.step(3300)
    for f in (100, 600, 1200, 1700, 1950, 2400, 2900):
        k = int(6 * dx * rate / schedule_values(sch, np.array([f / rate]))[0])
        want = (schedule_integral(sch, np.array([(f + k) / rate]))[0]
                - schedule_integral(sch, np.array([f / rate]))[0]) / dx
        got = shift_x(frames[f], frames[f + k])
        assert got == pytest.approx(want, abs=0.2), (f, k, got, want)
        mean_speed = want * dx / (k / rate)                   # what the schedule asks for
        assert got * dx / (k / rate) == pytest.approx(mean_speed, rel=0.04)


def test_r0_schedule_scales_the_phase_as_r0_to_minus_five_sixths():
    a = FrozenFlow([Layer(r0=0.1, speed=10.0)], n_pix=16, seed=2).step(400)
    sch = ((0.0, 1.0), (0.4, 2.0))
    b = FrozenFlow([Layer(r0=0.1, speed=10.0, r0_schedule=sch)], n_pix=16, seed=2).step(400)
    factor = schedule_values(sch, np.arange(400) / 1000.0) ** (-5 / 6)
    np.testing.assert_allclose(b, a * factor[:, None, None], rtol=1e-12, atol=1e-9)


def test_boiling_decorrelates_with_the_requested_time_and_keeps_kolmogorov():
    """boil_time = 40 frames, wind 0.1 px/frame along +x: in the frame moving with the wind
    (frames 10 m apart shifted by m pixels) the correlation falls as exp(-tau / 40 frames) (to
    0.06), while the structure function at each time stays within 10 % of Kolmogorov (box
    sampled) at 2..8 px. Frozen flow, for contrast, stays correlated (> 0.97)."""
    n, rate, dx = 24, 1000.0, 10.0 / 24
    tau_c = 0.040
    lags_frames = np.array([10, 20, 40, 60, 100])
    corr = {True: [], False: []}
    sf_windows = []
    for seed in range(12):
        for boil in (True, False):
            ly = Layer(r0=0.1, speed=0.1 * dx * rate, boil_time=tau_c if boil else None)
            x = FrozenFlow([ly], diameter=10.0, n_pix=n, rate=rate, seed=seed).step(1600)
            c = []
            for lag in lags_frames:
                m = lag // 10                                 # whole pixels moved
                a = x[:-lag:7, :, :n - m]
                b = x[lag::7, :, m:]
                a = a - a.mean(axis=(1, 2), keepdims=True)
                b = b - b.mean(axis=(1, 2), keepdims=True)
                c.append(np.sum(a * b) / np.sqrt(np.sum(a * a) * np.sum(b * b)))
            corr[boil].append(c)
            if boil:
                sf_windows.append([mean_sf(x[w:w + 400:10], [2, 4, 8]) for w in (0, 600, 1200)])
    got = np.mean(corr[True], axis=0)
    np.testing.assert_allclose(got, np.exp(-lags_frames / (tau_c * rate)), atol=0.06)
    assert np.min(np.mean(corr[False], axis=0)) > 0.97
    screen = FrozenFlow([Layer(r0=0.1, speed=0.1 * dx * rate)], diameter=10.0, n_pix=n,
                        rate=rate)._screens[0]
    model = box_expectation(np.array([2, 4, 8]), dx, 0.1, screen.h, screen.L)
    sf = np.mean(sf_windows, axis=0)                          # (windows, lags)
    np.testing.assert_allclose(sf / model, 1.0, atol=0.10)
    assert np.all(np.abs(model / structure_function(np.array([2, 4, 8]) * dx, 0.1) - 1) < 0.1)


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("tt ingest: error: ") and "Traceback" not in err, err
    return lines[0]


BASE = 'name = "t"\nn_pix = 16\nframes = 200\nseed = 1\n'


@pytest.mark.parametrize("extra, layer, words", [
    ("", "r0 = 0.1\nspeed_schedule = [[0.0, 10.0], [0.5, 12.0]]\n", "after the run ends"),
    ("", "r0 = 0.1\nr0_schedule = [[0.0, 1.0], [0.3, 0.5]]\n", "after the run ends"),
    ("[noise]\nrms = -1.0\n", "r0 = 0.1\n", "noise.rms"),
    ("", "r0 = 0.1\nboil_time = -0.5\n", "boil_time"),
    ("", "r0 = 0.1\nboil_time = 0.0\n", "boil_time"),
    ("", "r0 = 0.1\nspeed_schedule = [[0.1, 10.0], [0.05, 12.0]]\n", "must not decrease"),
    ("", "r0 = 0.1\nspeed_schedule = [[0.0, -1.0]]\n", "speed_schedule"),
    ('motion = "bilinear"\n', "r0 = 0.1\nspeed_schedule = [[0.0, 10.0]]\n", "motion"),
    ('motion = "sinc"\n', "r0 = 0.1\n", "motion"),
])
def test_bad_evolution_or_noise_input_is_one_line_exit_1_at_ingest(tmp_path, capsys, extra,
                                                                    layer, words):
    # top-level keys before any table, tables after them
    top, table = (extra, "") if not extra.startswith("[") else ("", extra)
    scen = tmp_path / "bad.toml"
    scen.write_text(BASE + top + table + "\n[[layers]]\n" + layer)
    out = tmp_path / "out.mcap"
    capsys.readouterr()
    code = main(["ingest", str(scen), "-o", str(out), "-q"])
    err = capsys.readouterr().err
    assert code == 1 and not out.exists()
    assert words in one_error_line(err)


def test_ingest_records_truth_phase_and_noise(tmp_path, capsys):
    scen = tmp_path / "noisy.toml"
    scen.write_text(BASE + '\n[noise]\nrms = 2.5\nspectrum = "white"\ntruth = true\n'
                    "\n[[layers]]\nr0 = 0.1\nspeed = 10.0\n")
    out = tmp_path / "noisy.mcap"
    assert main(["ingest", str(scen), "-o", str(out), "-q"]) == 0
    with LogReader(out) as r:
        assert {"/wfs/phase", "/truth/phase"} <= set(r.channels)
        meas = r.read("/wfs/phase").data.astype(np.float64)
        truth = r.read("/truth/phase").data.astype(np.float64)
        meta = r.metadata["telemetry_tools"]
    assert meta["noise_rms_nm"] == "2.5" and meta["truth_channel"] == "/truth/phase"
    mask = pupil.circular_mask(16).ravel()
    d = (meas - truth)[:, mask]
    assert np.sqrt(np.mean(d ** 2)) == pytest.approx(2.5, rel=0.05)
    # the truth channel is the noise-free scenario, bit for bit
    clean = tmp_path / "clean.toml"
    clean.write_text(BASE + "\n[[layers]]\nr0 = 0.1\nspeed = 10.0\n")
    assert main(["ingest", str(clean), "-o", str(tmp_path / "clean.mcap"), "-q"]) == 0
    with LogReader(tmp_path / "clean.mcap") as r:
        assert r.read("/wfs/phase").data.tobytes() == truth.astype(np.float32).tobytes()


@pytest.mark.parametrize("name", ["noisy.toml", "rotating_wind.toml", "wind_change.toml",
                                  "boiling.toml"])
def test_sample_scenarios_load_and_say_what_they_are_for(name):
    path = SAMPLE_DATA / name
    text = path.read_text()
    assert text.startswith("#") and "for" in text.split("\n\n")[0].lower()
    sc = load_scenario(path)
    assert sc.frames >= 70_000 and sc.motion == "box"
    assert math.isfinite(sc.r0_total)
    assert load_scenario(sc.to_toml()) == sc               # schedules and noise round trip


def shift_xy(a, b, max_shift=9):
    """(dx, dy) pixels mapping frame a onto frame b: peak of the normalised cross-correlation
    of their Laplacians over whole-pixel shifts, refined by a parabola along each axis."""
    def lap(z):
        return (z[1:-1, 2:] + z[1:-1, :-2] + z[2:, 1:-1] + z[:-2, 1:-1] - 4 * z[1:-1, 1:-1])

    la, lb = lap(a), lap(b)
    m = la.shape[0]

    def corr(sx, sy):
        x = la[max(-sy, 0):m - max(sy, 0), max(-sx, 0):m - max(sx, 0)]
        y = lb[max(sy, 0):m + min(sy, 0), max(sx, 0):m + min(sx, 0)]
        x, y = x - x.mean(), y - y.mean()
        return np.sum(x * y) / np.sqrt(np.sum(x * x) * np.sum(y * y))

    r = range(-max_shift - 1, max_shift + 2)
    c = np.array([[corr(sx, sy) for sx in r] for sy in r])
    inner = c[1:-1, 1:-1]
    iy, ix = np.unravel_index(np.argmax(inner), inner.shape)
    iy, ix = iy + 1, ix + 1

    def refine(y0, y1, y2):
        return 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)

    dx = ix - max_shift - 1 + refine(c[iy, ix - 1], c[iy, ix], c[iy, ix + 1])
    dy = iy - max_shift - 1 + refine(c[iy - 1, ix], c[iy, ix], c[iy + 1, ix])
    return dx, dy


def test_a_turning_wind_is_seen_moving_along_the_requested_direction():
    """Wind at 8 m/s turning 0 -> 120 deg over 3 s: the displacement between frames 100 apart
    (2.6 px) points along the scheduled direction (to 5 deg) and has the scheduled length (to
    0.3 px) at every time tested (measured: within 3.3 deg and 0.22 px; the estimator alone is
    off by ~0.1 px on a fixed 65 deg wind, and the pattern turning with the wind, 4 deg in 100
    frames, adds a little); and a constant direction schedule at 90 deg moves frames by
    exactly 3 px along +y in 12 frames at 0.25 px/frame (the same exact property as the fixed
    directions)."""
    n, rate, dx, k = 32, 1000.0, 10.0 / 32, 100
    dsch = ((0.0, 0.0), (3.0, 120.0))
    flow = FrozenFlow([Layer(r0=0.1, speed=8.0, direction_schedule=dsch)], diameter=10.0,
                      n_pix=n, rate=rate, seed=4)
    frames = flow.step(3000)
    for f in (100, 800, 1500, 2200, 2800):
        th = np.radians(schedule_values(dsch, np.arange(f, f + k) / rate))
        want = np.array([np.sum(np.cos(th)), np.sum(np.sin(th))]) * 8.0 / rate / dx
        got = np.array(shift_xy(frames[f], frames[f + k]))
        ang = math.degrees(math.atan2(got[1], got[0]) - math.atan2(want[1], want[0]))
        assert abs((ang + 180) % 360 - 180) < 5.0, (f, got, want)
        assert np.hypot(*got) == pytest.approx(np.hypot(*want), abs=0.3), (f, got, want)
    dx24 = 10.0 / 24
    still = FrozenFlow([Layer(r0=0.1, speed=0.25 * dx24 * rate,
                              direction_schedule=((0.0, 90.0),))], n_pix=24, seed=3).step(40)
    np.testing.assert_allclose(still[12][3:], still[0][:-3], atol=1e-10 * np.abs(still).max())
