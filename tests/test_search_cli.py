"""``tt grid`` and ``tt anneal`` on a real MCAP log: outputs, equality with ``tt replay``, errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from telemetry_tools.cli import main

T = 2600
SIDE = 8


def frozen_flow(T: int, side: int, speed: float = 0.37, seed: int = 0) -> np.ndarray:
    """(T, side, side) OPD (nm): a smooth random screen translated ``speed`` px per frame."""
    rng = np.random.default_rng(seed)
    L = side + int(np.ceil(speed * T)) + 4
    k = np.fft.rfftfreq(4 * L)
    amp = np.zeros(len(k))
    amp[1:] = k[1:] ** (-11 / 6)
    rows = []
    for _ in range(side):
        c = amp * (rng.standard_normal(len(k)) + 1j * rng.standard_normal(len(k)))
        rows.append(np.fft.irfft(c)[:L])
    screen = np.array(rows) * 40.0
    x = np.arange(side)
    out = np.empty((T, side, side), dtype=np.float32)
    for t in range(T):
        pos = x + speed * t
        i = np.floor(pos).astype(int)
        f = pos - i
        out[t] = screen[:, i] * (1 - f) + screen[:, i + 1] * f
    return out


@pytest.fixture(scope="module")
def log_path(tmp_path_factory):
    from telemetry_tools.log.writer import write_log

    d = tmp_path_factory.mktemp("search")
    path = d / "ff.mcap"
    maps = frozen_flow(T, SIDE)
    yy, xx = np.mgrid[:SIDE, :SIDE] + 0.5 - SIDE / 2
    mask = np.hypot(yy, xx) <= SIDE / 2
    maps[:, ~mask] = 0.0
    frames = np.arange(T, dtype=np.int64)
    with write_log(path) as w:
        w.add_metadata("telemetry_tools", {"schema_version": "1", "rate_hz": "1000",
                                           "units": "nm", "lag_frames": "2",
                                           "n_pix": str(SIDE), "source": "test"})
        w.add_array_attachment("pupil_mask.npy", mask)
        w.add_image_channel("/wfs/phase", SIDE, SIDE)
        w.write("/wfs/phase", frames, frames * 1_000_000, maps)
    return path


def run_tt(capsys, *args):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def test_grid_cells_equal_replay_and_outputs(log_path, tmp_path, capsys):
    prefix = tmp_path / "g"
    code, out, err = run_tt(capsys, "grid", log_path, "--l", "600:1800:3", "--n", "1:3",
                            "-o", prefix, "--json", "--quiet")
    assert code == 0, err
    res = json.loads(out)
    cells = res["cells"]
    assert len(cells) == 9
    start = 2  # n_max - 1
    ev = T - start - 1800 - 2
    assert {c["start"] for c in cells} == {start} and {c["eval"] for c in cells} == {ev}
    alpha = cells[0]["alpha"]
    assert alpha == pytest.approx((500 / (2 * np.pi)) ** 2)  # replay's default, 1 rad²
    # every cell equals tt replay with the same (l, n, alpha, lag, eval, start)
    for c in cells:
        if (c["l"], c["n"]) not in ((600, 1), (1200, 3), (1800, 2), (1800, 3)):
            continue
        # (replay's default alpha is the grid's: 1 rad² at 500 nm)
        code, rout, rerr = run_tt(capsys, "replay", log_path, "--l", c["l"], "--n", c["n"],
                                  "--start", start, "--eval", ev, "--rrd", "", "--json",
                                  "--quiet")
        assert code == 0, rerr
        r = json.loads(rout)["controllers"]["eof"]
        for key in ("median", "mean", "p90"):
            assert c[f"{key}_nm"] == pytest.approx(r[f"{key}_rms_nm"], rel=1e-6)
    opt = res["optimum"]
    best = min(cells, key=lambda c: c["median_nm"])
    assert (opt["l"], opt["n"]) == (best["l"], best["n"])
    # frozen flow with no noise: more training and more history help
    assert opt["l"] == 1800
    # outputs: tables read back equal, PNG, recording verified
    from telemetry_tools.sinks.tables import read_table

    for suffix in (".csv", ".parquet"):
        df, meta = read_table(f"{prefix}{suffix}")
        assert len(df) == 9
        np.testing.assert_array_equal(df["median_nm"].to_numpy(),
                                      [c["median_nm"] for c in cells])
        assert meta["lag"] == 2 and meta["start"] == start and meta["log"] == str(log_path)
    assert (tmp_path / "g.png").stat().st_size > 10_000
    env = dict(os.environ, RERUN_ANALYTICS="off")
    p = subprocess.run(["rerun", "rrd", "verify", str(tmp_path / "g.rrd")],
                       capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr
    # the same outputs again need --force
    code, out, err = run_tt(capsys, "grid", log_path, "--l", "600:1800:3", "--n", "1:3",
                            "-o", prefix, "--quiet")
    assert code == 1 and "--force" in err and err.count("\n") == 1
    code, out, err = run_tt(capsys, "grid", log_path, "--l", "600:1800:3", "--n", "1:3",
                            "-o", prefix, "--quiet", "--force", "--rrd", "", "--png", "")
    assert code == 0, err
    assert "optimum: l = 1800" in out
    # anneal over the table just written: lookups, convergence table
    code, out, err = run_tt(capsys, "anneal", "--grid", f"{prefix}.csv", "--runs", 30,
                            "--steps", 40, "--temp", 119, "--step-size", 1, "--seed", 3,
                            "-o", tmp_path / "a", "--json", "--quiet")
    assert code == 0, err
    a = json.loads(out)
    assert a["optimum"]["known"] and (a["optimum"]["l"], a["optimum"]["n"]) == (opt["l"],
                                                                              opt["n"])
    conv = {r["step"]: r for r in a["convergence"]}
    assert sorted(conv) == [1, 2, 5, 10, 20]
    assert conv[20]["exact"] >= conv[1]["exact"]
    assert len(a["runs"]) == 30 and [r["seed"] for r in a["runs"]][:2] == [3, 4]
    for name in ("a_walk.csv", "a_walk.parquet", "a_walk.png", "a_best.png",
                 "a_convergence.csv", "a_convergence.png", "a.rrd"):
        assert (tmp_path / name).exists(), name


def test_anneal_on_the_log_builds_each_cell_once(log_path, tmp_path, capsys):
    code, out, err = run_tt(capsys, "anneal", log_path, "--l", "600:1800:3", "--n", "1:3",
                            "--steps", 15, "--temp", 119, "--step-size", 2, "--seed", 0,
                            "-o", tmp_path / "w", "--json", "--quiet")
    assert code == 0, err
    a = json.loads(out)
    walk = a["walk"]
    assert len(walk) == 16
    distinct = {(w["l"], w["n"]) for w in walk}
    assert a["builds"] == len(distinct) <= 9
    assert sum(w["new_build"] for w in walk) == len(distinct)
    assert a["params"]["precision"] == "float32"  # tt anneal's default
    # the scores of the walk are the grid's: in float64 the cell-by-cell path and the grid's
    # streaming path agree to 1e-6 (in float32 their rounding differs: each is within 1e-4 of
    # float64, tests/test_precision.py)
    code, gout, err = run_tt(capsys, "grid", log_path, "--l", "600:1800:3", "--n", "1:3",
                             "-o", tmp_path / "g2", "--json", "--quiet", "--rrd", "",
                             "--png", "", "--precision", "float64")
    grid = {(c["l"], c["n"]): c["median_nm"] for c in json.loads(gout)["cells"]}
    for w in walk:
        assert w["median_nm"] == pytest.approx(grid[(w["l"], w["n"])], rel=1e-4)
    code, out, err = run_tt(capsys, "anneal", log_path, "--l", "600:1800:3", "--n", "1:3",
                            "--steps", 15, "--temp", 119, "--step-size", 2, "--seed", 0,
                            "-o", tmp_path / "w64", "--json", "--quiet",
                            "--precision", "float64")
    a = json.loads(out)
    for w in a["walk"]:
        assert w["median_nm"] == pytest.approx(grid[(w["l"], w["n"])], rel=1e-6)
    assert a["best"]["median_nm"] == min(grid[(w["l"], w["n"])] for w in a["walk"])


@pytest.mark.parametrize("args, needle", [
    (["grid", "{log}", "--l", "", "--n", "1:3"], "--l is empty"),
    (["grid", "{log}", "--l", "1800:600:3", "--n", "1:3"], "reversed"),
    (["grid", "{log}", "--l", "600", "--n", "3:1"], "reversed"),
    (["grid", "{log}", "--l", "600:3000:3", "--n", "1:3"], "largest l that fits is 2595"),
    (["grid", "{log}", "--l", "600:2000:3", "--n", "1:3", "--eval", "1000"],
     "largest l that fits is 1596"),
    (["grid", "{log}", "--l", "600", "--n", "1:3", "--alpha", "1e-3rel"], "absolute alpha"),
    (["grid", "{missing}", "--l", "600", "--n", "1:3"], "does not exist"),
    (["anneal", "{log}", "--l", "600:3000:3", "--n", "1:3"], "largest l that fits is 2595"),
    (["anneal", "{log}", "--l", "600", "--n", "3:1"], "reversed"),
    (["anneal", "{log}", "--l", "", "--n", "1:3"], "--l is empty"),
    (["anneal", "{log}", "--steps", "0"], "--steps"),
    (["anneal", "{log}", "--steps", "-2"], "--steps"),
    (["anneal", "{log}", "--temp", "0"], "--temp"),
    (["anneal", "{log}", "--temp", "-5"], "--temp"),
    (["anneal", "{log}", "--step-size", "0"], "--step-size"),
    (["anneal", "{log}", "--l", "600:1800:3", "--n", "1:3", "--seed", "-1"], "--seed must be"),
    (["anneal", "{log}", "--l", "600:1800:3", "--n", "1:3", "--start-cell", "700,2"],
     "not on the grid"),
    (["anneal", "--grid", "{missing}"], "does not exist"),
])
def test_bad_input_is_one_line_exit_1(log_path, tmp_path, capsys, args, needle):
    argv = [a.format(log=log_path, missing=tmp_path / "nope.mcap") for a in args]
    code, out, err = run_tt(capsys, *argv, "-o", tmp_path / "x", "--quiet")
    assert code == 1, err
    assert needle in err, err
    assert err.count("\n") == 1 and err.startswith(f"tt {argv[0]}: error: ")
    assert not list(tmp_path.glob("x*"))  # nothing written


def test_cli_subprocess_exit_codes(log_path, tmp_path):
    env = dict(os.environ, RERUN_ANALYTICS="off")
    p = subprocess.run([sys.executable, "-m", "telemetry_tools", "anneal", str(log_path),
                        "--steps", "0", "-o", str(tmp_path / "y")], capture_output=True,
                       text=True, env=env)
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert p.stderr.strip().count("\n") == 0
    p = subprocess.run([sys.executable, "-m", "telemetry_tools", "grid", "--help"],
                       capture_output=True, text=True, env=env)
    assert p.returncode == 0 and "start:stop:count" in p.stdout


def test_grid_on_dm_vectors_scores_in_nm_like_replay(tmp_path, capsys):
    """On a log of DM vectors, grid cells are scored in nm on the pupil through the influence
    functions, exactly as tt replay scores them (actuator and modal space)."""
    from dm_logs import write_dm_vector_log

    path, *_ = write_dm_vector_log(tmp_path / "dm.mcap")
    for space in ("actuator", "modal"):
        code, out, err = run_tt(capsys, "grid", path, "--l", "800,1000", "--n", "1:2",
                                "--alpha", "1e-3", "--space", space, "-o", tmp_path / space,
                                "--png", "", "--rrd", "", "--json", "--quiet")
        assert code == 0, err
        cells = json.loads(out)["cells"]
        start, ev = cells[0]["start"], cells[0]["eval"]
        for c in cells:
            code, rout, rerr = run_tt(capsys, "replay", path, "--l", c["l"], "--n", c["n"],
                                      "--alpha", "1e-3", "--space", space, "--start", start,
                                      "--eval", ev, "--rrd", "", "--json", "--quiet")
            assert code == 0, rerr
            r = json.loads(rout)["controllers"]
            assert c["median_nm"] == pytest.approx(r["eof"]["median_rms_nm"], rel=1e-6)
            assert c["hold_nm"] == pytest.approx(r["no_prediction"]["median_rms_nm"], rel=1e-6)
