"""Focal-plane and temporal metrics inside tt replay: physics on simulated turbulence, the DM-log
path, the CLI's table / JSON / figures, and the rejection transfer function against its model."""

from __future__ import annotations

import json

import numpy as np
import pytest

from telemetry_tools.playback.engine import replay
from telemetry_tools.playback.focal import FocalConfig
from telemetry_tools.playback.telemetry import RAD2_500NM_IN_NM2, Telemetry


def simulated(name: str, frames: int) -> Telemetry:
    from importlib.resources import files

    from telemetry_tools.optics.pupil import circular_mask
    from telemetry_tools.scenarios.frozen_flow import load_scenario
    from telemetry_tools.sim.frozen_flow import simulate

    sc = load_scenario(files("telemetry_tools.sample_data") / name)
    sc = sc.replace(frames=frames)
    mask = circular_mask(sc.n_pix, sc.obstruction)
    X = np.concatenate([blk[:, mask] for blk in simulate(sc)])
    fr = np.arange(len(X), dtype=np.int64)
    return Telemetry(X=X, frames=fr, times_ns=fr * 10**6, mask=mask, rate=sc.rate, units="nm",
                     channel="/wfs/phase", path=name)


@pytest.fixture(scope="module")
def short_default() -> Telemetry:
    # The default scenario (24 px, D/r0 = 100, 10 m/s, 1 kHz) cut to 25 000 frames for speed.
    return simulated("default.toml", 25_000)


def test_eof_darkens_the_dark_zone_of_the_default_scenario(short_default):
    res = replay(short_default, l=20_000, n=2, alpha=RAD2_500NM_IN_NM2, lag=2, eval_frames=3_000,
                 focal=FocalConfig())
    f = res.focal
    c = {k: v.contrast for k, v in f.controllers.items()}
    s = {k: v.strehl for k, v in f.controllers.items()}
    med = {k: v.summary["median_rms_nm"] for k, v in res.controllers.items()}
    assert med["eof"] < med["no_prediction"] < med["integrator"], med
    assert c["eof"] < c["no_prediction"] < c["integrator"], c
    assert c["eof"] * 3 < c["no_prediction"], c
    assert s["eof"] > s["no_prediction"] > s["integrator"], s
    # Strehl ≈ exp(−σ²) at 1650 nm from the RMS (median vs mean of the frames: 15 %)
    for k in s:
        sigma = 2 * np.pi * res.controllers[k].summary["mean_rms_nm"] / 1650.0
        assert s[k] == pytest.approx(np.exp(-sigma ** 2), rel=0.15), (k, s[k], sigma)
    assert f.dark_zone == (3.0, 10.0) and f.control_radius == 12.0
    # The wind-driven halo: the integrator's residual lags the flow, so its coronagraphic image
    # holds more light along the wind (x, the scenario's wind direction) than across it.
    img = f.controllers["integrator"].coronagraph
    x = f.coordinates
    r = np.hypot(*np.meshgrid(x, x))
    ang = np.arctan2(*np.meshgrid(x, x)[::-1])
    ring = (r > 3) & (r < 10)
    along = ring & (np.abs(np.cos(ang)) > np.cos(np.pi / 8))
    across = ring & (np.abs(np.sin(ang)) > np.cos(np.pi / 8))
    assert img[along].mean() > 2 * img[across].mean()
    # JSON records what it used
    js = res.to_json()["focal"]
    assert js["wavelength_nm"] == 1650.0 and js["pad"] == 4.0
    assert js["dark_zone_lambda_d"] == [3.0, 10.0]
    assert js["controllers"]["eof"]["dark_zone_contrast"] == pytest.approx(c["eof"])
    # ... and in which precision the focal-plane FFTs ran (float64 by default; float32 is an
    # option, bound tested in test_focal.py::test_float32_ffts_stay_within_1e4_of_float64)
    assert f.precision == "float64" and js["fft_precision"].startswith("float64")


def test_integrator_rejection_matches_its_transfer_function():
    from telemetry_tools.control.baselines import Hold, Integrator
    from telemetry_tools.control.temporal import (
        hold_rejection,
        integrator_rejection,
        mean_psd,
        rejection,
    )

    rng = np.random.default_rng(3)
    X = np.cumsum(rng.standard_normal((40_000, 8)), axis=0) * 0.1  # random walk: red input
    X += rng.standard_normal(X.shape)  # plus white: power at every frequency
    rate, g, lag = 1000.0, 0.3, 2
    t0, t1 = 2_000, 40_000 - lag
    f, p_in = mean_psd(X[t0 + lag:t1 + lag], rate, nperseg=512)
    for r, model in ((Integrator(gain=g, lag=lag).residuals(X, t0, t1),
                      integrator_rejection(f, rate, g, lag)),
                     (Hold(lag=lag).residuals(X, t0, t1), hold_rejection(f, rate, lag))):
        _, p = mean_psd(r, rate, nperseg=512)
        h = rejection(p, p_in)
        band = (f > 20) & (f < 480)
        np.testing.assert_allclose(h[band], model[band], rtol=0.2)
    # the model's overshoot: an integrator at g = 0.3 amplifies near its bandwidth
    assert integrator_rejection(np.array([150.0]), rate, g, lag)[0] > 1.0


def tt(argv: list[str], capsys) -> tuple[int, str, str]:
    from telemetry_tools.cli import main

    code = main(argv)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def test_replay_cli_prints_focal_metrics_writes_figures_and_refuses_a_dark_zone_too_wide(
        tmp_path, capsys):
    from dm_logs import write_dm_vector_log

    log, *_ = write_dm_vector_log(tmp_path / "dm.mcap", T=1500)
    run = ["replay", str(log), "--l", "800", "--n", "2", "--quiet", "--rrd", ""]
    code, stdout, err = tt([*run, "--json", "--figures", str(tmp_path / "fig"), "--metric",
                            "contrast", "--wavelength", "1000"], capsys)
    assert code == 0, err
    out = json.loads(stdout)
    f = out["focal"]
    assert f["wavelength_nm"] == 1000.0
    # 16 actuators ≈ 5 across: control radius 2.5 λ/D, so the default 3:10 shrinks, with a note
    assert f["control_radius_lambda_d"] == 2.5
    assert f["dark_zone_lambda_d"] == [0.75, 2.5]
    assert any("instead of the default" in w for w in out["warnings"])
    assert out["metric"] == "contrast"
    assert out["scores"]["eof"] == f["controllers"]["eof"]["dark_zone_contrast"]
    assert out["scores"]["eof"] < out["scores"]["no_prediction"]
    names = {p.rsplit("/", 1)[-1] for p in out["figures"]}
    assert names == {"rms_series.png", "psf_coronagraph.png", "contrast.png",
                     "psd_rejection.png", "mode_variance.png"}
    for name in names:
        assert (tmp_path / "fig" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # table form: one focal block with every controller
    rrd = tmp_path / "dm.rrd"
    code, stdout, err = tt([*run[:-2], "--rrd", str(rrd)], capsys)
    assert code == 0, err
    assert "focal plane at 1650 nm" in stdout and "Strehl" in stdout
    # the recording holds the focal images beside the maps, and the maps' own colour bars
    from rerun.chunk import RrdReader

    paths = {c.entity_path for c in RrdReader(rrd).stream().to_chunks()}
    for k in ("eof", "integrator", "no_prediction"):
        assert {f"/focal/coronagraph/{k}/image", f"/focal/psf/{k}/image",
                f"/focal/short_coronagraph/{k}/image", f"/focal/contrast_curve/{k}",
                f"/maps/residual/{k}/colorbar/image"} <= paths, sorted(paths)
    assert "/focal/summary" in paths
    # each residual has its own colour scale (EOF's is not a blank square on the integrator's)
    tops = {}
    for c in RrdReader(rrd).stream().to_chunks():
        if c.entity_path.endswith("/colorbar/ticks") and c.entity_path.startswith("/maps/resid"):
            labels = c.to_record_batch().column("Points2D:labels").to_pylist()[0]
            tops[c.entity_path.split("/")[3]] = float(labels[-1].split()[0])
    assert set(tops) == {"eof", "integrator", "no_prediction"}
    assert tops["eof"] < 0.2 * tops["integrator"], tops
    # an explicit dark zone beyond the control radius: one line, exit 1
    code, _, err = tt([*run, "--dark-zone", "3:10"], capsys)
    assert code == 1
    assert err.count("\n") == 1 and "control" in err and "Traceback" not in err
    # existing figures are not overwritten without --force
    code, _, err = tt([*run, "--figures", str(tmp_path / "fig")], capsys)
    assert code == 1 and "exists" in err


@pytest.fixture(scope="module")
def ff_log(tmp_path_factory):
    from test_search_cli import frozen_flow

    from telemetry_tools.log.writer import write_log

    T, side = 2400, 16
    path = tmp_path_factory.mktemp("focal") / "ff16.mcap"
    maps = frozen_flow(T, side, speed=0.37, seed=2)
    yy, xx = np.mgrid[:side, :side] + 0.5 - side / 2
    mask = np.hypot(yy, xx) <= side / 2
    maps[:, ~mask] = 0.0
    frames = np.arange(T, dtype=np.int64)
    with write_log(path) as w:
        w.add_metadata("telemetry_tools", {"schema_version": "1", "rate_hz": "1000",
                                           "units": "nm", "lag_frames": "2",
                                           "n_pix": str(side), "source": "test"})
        w.add_array_attachment("pupil_mask.npy", mask)
        w.add_image_channel("/wfs/phase", side, side)
        w.write("/wfs/phase", frames, frames * 1_000_000, maps)
    return path, T


@pytest.mark.parametrize("metric", ["contrast", "strehl"])
def test_grid_metric_equals_replay_cell_by_cell(ff_log, tmp_path, capsys, metric):
    path, T = ff_log
    prefix = tmp_path / "g"
    opts = ["--dark-zone", "2:6", "--wavelength", "800"]
    code, out, err = tt(["grid", str(path), "--l", "600:1800:3", "--n", "1:2", "-o", str(prefix),
                         "--metric", metric, "--json", "--quiet", *opts], capsys)
    assert code == 0, err
    res = json.loads(out)
    assert res["params"]["dark_zone_lambda_d"] == [2.0, 6.0]
    assert res["params"]["wavelength_nm"] == 800.0
    cells = res["cells"]
    start, ev = 1, T - 1 - 1800 - 2
    for c in cells[::2]:  # three of the six cells (each replay retrains)
        code, rout, rerr = tt(["replay", str(path), "--l", str(c["l"]), "--n", str(c["n"]),
                               "--start", str(start), "--eval", str(ev), "--rrd", "", "--json",
                               "--quiet", "--metric", metric, *opts], capsys)
        assert code == 0, rerr
        r = json.loads(rout)
        assert c[metric] == pytest.approx(r["scores"]["eof"], rel=1e-6)  # as the RMS cells
        assert c[f"hold_{metric}"] == pytest.approx(r["scores"]["no_prediction"], rel=1e-9)
    best = (max if metric == "strehl" else min)(cells, key=lambda c: c[metric])
    assert (res["optimum"]["l"], res["optimum"]["n"]) == (best["l"], best["n"])
    for ext in (".csv", ".parquet", ".png", ".rrd"):
        assert (tmp_path / f"g{ext}").stat().st_size > 0
    code, out, err = tt(["grid", str(path), "--l", "600:1800:3", "--n", "1:2", "-o",
                         str(tmp_path / "t"), "--metric", metric, "--quiet", *opts], capsys)
    assert code == 0 and ("dark-zone raw contrast" in out or "Strehl ratio at 800 nm" in out)


BENCH = """
type = "bench"
name = "small"
seed = 3
frames = 16000
[[atmosphere.layers]]
speed = 10.0
[dm]
actuators = 12
pupil_pixels = 24
[wfs]
subapertures = 10
"""


def test_eof_darkens_the_dark_zone_of_a_bench_log(tmp_path, capsys):
    """A closed-loop bench log (slopes + DM commands, POL rebuilt, scored through the influence
    functions): EOF's dark zone is darker than the integrator's and the hold's."""
    toml = tmp_path / "small.toml"
    toml.write_text(BENCH)
    log = tmp_path / "bench.mcap"
    code, _, err = tt(["ingest", str(toml), "-o", str(log), "-q"], capsys)
    assert code == 0, err
    code, out, err = tt(["replay", str(log), "--l", "12000", "--n", "2", "--quiet", "--rrd", "",
                         "--closed-loop", "off", "--json", "--dark-zone", "2:6"], capsys)
    assert code == 0, err
    f = json.loads(out)["focal"]
    c = {k: v["dark_zone_contrast"] for k, v in f["controllers"].items()}
    s = {k: v["strehl"] for k, v in f["controllers"].items()}
    assert f["control_radius_lambda_d"] == 6.0  # 12 actuators across
    assert c["eof"] < c["no_prediction"] < c["integrator"], c
    assert s["eof"] > s["no_prediction"] > s["integrator"], s


@pytest.mark.parametrize("frames, cols, seg, dtype", [(5000, 700, 1024, np.float64),
                                                      (777, 3, 101, np.float32),
                                                      (10, 2, 10, np.float64),
                                                      (3000, 5, None, np.float32)])
def test_mean_psd_is_scipys_welch_summed_over_the_columns(frames, cols, seg, dtype):
    """The segment-by-segment Welch of ``mean_psd`` against scipy.signal.welch (Hann, half
    overlap, each segment's mean removed, one-sided density), odd and even segments, float32
    rows, more columns than one block, a drifting series (the detrend matters)."""
    from scipy.signal import welch

    from telemetry_tools.control.temporal import mean_psd
    from telemetry_tools.errors import TTError

    rng = np.random.default_rng(frames)
    x = (rng.standard_normal((frames, cols)).cumsum(axis=0) + 5.0).astype(dtype)
    f, p = mean_psd(x, 800.0, nperseg=seg)
    f_ref, p_ref = welch(x.astype(np.float64), fs=800.0, nperseg=min(frames, 1024)
                         if seg is None else seg, axis=0)
    np.testing.assert_array_equal(f, f_ref)
    np.testing.assert_allclose(p, p_ref.sum(axis=1) / cols, rtol=1e-12)
    with pytest.raises(TTError, match="nperseg"):
        mean_psd(x, 800.0, nperseg=frames + 1)


def _peak_traced(fn, *args):
    """Result of ``fn(*args)`` and the peak bytes it allocated (numpy reports to tracemalloc)."""
    import tracemalloc

    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        out = fn(*args)
        return out, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_mode_variance_makes_no_copy_of_the_series(dtype):
    """Per-mode variance equals numpy's var but allocates a small fraction of the series
    (fresh pages are what this machine pays for: ``x.var`` made two float64 temporaries the
    size of the series)."""
    from telemetry_tools.control.temporal import mode_variance

    rng = np.random.default_rng(3)
    x = (rng.standard_normal((20_000, 300)) * 40 + 7).astype(dtype)
    v, peak = _peak_traced(mode_variance, x)
    np.testing.assert_allclose(v, x.astype(np.float64).var(axis=0), rtol=1e-12)
    assert peak < 0.4 * x.shape[0] * x.shape[1] * 8, peak


def test_modal_rows_are_to_modes_in_one_reused_buffer():
    """The modal rows of the PSDs: the GEMM of ``DMMetric.to_modes`` (float32 rows cast a
    block at a time), written into one buffer reused for every controller."""
    from telemetry_tools.optics.dm import DMMetric
    from telemetry_tools.playback.focal import modal_rows

    rng = np.random.default_rng(5)
    metric = DMMetric(rng.standard_normal((60, 200)))
    buf: dict[str, np.ndarray] = {}
    x32 = rng.standard_normal((20_000, 60)).astype(np.float32)
    x64 = rng.standard_normal((20_000, 60))
    m32, peak = _peak_traced(modal_rows, x32, metric.modes_, buf)
    np.testing.assert_allclose(m32, metric.to_modes(x32), rtol=1e-12, atol=1e-12)
    assert peak < 1.3 * m32.nbytes  # the output and one block, no float64 copy of the rows
    m64, peak = _peak_traced(modal_rows, x64, metric.modes_, buf)
    assert np.shares_memory(m32, m64) and peak < 0.05 * m64.nbytes  # reused
    np.testing.assert_array_equal(m64, metric.to_modes(x64))
