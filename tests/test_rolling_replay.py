"""Rolling retraining in replay (issue 11, item 4): ``tt replay --retrain-every K [--blend b]
[--window l]`` puts a rolling EOF next to the static filter in the table, JSON and recording."""

from __future__ import annotations

import json

import numpy as np
import pytest

import telemetry_tools as tt
from telemetry_tools.cli import main
from telemetry_tools.errors import TTError

TURN_S = 5.0     # the wind turns by 90° at 5 s (frame 5000)
L, N = 3000, 2

TURN = f"""
name = "turn-test"  # 90° wind-direction step mid-run, small and fast (D/r0 = 10, 0.1 px/frame)
type = "simulate"
diameter = 1.0
n_pix = 10
rate = 1000.0
frames = 9000
lag = 2
seed = 5
remove_modes = ["piston", "tip", "tilt"]

[[layers]]
r0 = 0.10
speed = 10.0
direction_schedule = [[0.0, 0.0], [{TURN_S}, 0.0], [{TURN_S}, 90.0], [9.0, 90.0]]
"""


@pytest.fixture(scope="module")
def turn_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("turn")
    (d / "turn.toml").write_text(TURN)
    tt.ingest(d / "turn.toml", d / "turn.mcap")
    return d / "turn.mcap"


def test_rolling_beats_static_after_a_90_degree_wind_turn(turn_log):
    K = 500
    res = tt.replay(turn_log, l=L, n=N, retrain_every=K, focal=False, closed_loop="off")
    fr = res.target_frames
    static, roll = res.controllers["eof"].rms_nm, res.controllers["rolling_eof"].rms_nm
    hold = res.controllers["no_prediction"].rms_nm
    turn = int(TURN_S * 1000)
    before = fr < turn
    after = fr >= turn + L + K  # every window of the rolling filter lies after the turn
    assert before.sum() > 1000 and after.sum() > 400
    # before the turn both filters know the wind: the same to 10 %
    assert np.median(roll[before]) == pytest.approx(np.median(static[before]), rel=0.1)
    # after it the static filter predicts the old wind; the rolling one has re-learned
    assert np.median(roll[after]) < 0.3 * np.median(static[after])
    assert np.median(roll[after]) < 0.5 * np.median(hold[after])
    c = res.controllers["rolling_eof"]
    assert c.extra == {"every": K, "blend": 0.0, "window": L,
                       "retrains": -(-res.split.eval // K)}
    assert res.params["rolling"] == c.extra
    # blending slows the re-learning: after the turn it sits between fresh and static
    slow = tt.replay(turn_log, l=L, n=N, retrain_every=K, blend=0.8, focal=False,
                     closed_loop="off", baselines=())
    mid = np.median(slow.controllers["rolling_eof"].rms_nm[after])
    assert np.median(roll[after]) < mid < np.median(static[after])


def test_rolling_equals_static_when_K_is_longer_than_the_evaluation(turn_log):
    base = tt.replay(turn_log, l=L, n=N, eval_frames=1500, focal=False, closed_loop="off",
                     baselines=())
    for kw in ({"retrain_every": 1501}, {"retrain_every": 10**6, "blend": 0.5, "window": L}):
        res = tt.replay(turn_log, l=L, n=N, eval_frames=1500, focal=False, closed_loop="off",
                        baselines=(), **kw)
        a, b = res.controllers["eof"].rms_nm, res.controllers["rolling_eof"].rms_nm
        np.testing.assert_array_equal(a, base.controllers["eof"].rms_nm)
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=0)
        assert res.controllers["rolling_eof"].extra["retrains"] == 1
    # a different window is a different filter
    other = tt.replay(turn_log, l=L, n=N, eval_frames=1500, retrain_every=1501, window=2000,
                      focal=False, closed_loop="off", baselines=())
    assert np.abs(other.controllers["rolling_eof"].rms_nm - a).max() > 1e-3 * a.max()


def test_cli_table_json_and_recording_have_the_rolling_row(turn_log, tmp_path, capsys):
    rrd = tmp_path / "r.rrd"
    assert main(["replay", str(turn_log), "--l", str(L), "--n", str(N), "--retrain-every",
                 "1000", "--blend", "0.25", "--window", "2500", "--eval", "2000", "-q",
                 "--rrd", str(rrd), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    c = out["controllers"]["rolling_eof"]
    assert c["label"] == "rolling EOF (n=2, l=2500, K=1000, b=0.25)"
    assert c["params"] == {"every": 1000, "blend": 0.25, "window": 2500, "retrains": 2}
    assert out["rolling"]["every"] == 1000 and "vs_eof" in out["ratios"]["rolling_eof"]
    assert set(out["scores"]) >= {"eof", "rolling_eof"}
    from rerun.chunk import RrdReader

    rows = {}
    for ch in RrdReader(rrd).stream().to_chunks():
        if ch.entity_path == "/rms/rolling_eof" and not ch.is_static:
            rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.num_rows
    assert rows == {"/rms/rolling_eof": 2000}
    assert main(["replay", str(turn_log), "--l", str(L), "--n", str(N), "--retrain-every",
                 "1000", "--eval", "2000", "-q", "--rrd", "", "--no-focal"]) == 0
    table = capsys.readouterr().out
    assert "rolling EOF (n=2, l=3000, K=1000)" in table


@pytest.mark.parametrize(("args", "needle"), [
    (["--blend", "0.5"], "give --retrain-every too"),
    (["--retrain-every", "500", "--blend", "1.5"], "blend must be in [0, 1]"),
    (["--retrain-every", "0"], "--retrain-every must be a whole number of frames ≥ 1"),
    (["--retrain-every", "500", "--window", "4000"], "use --window ≤ 3000"),
])
def test_bad_rolling_options_are_one_line(turn_log, capsys, args, needle):
    assert main(["replay", str(turn_log), "--l", str(L), "--n", str(N), "-q", "--rrd", "",
                 "--no-focal", *args]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err


def test_rolling_on_an_array_refuses_gaps():
    rng = np.random.default_rng(0)
    X = rng.standard_normal((3000, 20)).cumsum(axis=0)
    fr = np.arange(3000)
    fr[2500:] += 10  # a gap of 10 dropped frames inside the rolling window's span
    tel = tt.Telemetry.from_array(X, rate=1000.0, frame_numbers=fr)
    with pytest.raises(TTError, match="gap-free"):
        tt.replay(tel, l=2000, n=1, start=200, retrain_every=100, focal=False,
                  baselines=("no_prediction",))


def test_grid_and_anneal_search_every_and_blend(turn_log, tmp_path, capsys):
    """``retrain_every`` / ``blend`` are grid axes: every cell a rolling EOF scored as replay's
    rolling row; K beyond the evaluation or b = 1 is the static cell."""
    E = 9000 - (N - 1) - L - 2  # what the largest l leaves: the turn is in the middle
    g = tt.grid(turn_log, l=[2000, L], n=[N], retrain_every=[1000, E], blend="0:1:2")
    # rolling cells are scored in float64: compare with the static grid in float64
    static = tt.grid(turn_log, l=[2000, L], n=[N], precision="float64")
    assert int(g.frame["eval"].iloc[0]) == E
    f = g.frame
    assert list(f.columns[:5]) == ["l", "n", "alpha", "every", "blend"]
    assert len(f) == 8 and g.params["scorer"] == "rolling_eof"
    for _, row in f.iterrows():
        ref = static.frame[static.frame["l"] == row["l"]].iloc[0]
        if row["every"] >= E or row["blend"] == 1.0:
            assert row["median_nm"] == pytest.approx(ref["median_nm"], rel=1e-7)
        assert row["hold_nm"] == ref["hold_nm"]
    # a cell equals tt replay's rolling row with the grid's split
    res = tt.replay(turn_log, l=L, n=N, start=N - 1, eval_frames=E, retrain_every=1000,
                    focal=False, closed_loop="off", baselines=())
    cell = f[(f["l"] == L) & (f["every"] == 1000) & (f["blend"] == 0.0)].iloc[0]
    assert cell["median_nm"] == pytest.approx(
        res.controllers["rolling_eof"].summary["median_rms_nm"], rel=1e-9)
    # the wind turns: the fresh rolling filter is the optimum, far below the static one
    o = g.optimum
    assert (o["every"], o["blend"]) == (1000, 0.0)
    assert o["median_nm"] < 0.5 * static.optimum["median_nm"]
    assert g.median_table().shape == (2, 1)
    # annealing walks the same 5-axis space: a lookup of the grid, or cells built on the log
    a = tt.anneal(g, steps=20, seed=1)
    assert a.summary()["optimum"]["median_nm"] == pytest.approx(o["median_nm"])
    b = tt.anneal(turn_log, l=[2000, L], n=[N], retrain_every=[1000, E], blend="0:1:2",
                  steps=4, seed=0)
    best = b.summary()["best"]
    row = f[(f["l"] == best["l"]) & (f["every"] == best["every"])
            & (f["blend"] == best["blend"])].iloc[0]
    assert best["median_nm"] == pytest.approx(row["median_nm"], rel=1e-12)
    assert {"every", "blend"} <= set(b.runs[0].frame().columns)
    # the CLI: the table names K and b, the CSV has the columns, and a heat map is drawn
    out = tmp_path / "rg"
    assert main(["grid", str(turn_log), "--l", f"2000,{L}", "--n", str(N), "--retrain-every",
                 f"1000,{E}", "--blend", "0:1:2", "-o", str(out), "-q"]) == 0
    text = capsys.readouterr().out
    assert "optimum: l = 3000, n = 2" in text and "K = 1000, b = 0:" in text
    assert "every,blend" in (tmp_path / "rg.csv").read_text().splitlines()[1]
    assert (tmp_path / "rg.png").stat().st_size > 0 and (tmp_path / "rg.rrd").exists()


@pytest.mark.parametrize(("args", "needle"), [
    (["--blend", "0,0.5"], "give --retrain-every too"),
    (["--retrain-every", "500", "--blend", "0,1.5"], "blend goes above 1"),
    (["--retrain-every", "500", "--metric", "contrast"], "scores the RMS only"),
])
def test_bad_rolling_axes_are_one_line(turn_log, tmp_path, capsys, args, needle):
    assert main(["grid", str(turn_log), "--l", "2000", "--n", "1", "-q", "-o",
                 str(tmp_path / "g"), *args]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not list(tmp_path.iterdir())
