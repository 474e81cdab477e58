"""Issue 8, numbers that must be right on real-shaped inputs: the pupil of DM vectors without a
pupil mask, the integrator across dropped frames, an unstable bench loop, a piston offset,
all-zero frames and --mask on vectors. Real AOT files (aotpy), real MCAP logs, the real CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from telemetry_tools.cli import main
from telemetry_tools.control.baselines import Integrator, gain_scan, settle_frames
from telemetry_tools.log.reader import LogReader
from telemetry_tools.log.writer import write_log
from telemetry_tools.optics.pupil import circular_mask
from telemetry_tools.playback.engine import replay
from telemetry_tools.playback.split import contiguous_runs
from telemetry_tools.playback.telemetry import load


def hand_rms(rows: np.ndarray) -> np.ndarray:
    """RMS over the columns, piston removed, float64 (the score, written out)."""
    r = np.asarray(rows, dtype=np.float64)
    r = r - r.mean(axis=1, keepdims=True)
    return np.sqrt((r * r).mean(axis=1))


def one_line_error(code: int, err: str, cmd: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 1, err
    assert len(lines) == 1 and lines[0].startswith(f"tt {cmd}: error: "), err
    assert "Traceback" not in err
    return lines[0]


def drifting_commands(T: int, a: int, seed: int) -> np.ndarray:
    """Slow sinusoids (predictable) plus a little noise, one per actuator, nm."""
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None]
    c = 50 * np.sin(2 * np.pi * (t / rng.uniform(150, 400, size=a) + rng.uniform(size=a)))
    return (c + rng.standard_normal((T, a))).astype(np.float32)


# ------------------------------------------------------------- 1. pupil of DM vectors (AOT)


def zonal_aot(path, pupil_mask=None, T: int = 1000, seed: int = 2):
    """An aotpy AOT file of a 448-actuator DM whose influence functions are zonal on a 24 × 24
    grid (each actuator moves its own pixel), with or without a telescope pupil mask."""
    aotpy = pytest.importorskip("aotpy")
    from test_aot import make_system

    act = circular_mask(24)
    a = int(act.sum())
    ifs = np.zeros((a, 24, 24), dtype=np.float32)
    yy, xx = np.nonzero(act)
    ifs[np.arange(a), yy, xx] = 1.0
    cmds = drifting_commands(T, a, seed)
    slopes = np.random.default_rng(seed + 1).standard_normal((T, 2, 12)).astype(np.float32)
    system = make_system(slopes, cmds, delay=2.0, ifs=ifs)
    if pupil_mask is not None:
        system.main_telescope.pupil_mask = aotpy.Image("PUPIL", pupil_mask.astype(np.int16))
    system.write_to_file(path)
    return cmds, act


def _replay_dm(log, **kw):
    with LogReader(log) as reader:
        tel = load(reader, "/dm/commands")
    return tel, replay(tel, l=700, n=2, alpha=1.0, lag=2, **kw)


def _hand_medians(cmds: np.ndarray, pupil_cols: np.ndarray, res) -> dict[str, float]:
    """Hold and integrator medians over the given actuators' pixels (zonal: surface = command)."""
    ea, eb = res.split.eval_t
    X = cmds.astype(np.float64)
    hold = X[ea + 2:eb + 2] - X[ea:eb]
    integ = Integrator(gain=0.2, lag=2).residuals(cmds, ea, eb)
    return {"no_prediction": float(np.median(hand_rms(hold[:, pupil_cols]))),
            "integrator": float(np.median(hand_rms(integ[:, pupil_cols])))}


def test_aot_without_pupil_mask_is_scored_on_the_influence_support(tmp_path, capsys):
    fits, log = tmp_path / "zonal.fits", tmp_path / "zonal.mcap"
    cmds, act = zonal_aot(fits)
    assert main(["ingest", str(fits), "-o", str(log), "-q"]) == 0
    with LogReader(log) as reader:
        assert "pupil_mask.npy" not in reader.attachment_names
    tel, res = _replay_dm(log)
    assert tel.pupil["points"] == 448 and tel.pupil["grid_points"] == 576
    assert "support of the influence functions" in tel.pupil["source"]
    hand = _hand_medians(cmds, np.ones(448, bool), res)
    for name, want in hand.items():
        got = res.controllers[name].summary["median_rms_nm"]
        # over the whole 576-point grid the medians came out ≈ sqrt(448/576) = 0.88× these
        assert got == pytest.approx(want, rel=1e-6), name
    # EOF through the same metric: the residual of a direct prediction, scored by hand
    from telemetry_tools.control.eof import EOF

    a, b = res.split.train_frames
    ea, eb = res.split.eval_t
    model = EOF(n=2, alpha=1.0, lag=2).fit(tel.X[a:b])
    pred = model.predict(tel.X[ea - 1:eb + 2])[:eb - ea]
    want = float(np.median(hand_rms(tel.X[ea + 2:eb + 2] - pred)))
    assert res.controllers["eof"].summary["median_rms_nm"] == pytest.approx(want, rel=1e-5)

    # the choice is reported in the table, the JSON and tt info
    args = ["replay", str(log), "--channel", "/dm/commands", "--l", "700", "--n", "2", "-q",
            "--rrd", ""]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "pupil: 448 of 576 points, support of the influence functions" in out
    assert main([*args, "--json"]) == 0
    js = json.loads(capsys.readouterr().out)
    assert js["pupil"]["points"] == 448 and "support" in js["pupil"]["source"]
    assert main(["info", str(log), "--json", "-q"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["pupil"]["points"] == 448 and info["pupil"]["grid_points"] == 576
    assert main(["info", str(log), "-q"]) == 0
    assert "pupil: 448 of 576 points, support" in capsys.readouterr().out


def test_aot_with_a_pupil_mask_is_scored_on_that_mask(tmp_path, capsys):
    fits, log = tmp_path / "masked.fits", tmp_path / "masked.mcap"
    pupil = circular_mask(24, obstruction=0.3)     # a central hole: fewer points than reached
    cmds, act = zonal_aot(fits, pupil_mask=pupil)
    assert main(["ingest", str(fits), "-o", str(log), "-q"]) == 0
    tel, res = _replay_dm(log)
    assert tel.pupil == {"source": "pupil_mask.npy", "points": int(pupil.sum()),
                         "grid_points": 576}
    cols = pupil[act]               # the actuators whose pixel is inside the mask
    assert 0 < cols.sum() < 448
    hand = _hand_medians(cmds, cols, res)
    for name, want in hand.items():
        assert res.controllers[name].summary["median_rms_nm"] == pytest.approx(want, rel=1e-6)
    capsys.readouterr()
    assert main(["info", str(log), "--json", "-q"]) == 0
    assert json.loads(capsys.readouterr().out)["pupil"]["source"] == "pupil_mask.npy"


# ------------------------------------------------------ 2. integrator across dropped frames


def smooth_field(T: int, m: int = 36, seed: int = 4, speed: float = 0.5) -> np.ndarray:
    """A smooth translating random field (frozen flow on a line of m points), nm."""
    rng = np.random.default_rng(seed)
    L = m + int(speed * T) + 8
    k = np.fft.rfftfreq(4 * L)
    spec = np.zeros(k.size)
    spec[1:] = k[1:] ** (-11 / 6)
    line = np.fft.irfft(spec * (rng.standard_normal(k.size) + 1j * rng.standard_normal(k.size)))
    line = 40 * line[:L] / line[:L].std()
    pos = np.arange(m)[None, :] + np.arange(T)[:, None] * speed
    i = np.floor(pos).astype(int)
    f = pos - i
    return (line[i] * (1 - f) + line[i + 1] * f).astype(np.float32)


def gapped_vector_log(path, X: np.ndarray, keep: np.ndarray):
    fr = np.flatnonzero(keep).astype(np.int64)
    with write_log(path) as w:
        w.add_metadata("telemetry_tools", {"rate_hz": "1000", "units": "nm", "lag_frames": "2"})
        w.add_vector_channel("/pol/commands", X.shape[1], units="nm")
        w.write("/pol/commands", fr, fr * 10**6, X[fr])
    return fr


def test_integrator_restarts_at_each_gap_and_is_scored_once_settled(tmp_path):
    T = 4000
    X = smooth_field(T)
    keep = np.ones(T, bool)
    for g in range(1700, T - 100, 150):          # a 7-frame drop every 150 frames of evaluation
        keep[g:g + 7] = False
    log = tmp_path / "gaps.mcap"
    fr = gapped_vector_log(log, X, keep)
    with LogReader(log) as reader:
        tel = load(reader)
    res = replay(tel, l=1500, n=2, alpha=1.0, lag=2)
    settle = settle_frames(0.2, 0.0, 2)
    assert settle == 24         # lag 2 + 22 frames for the transient to fall to 0.1 % (ρ = 0.724)

    # by hand: the integrator on each gap-free stretch alone (closed with a flat mirror at its
    # first frame), scored from `settle` frames after that, on the evaluation target frames
    ea, eb = res.split.eval_t
    lo, hi = fr[ea + 2], fr[eb + 1]              # first and last evaluated target frame
    scores = []
    for a, b in contiguous_runs(fr):
        seg = tel.X[a:b]
        r = Integrator(gain=0.2, lag=2).residuals(seg, 0, len(seg) - 2)  # targets a+2 … b-1
        tf = fr[a + 2:b]
        ok = (np.arange(2, b - a) >= settle) & (tf >= lo) & (tf <= hi)
        scores.append(hand_rms(r[ok]))
    hand = np.concatenate(scores)
    got = res.controllers["integrator"]
    assert got.summary["frames"] == hand.size
    assert got.summary["median_rms_nm"] == pytest.approx(float(np.median(hand)), rel=1e-9)
    assert any("restarted at each" in w for w in res.warnings)

    # Running straight through the gaps (the old behaviour) inflates the residual after each gap
    straight = Integrator(gain=0.2, lag=2).residuals(tel.X, ea, eb)
    gap_after = np.flatnonzero(np.diff(fr[ea + 2:eb + 2]) != 1) + 1
    first_after = hand_rms(straight[gap_after])
    assert np.median(first_after) > 1.5 * got.summary["median_rms_nm"]   # ≈ 2.2× here

    # the gain scan applies the same rule: one gain scores exactly like the replay
    scan = gain_scan(tel.X, ea, eb, gains=np.array([0.2, 1.0]), lag=2, frames=tel.frames)
    assert scan.median_rms_nm[0] == pytest.approx(got.summary["median_rms_nm"], rel=1e-9)
    assert scan.median_rms_nm[1] == np.inf       # gain 1, lag 2: marginal, never settles


def test_settle_rule_follows_the_loop_poles():
    # gain 0.2, lag 2: roots of z² − z + 0.2 are 0.724 and 0.276; 0.724^22 < 1e-3 < 0.724^21
    assert settle_frames(0.2, 0.0, 2) == 2 + 22
    assert settle_frames(0.5, 0.0, 1) == 1 + 10       # pole 0.5: 0.5^10 < 1e-3
    assert settle_frames(0.0, 0.0, 2) == 0            # no correction, nothing to settle
    assert settle_frames(1.0, 0.0, 2) is None         # e^{±iπ/3}: never settles
    # a step input: after `settle` frames the residual is below 0.1 % of the step
    X = np.ones((200, 1), np.float32)
    e = Integrator(gain=0.2, lag=2).residuals(X, 0, 198)[:, 0]   # targets 2 … 199
    s = settle_frames(0.2, 0.0, 2)
    assert np.all(np.abs(e[s - 2:]) < 1e-3) and np.abs(e[s - 2 - 8]) > 1e-3


# --------------------------------------------------------------- 3. piston offset and EOF


def map_log(path, maps: np.ndarray):
    T, ny, nx = maps.shape
    with write_log(path) as w:
        w.add_metadata("telemetry_tools", {"rate_hz": "1000", "units": "nm", "lag_frames": "2"})
        w.add_array_attachment("pupil_mask.npy", np.ones((ny, nx), bool))
        w.add_image_channel("/wfs/phase", ny, nx, units="nm")
        fr = np.arange(T, dtype=np.int64)
        w.write("/wfs/phase", fr, fr * 10**6, maps)


def test_constant_piston_offset_leaves_the_eof_score_unchanged(tmp_path):
    from test_replay import frozen_field

    X = frozen_field(3000, side=6, seed=1)
    X = 100 * (X - X.mean()) / X.std()                             # 100 nm RMS
    X = (X + np.random.default_rng(1).normal(0, 2.0, X.shape)).astype(np.float32)  # + noise
    X = X.reshape(3000, 6, 6)
    map_log(tmp_path / "a.mcap", X)
    map_log(tmp_path / "b.mcap", X + np.float32(300.0))          # piston: +300 nm everywhere
    med = []
    for name in ("a.mcap", "b.mcap"):
        with LogReader(tmp_path / name) as reader:
            tel = load(reader)
        r = replay(tel, l=2000, n=3, alpha=1.0, lag=2)
        med.append({k: c.summary["median_rms_nm"] for k, c in r.controllers.items()})
    # piston is removed from the data before fitting, as from the score: only float32 rounding
    # of the offset frames remains (before: EOF moved by ≈ 8 % here)
    for k in med[0]:
        assert med[1][k] == pytest.approx(med[0][k], rel=1e-4), k


# ------------------------------------------------------- 4. all-zero frames, --mask on vectors


def test_replay_on_all_zero_frames_is_one_line(tmp_path, capsys):
    map_log(tmp_path / "zero.mcap", np.zeros((400, 6, 6), np.float32))
    code = main(["replay", str(tmp_path / "zero.mcap"), "--l", "200", "--n", "2", "-q",
                 "--rrd", ""])
    msg = one_line_error(code, capsys.readouterr().err, "replay")
    assert "zero" in msg and "no wavefront to correct" in msg


def test_mask_on_vector_data_is_an_error(tmp_path, capsys):
    np.save(tmp_path / "v.npy", np.ones((50, 20), np.float32))
    np.save(tmp_path / "m.npy", np.ones((4, 5), bool))
    out = tmp_path / "v.mcap"
    code = main(["ingest", str(tmp_path / "v.npy"), "-o", str(out), "--rate", "1000",
                 "--mask", str(tmp_path / "m.npy"), "-q"])
    msg = one_line_error(code, capsys.readouterr().err, "ingest")
    assert "--mask applies to pupil maps" in msg
    assert not out.exists()


# ----------------------------------------------------------- 5. an unstable bench loop


def test_unstable_bench_loop_is_refused_at_ingest_naming_the_first_bad_frame(tmp_path, capsys):
    from telemetry_tools.scenarios.bench import load_bench_scenario
    from telemetry_tools.sim.bench import Bench

    text = ('type = "bench"\nname = "unstable"\nseed = 5\nframes = 600\n'
            '[[atmosphere.layers]]\nspeed = 10.0\n[control]\ngain = 5.0\n')
    toml = tmp_path / "g5.toml"
    toml.write_text(text)
    # the first frame whose recorded (float32) slopes or commands are not finite
    b = Bench(load_bench_scenario(toml))
    with np.errstate(over="ignore", invalid="ignore"):
        blk = b.step(600)
        bad = ~(np.isfinite(blk.slopes.astype(np.float32)).all(1)
                & np.isfinite(blk.commands.astype(np.float32)).all(1))
    first = int(blk.frames[np.argmax(bad)])
    assert bad.any() and first > 0
    out = tmp_path / "g5.mcap"
    code = main(["ingest", str(toml), "-o", str(out), "-q"])
    msg = one_line_error(code, capsys.readouterr().err, "ingest")
    assert f"from frame {first} on" in msg and "gain 5" in msg
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g5.toml"]   # nothing written
