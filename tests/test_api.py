"""The Python API: the same numbers as the command line, arrays instead of files, Python names
in its errors, and a light ``import telemetry_tools``."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import telemetry_tools as tt
from telemetry_tools.cli import main
from telemetry_tools.errors import TTError

SCENARIO = ('name = "api"\ndiameter = 10.0\nn_pix = 12\nrate = 1000.0\nframes = 3000\nlag = 2\n'
            'seed = 11\n[[layers]]\nr0 = 0.15\nspeed = 10.0\ndirection = 30.0\n')


def run_tt(capsys, *args):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def as_json(obj):
    """What the CLI prints, read back: the API's dict through the same JSON encoding."""
    return json.loads(json.dumps(obj, default=float))


def drop_timings(d):
    """Wall-clock values differ between two runs; every other value must not."""
    if isinstance(d, dict):
        return {k: drop_timings(v) for k, v in d.items()
                if k not in ("timings_s", "seconds", "grid_seconds")}
    if isinstance(d, list):
        return [drop_timings(v) for v in d]
    return d


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    d = tmp_path_factory.mktemp("api")
    (d / "api.toml").write_text(SCENARIO)
    report = tt.ingest(d / "api.toml", d / "api.mcap")
    assert report["frames"] == {"/wfs/phase": 3000} and report["source"] == "simulate"
    return d / "api.mcap"


def test_import_is_light():
    code = ("import sys, telemetry_tools as tt\n"
            "assert callable(tt.replay) and callable(tt.grid) and callable(tt.load)\n"
            "heavy = {'scipy', 'pandas', 'matplotlib', 'rerun', 'aotpy', 'astropy', 'mcap'}\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in heavy))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"


def test_ingest_refuses_to_overwrite(log):
    with pytest.raises(TTError, match="exists"):
        tt.ingest(log.with_name("api.toml"), log)


def test_replay_to_dict_equals_cli_json(log, capsys):
    code, out, err = run_tt(capsys, "replay", log, "--l", "2000", "--n", "2", "--rrd", "",
                            "--json", "-q")
    assert code == 0, err
    cli = json.loads(out)
    res = tt.replay(log, l=2000, n=2)
    api = as_json(res.to_dict())
    assert drop_timings(api) == drop_timings(cli)
    assert '"_frames"' not in json.dumps(api)  # the frame numbers are an attribute now
    assert np.array_equal(res.frames, np.arange(3000))
    # the same numbers from a Telemetry loaded once (lag from the log's metadata)
    tel = tt.load(log)
    assert tel.lag == 2
    again = tt.replay(tel, l=2000, n=2)
    for name, c in res.controllers.items():
        assert np.array_equal(c.rms_nm, again.controllers[name].rms_nm)
    assert res.summary()["eof"]["median_rms_nm"] == cli["controllers"]["eof"]["median_rms_nm"]


def test_grid_to_dict_equals_cli_json_and_plots(log, tmp_path, capsys):
    code, out, err = run_tt(capsys, "grid", log, "--l", "1000,2000", "--n", "1:3", "--json",
                            "-q", "-o", tmp_path / "g", "--png", "", "--rrd", "")
    assert code == 0, err
    cli = json.loads(out)
    g = tt.grid(log, l=[1000, 2000], n=range(1, 4), out=tmp_path / "h", png="", rrd="")
    api = as_json(g.to_dict())
    assert api["outputs"] == {"csv": str(tmp_path / "h.csv"),
                              "parquet": str(tmp_path / "h.parquet")}
    api["outputs"], cli["outputs"] = {}, {}
    assert drop_timings(api) == drop_timings(cli)
    # a Telemetry in memory (read in full) gives the same cells as the log read to l_max
    g2 = tt.grid(tt.load(log), l="1000,2000", n="1:3")
    assert np.array_equal(g2.array(), g.array())
    df = g.to_pandas()
    assert len(df) == 6 and list(df["n"][:3]) == [1, 2, 3]
    import matplotlib

    matplotlib.use("Agg")
    ax = g.plot()
    img = ax.images[0].get_array()
    assert np.allclose(np.asarray(img), g.array()[:, :, 0])  # rows l, columns n


def test_anneal_to_dict_equals_cli_json(log, tmp_path, capsys):
    g = tt.grid(log, l=[1000, 1500, 2000], n=range(1, 4), out=tmp_path / "g", png="", rrd="")
    table = g.outputs["csv"]
    code, out, err = run_tt(capsys, "anneal", "--grid", table, "--steps", "20", "--runs", "2",
                            "--json", "-q", "-o", tmp_path / "a", "--png", "", "--rrd", "")
    assert code == 0, err
    cli = json.loads(out)
    res = tt.anneal(table, steps=20, runs=2, out=tmp_path / "b", png="", rrd="")
    api = as_json(res.to_dict())
    api["outputs"], cli["outputs"] = {}, {}
    assert drop_timings(api) == drop_timings(cli)
    # on the GridResult itself: the same walk, every step a lookup
    again = tt.anneal(g, steps=20, runs=2)
    assert again.multi.optimum == res.multi.optimum and again.known
    assert [w.index for w in again.runs[0].walk] == [w.index for w in res.runs[0].walk]


def test_from_array_maps_score_as_the_log(log):
    from telemetry_tools.log.reader import LogReader

    with LogReader(log) as r:
        mask = r.array_attachment("pupil_mask.npy").astype(bool)
        maps = r.read("/wfs/phase").data.reshape(-1, *mask.shape)
    tel = tt.Telemetry.from_array(maps, mask=mask, rate=1000.0, lag=2)
    assert tel.warnings == [] and tel.lag == 2
    a = tt.replay(tel, l=2000, n=2)
    b = tt.replay(log, l=2000, n=2)
    for name in b.controllers:
        assert np.array_equal(a.controllers[name].rms_nm, b.controllers[name].rms_nm), name
    assert a.to_dict()["controllers"] == b.to_dict()["controllers"]
    # a length unit is converted: the same screens in µm give the same nm scores
    um = tt.Telemetry.from_array(maps / 1000.0, mask=mask, rate=1000.0, units="um")
    c = tt.replay(um, l=2000, n=2, focal=False)
    assert c.controllers["eof"].summary["median_rms_nm"] == pytest.approx(
        b.controllers["eof"].summary["median_rms_nm"], rel=1e-5)


def test_from_array_dm_vectors_score_as_a_log_with_influence_functions(tmp_path):
    from dm_logs import write_dm_vector_log

    path, cmds, IF, pupil = write_dm_vector_log(tmp_path / "dm.mcap")  # noqa: N806
    IF = IF.astype(np.float32)  # noqa: N806  (as the log stores them)
    for space in ("actuator", "modal"):
        tel = tt.Telemetry.from_array(cmds, rate=1000.0, lag=2, influence_functions=IF,
                                      pupil_mask=pupil, space=space)
        a = tt.replay(tel, l=800, n=2, focal=False)
        b = tt.replay(path, l=800, n=2, focal=False, space=space)
        assert tel.pupil["points"] == int(pupil.sum()) and tel.space == space
        for name in b.controllers:
            assert np.array_equal(a.controllers[name].rms_nm, b.controllers[name].rms_nm)
    # without a pupil: the support of the influence functions, said so
    tel = tt.Telemetry.from_array(cmds, rate=1000.0, influence_functions=IF)
    assert "support of the influence functions" in tel.pupil["source"]
    assert tel.pupil["points"] <= IF[0].size


def test_from_array_states_its_assumptions():
    rng = np.random.default_rng(0)
    frames = np.cumsum(rng.standard_normal((1200, 6, 6)), axis=0).astype(np.float32)
    tel = tt.Telemetry.from_array(frames)
    text = " ".join(tel.warnings)
    assert "no mask given: every one of the 36 pixels" in text and "assumed 1000 Hz" in text
    res = tt.replay(tel, l=600, n=1, focal=False)
    assert res.warnings[:2] == tel.warnings  # in the result too
    assert res.to_dict()["warnings"][:2] == tel.warnings
    g = tt.grid(tel, l=[300, 600], n=[1, 2])
    assert g.params["warnings"][:2] == tel.warnings


@pytest.mark.parametrize("kw, match", [
    ({"mask": np.ones((5, 5), bool)}, "mask has shape"),
    ({"units": "furlongs"}, "unknown units"),
    ({"rate": -3.0}, "rate must be a positive"),
    ({"lag": 0}, "lag must be"),
    ({"influence_functions": np.ones((3, 4, 4))}, "influence_functions apply"),
])
def test_from_array_bad_input_is_one_line(kw, match):
    with pytest.raises(TTError, match=match) as e:
        tt.Telemetry.from_array(np.zeros((20, 6, 6), np.float32), **kw)
    assert "\n" not in str(e.value)


def test_errors_name_python_arguments_and_the_cli_its_flags(log, capsys):
    tel = tt.load(log)
    with pytest.raises(TTError) as e:
        tt.replay(tel, l=2000, n=2, map_every=0)
    assert str(e.value).startswith("map_every must be at least 1") and \
        e.value.params == ("map_every",)
    with pytest.raises(TTError, match="^l is empty"):
        tt.grid(tel, l="", n=[1])
    with pytest.raises(TTError, match="^step_size must"):
        tt.anneal(tel, l=[1000, 2000], n=[1, 2], step_size=0)
    code, _out, err = run_tt(capsys, "replay", log, "--map-every", "0", "--rrd", "", "-q")
    assert code == 1 and err.startswith("tt replay: error: --map-every must be at least 1")
    code, _out, err = run_tt(capsys, "grid", log, "--l", "", "-q", "-o", "x")
    assert code == 1 and err.startswith("tt grid: error: --l is empty")
    code, _out, err = run_tt(capsys, "anneal", log, "--step-size", "0", "-q")
    assert code == 1 and err.startswith("tt anneal: error: --step-size must")


def test_render_error_keeps_quoted_values():
    from telemetry_tools.cli import render_error

    exc = TTError("l value 'l' is not a number; l takes start:stop:count", params=("l",))
    assert render_error(exc, "grid") == "--l value 'l' is not a number; --l takes start:stop:count"
    exc = TTError("eval_frames must be >= 1", params=("eval_frames",))
    assert render_error(exc, "replay") == "--eval must be >= 1"


@pytest.fixture(scope="module")
def bench_log(tmp_path_factory):
    """A closed-loop bench log (slopes, commands, POL with influence functions), small."""
    import re
    from pathlib import Path

    d = tmp_path_factory.mktemp("bench")
    # this checkout's scenario (the installed sample_data may be another checkout's)
    text = (Path(__file__).resolve().parents[1] / "sample_data" / "bench_seal.toml").read_text(
        encoding="utf-8")

    text = re.sub(r"(?m)^frames = .*$", "frames = 2500", text)
    (d / "b.toml").write_text(text, encoding="utf-8")
    report = tt.ingest(d / "b.toml", d / "b.mcap")
    assert report["source"] == "bench"
    return d / "b.mcap"


def test_bench_replay_and_aot_round_trip_equal_the_cli(bench_log, tmp_path, capsys):
    args = ["--l", "1500", "--n", "2", "--closed-loop-eval", "400", "--rrd", "", "--json", "-q"]
    code, out, err = run_tt(capsys, "replay", bench_log, *args)
    assert code == 0, err
    cli = json.loads(out)
    res = tt.replay(bench_log, l=1500, n=2, closed_loop_eval=400)
    assert res.closed_loop is not None and cli["channel"] == "/pol/commands"
    assert drop_timings(as_json(res.to_dict())) == drop_timings(cli)
    # through an AOT file and back (the POL is rebuilt from slopes and commands on ingest)
    fits = tmp_path / "b.fits"
    assert run_tt(capsys, "export", bench_log, "-o", fits, "-q")[0] == 0
    tt.ingest(fits, tmp_path / "aot.mcap")
    code, out, err = run_tt(capsys, "replay", tmp_path / "aot.mcap", *args)
    assert code == 0, err
    aot_cli = json.loads(out)
    aot = as_json(tt.replay(tmp_path / "aot.mcap", l=1500, n=2).to_dict())
    assert drop_timings(aot) == drop_timings(aot_cli)
    assert aot["channel"] == "/pol/commands" and aot["pupil"] == cli["pupil"]


def test_the_eigenvalue_range_says_when_it_is_an_estimate():
    # m·n = 2 112 > SPECTRUM_EXACT_MAX: Krylov bounds, stated; m·n = 384: eigvalsh, exact
    from telemetry_tools.control.linalg import RANGE_ACCURACY
    from telemetry_tools.sinks.text import format_table

    rng = np.random.default_rng(3)
    x = np.cumsum(rng.standard_normal((24_000, 528)), axis=0) * 0.1
    big = tt.replay(tt.Telemetry.from_array(x, rate=1000.0, lag=2), l=22_000, n=4,
                    focal=False, ci_draws=0)
    assert big.eof_info["eigenvalue_accuracy"] == RANGE_ACCURACY
    assert "Krylov estimates within 5 %" in format_table(big)
    small = tt.replay(tt.Telemetry.from_array(x[:6000, :96], rate=1000.0, lag=2), l=5000,
                      n=4, focal=False, ci_draws=0)
    assert small.eof_info["eigenvalue_accuracy"] == 0.0
    assert "Krylov" not in format_table(small) and "D Dᵀ: eigenvalues" in format_table(small)
