"""The replay engine: the split contract, plumbing against a direct EOF, and the CLI's contract."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from telemetry_tools.errors import TTError
from telemetry_tools.playback.engine import replay
from telemetry_tools.playback.split import contiguous_runs, drop_gap_windows, split
from telemetry_tools.playback.telemetry import Telemetry


def frozen_field(T: int, side: int = 10, speed: float = 0.3, seed: int = 0) -> np.ndarray:
    """A smooth random field translated ``speed`` pixels per frame, sampled on ``side²`` points."""
    rng = np.random.default_rng(seed)
    L = side + int(speed * T) + 8
    k = np.fft.rfftfreq(4 * L)
    spec = np.zeros(len(k))
    spec[1:] = k[1:] ** (-11 / 6)
    rows = []
    for _ in range(side):
        c = spec * (rng.standard_normal(len(k)) + 1j * rng.standard_normal(len(k)))
        rows.append(np.fft.irfft(c)[:L])
    screen = np.array(rows) * 50.0  # (side, L)
    x = np.arange(side)
    out = np.empty((T, side * side), dtype=np.float32)
    for t in range(T):
        pos = x + speed * t
        i = np.floor(pos).astype(int)
        f = pos - i
        img = screen[:, i] * (1 - f) + screen[:, i + 1] * f
        out[t] = img.ravel()
    return out


def tel_from(X: np.ndarray, frames: np.ndarray | None = None) -> Telemetry:
    T = len(X)
    fr = np.arange(T, dtype=np.int64) if frames is None else frames
    return Telemetry(X=X, frames=fr, times_ns=fr * 1_000_000, mask=None, rate=1000.0,
                     units="nm", channel="/test", path="memory")


def test_split_windows_follow_the_contract():
    sp = split(100, l=50, n=3, lag=2)
    assert sp.start == 2
    assert sp.train_t == (2, 52)
    assert sp.train_frames == (0, 54)
    assert sp.eval_t == (52, 98)
    assert sp.eval_frames == (54, 100)
    # every scored frame is after every training frame
    assert sp.eval_frames[0] >= sp.train_frames[1]
    sp = split(100, l=50, n=3, lag=2, start=10, eval_frames=5)
    assert sp.eval_frames == (62, 67)


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"l": 98, "n": 2, "lag": 2}, "largest l that fits is 96"),
        ({"l": 10, "n": 0, "lag": 2}, "n must be at least 1"),
        ({"l": 10, "n": 2, "lag": 0}, "lag must be at least 1"),
        ({"l": 10, "n": 2, "lag": 2, "eval_frames": 1000}, "use eval_frames 87"),
        ({"l": 10, "n": 3, "lag": 2, "start": 0}, "--start"),
    ],
)
def test_split_errors_are_one_line(kw, needle):
    with pytest.raises(TTError) as e:
        split(100, **kw)
    assert needle in str(e.value)
    assert "\n" not in str(e.value)


def test_gaps_are_never_straddled():
    frames = np.array([0, 1, 2, 3, 4, 7, 8, 9, 10, 11, 12], dtype=np.int64)
    assert contiguous_runs(frames) == [(0, 5), (5, 11)]
    ok = drop_gap_windows(frames, n=2, lag=2)
    # positions t whose frames t-1 .. t+2 are consecutive
    expect = [all(np.diff(frames[t - 1: t + 3]) == 1) if t >= 1 and t + 2 < len(frames) else False
              for t in range(len(frames))]
    assert ok.tolist() == expect


def test_replay_matches_a_direct_fit_and_beats_the_hold():
    from telemetry_tools.control.eof import EOF
    from telemetry_tools.control.metrics import rms

    X = frozen_field(3000, side=8, speed=0.3)
    res = replay(tel_from(X), l=2000, n=2, alpha=1e-3, lag=2, map_every=50)
    sp = res.split
    model = EOF(n=2, alpha=1e-3, lag=2).fit(X[sp.train_frames[0]: sp.train_frames[1]])
    ea, eb = sp.eval_t
    pred = model.predict(X[ea - 1: eb + 2])[: eb - ea]
    direct = rms(X[ea + 2: eb + 2].astype(np.float64) - pred)
    np.testing.assert_allclose(res.controllers["eof"].rms_nm, direct, rtol=1e-10)
    hold = np.median(rms(X[ea + 2: eb + 2].astype(np.float64) - X[ea:eb]))
    assert res.controllers["no_prediction"].summary["median_rms_nm"] == pytest.approx(hold)
    # frozen flow is predictable: EOF beats the hold by a wide margin, the integrator loses to it
    med = {k: c.summary["median_rms_nm"] for k, c in res.controllers.items()}
    assert med["eof"] * 5 < med["no_prediction"] < med["integrator"]
    assert res.maps["input"].shape[0] == len(res.map_frames)


def test_replay_maps_are_made_on_first_use_and_hold_the_rows_of_their_frames():
    from telemetry_tools.control.eof import EOF

    X = frozen_field(3000, side=8, speed=0.3)
    tel = tel_from(X)
    res = replay(tel, l=2000, n=2, alpha=1e-3, lag=2, map_every=50)
    assert set(res.maps) == {"input", "prediction/eof", "residual/eof",
                             "residual/no_prediction", "residual/integrator"}
    assert res.maps._maps == {}  # none made yet: a replay without a recording needs none
    sp = res.split
    ea, eb = sp.eval_t
    model = EOF(n=2, alpha=1e-3, lag=2).fit(X[sp.train_frames[0]: sp.train_frames[1]])
    pred = model.predict(X[ea - 1: eb + 2])[: eb - ea]
    pos = np.arange(0, eb - ea, 50)[:200]
    np.testing.assert_array_equal(res.maps["input"], tel.to_map(X[ea + 2 + pos]))
    np.testing.assert_allclose(res.maps["prediction/eof"],
                               tel.to_map(pred[pos].astype(np.float32)), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(res.maps["residual/eof"],
                               tel.to_map((X[ea + 2 + pos] - pred[pos]).astype(np.float32)),
                               rtol=1e-6, atol=1e-6)
    assert res.maps["input"] is res.maps["input"]  # made once


@pytest.fixture(scope="module")
def small_log(tmp_path_factory):
    """A small real MCAP log made by `tt ingest` from a scenario TOML."""
    d = tmp_path_factory.mktemp("replay")
    toml = d / "small.toml"
    toml.write_text(
        'name = "small"\ndiameter = 10.0\nn_pix = 12\nrate = 1000.0\nframes = 4000\nlag = 2\n'
        'seed = 3\n[[layers]]\nr0 = 0.15\nspeed = 10.0\ndirection = 30.0\n')
    out = d / "small.mcap"
    subprocess.run([sys.executable, "-m", "telemetry_tools", "ingest", str(toml), "-o", str(out),
                    "--quiet"], check=True)
    return out


def tt(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "telemetry_tools", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd)


def test_cli_replay_json_and_recording(small_log, tmp_path):
    rrd = tmp_path / "r.rrd"
    p = tt("replay", small_log, "--l", 3000, "--n", 2, "--json", "--quiet", "--rrd", rrd,
           "--map-every", 200)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    for key in ("log", "l", "n", "alpha", "lag", "train_frames", "eval_frames", "controllers"):
        assert key in out
    assert out["train_frames"] == [0, 3003]
    assert out["eval_frames"] == [3003, 4000]
    for c in ("eof", "no_prediction", "integrator"):
        assert {"median_rms_nm", "mean_rms_nm", "p90_rms_nm"} <= set(out["controllers"][c])
    # the recording holds every controller's RMS series, one value per evaluation frame
    from rerun.chunk import RrdReader

    chunks = RrdReader(rrd).stream().to_chunks()
    rows = {}
    for c in chunks:
        if c.entity_path.startswith("/rms/") and not c.is_static:
            rows[c.entity_path] = rows.get(c.entity_path, 0) + c.num_rows
    assert rows == {"/rms/eof": 997, "/rms/no_prediction": 997, "/rms/integrator": 997}
    paths = {c.entity_path for c in chunks}
    assert {"/maps/input/image", "/maps/residual/eof/values", "/params"} <= paths
    # the file is not overwritten without --force
    before = rrd.read_bytes()
    p = tt("replay", small_log, "--l", 3000, "--n", 2, "--quiet", "--rrd", rrd)
    assert p.returncode == 1 and "--force" in p.stderr and p.stderr.count("\n") == 1
    assert rrd.read_bytes() == before


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--l", 5000, "--n", 5], "largest l that fits"),
        (["--l", 100, "--n", 0], "n must be at least 1"),
        (["--l", 100, "--lag", 0], "lag must be at least 1"),
        (["--l", 100, "--alpha", "-1"], "alpha"),
        (["--l", 100, "--channel", "/nope"], "/nope"),
    ],
)
def test_cli_replay_bad_input(small_log, tmp_path, args, needle):
    p = tt("replay", small_log, *args, "--quiet", "--rrd", tmp_path / "x.rrd")
    assert p.returncode == 1, p.stderr
    assert needle in p.stderr
    assert p.stderr.strip().count("\n") == 0, p.stderr
    assert "Traceback" not in p.stderr
    assert not (tmp_path / "x.rrd").exists()


def test_cli_replay_empty_log(tmp_path):
    from telemetry_tools.log.writer import write_log

    path = tmp_path / "empty.mcap"
    with write_log(path) as w:
        w.add_image_channel("/wfs/phase", 4, 4)
    p = tt("replay", path, "--l", 10, "--n", 1, "--quiet", "--rrd", "")
    assert p.returncode == 1 and "no frames" in p.stderr, p.stderr


def test_dm_vector_log_recording_shows_mirror_surfaces(tmp_path):
    """A log of DM vectors (POL commands) with influence functions: scored in nm on the pupil,
    and the maps in the recording are the mirror surfaces (commands through the influence
    functions)."""
    from dm_logs import write_dm_vector_log
    from rerun.chunk import RrdReader

    path, cmds, IF, pupil = write_dm_vector_log(tmp_path / "dm.mcap")
    ny = pupil.shape[0]
    rrd = tmp_path / "dm.rrd"
    p = tt("replay", path, "--l", 1000, "--n", 2, "--alpha", "1e-9rel", "--json", "--quiet",
           "--rrd", rrd, "--map-every", 100)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    eof, hold = (out["controllers"][k]["median_rms_nm"] for k in ("eof", "no_prediction"))
    assert eof < 0.1 * hold
    # hold residual in nm on the pupil, through the influence functions, piston removed
    from telemetry_tools.optics.dm import DMMetric

    t0 = out["eval_frames"][0]
    ref = DMMetric(IF, pupil).rms_nm(cmds[t0:] - cmds[t0 - 2:-2])
    assert hold == pytest.approx(float(np.median(ref)), rel=1e-5)
    buffers = []
    for c in RrdReader(rrd).stream().to_chunks():
        if c.entity_path == "/maps/input/values":
            rb = c.to_record_batch()
            fmt = rb.column("DepthImage:format").to_pylist()[0][0]
            assert (fmt["height"], fmt["width"]) == (ny, ny)
            buffers += [row[0] for row in rb.column("DepthImage:buffer").to_pylist()]
    assert len(buffers) == 5
    first = np.frombuffer(bytes(buffers[0]), "<f4").reshape(ny, ny)
    want = np.tensordot(cmds[out["eval_frames"][0]], IF, axes=1)
    np.testing.assert_allclose(first[pupil], want[pupil], rtol=1e-4, atol=1e-3)
    assert np.all(np.isnan(first[~pupil]))  # off the pupil is no data, not a zero residual


def test_gain_scan_on_dm_vectors_scores_in_nm_and_modal_needs_dm_vectors(tmp_path):
    """The gain scan picks its gain by the same nm metric the table reports: its best median
    is the integrator's median at that gain. --space modal on a phase log is an error."""
    from dm_logs import write_dm_vector_log

    from telemetry_tools.log.reader import LogReader
    from telemetry_tools.playback.telemetry import load

    path, *_ = write_dm_vector_log(tmp_path / "dm.mcap")
    with LogReader(path) as reader:
        tel = load(reader)
    res = replay(tel, l=1000, n=1, alpha="1e-9rel", gain_scan=True)
    best = [w for w in res.warnings if w.startswith("integrator gain scan")]
    assert best, res.warnings
    scanned = float(best[0].split("(")[1].split(" nm")[0])
    assert scanned == pytest.approx(res.controllers["integrator"].summary["median_rms_nm"],
                                    abs=0.006)
    p = tt("replay", path, "--l", 1000, "--n", 1, "--space", "modal", "--channel",
           "/pol/commands", "--rrd", "", "--quiet", "--json")
    assert p.returncode == 0, p.stderr
    d = tmp_path / "phase"
    d.mkdir()
    frames = np.random.default_rng(0).standard_normal((1200, 6, 6)).astype(np.float32)
    np.save(d / "x.npy", frames)
    assert tt("ingest", d / "x.npy", "-o", d / "x.mcap", "--rate", 1000, "--quiet").returncode == 0
    p = tt("replay", d / "x.mcap", "--l", 1000, "--n", 1, "--space", "modal", "--rrd", "",
           "--quiet")
    assert p.returncode == 1 and "--space modal needs DM vectors" in p.stderr, p.stderr
