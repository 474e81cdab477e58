"""``tt tune``: a study in SQLite survives a kill and continues from its trials; the anneal
sampler walks exactly as ``tt anneal``; storage URLs are checked."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

optuna = pytest.importorskip("optuna")

from telemetry_tools.cli import main  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = """name = "tune"
type = "simulate"
n_pix = 12
rate = 1000.0
frames = 4000
lag = 2
seed = 3
[[layers]]
r0 = 0.15
speed = 10.0
"""


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("tune")
    (d / "s.toml").write_text(SCENARIO, encoding="utf-8")
    assert main(["ingest", str(d / "s.toml"), "-o", str(d / "s.mcap"), "-q"]) == 0
    return d / "s.mcap"


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _complete(db: Path, name: str) -> list:
    if not db.exists():
        return []
    try:
        st = optuna.load_study(study_name=name, storage=f"sqlite:///{db}")
    except KeyError:  # the study is not created yet
        return []
    except Exception as exc:  # noqa: BLE001 - racing tt tune's first schema set-up of the file
        if "alembic_version" in str(exc) or "locked" in str(exc):
            return []
        raise
    return [t for t in st.get_trials(deepcopy=False)
            if t.state == optuna.trial.TrialState.COMPLETE]


def _count_complete(db: Path) -> int:
    """Finished trials, read without Optuna: opening the study here would create its tables
    and race tt tune's own set-up of the fresh file."""
    import sqlite3

    if not db.exists():
        return 0
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=0.1)
        try:
            return con.execute("SELECT COUNT(*) FROM trials WHERE state = 'COMPLETE'"
                               ).fetchone()[0]
        finally:
            con.close()
    except sqlite3.OperationalError:  # no table yet, or locked by the writer
        return 0


def test_killed_study_continues_from_its_trials(log, tmp_path):
    db = tmp_path / "study.db"
    trials = 40
    cmd = [sys.executable, "-m", "telemetry_tools", "tune", str(log), "--l", "1000:3000:6",
           "--n", "1:4", "--alpha", "100:1000000:5", "--sampler", "tpe", "--trials",
           str(trials), "--seed", "1", "--storage", f"sqlite:///{db}", "--study-name", "s",
           "-q", "-o", str(tmp_path / "t"), "--rrd", ""]
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and _count_complete(db) < 6:
        time.sleep(0.02)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    before = [(t.number, t.params, t.value) for t in _complete(db, "s")]
    assert 6 <= len(before) < trials
    done = subprocess.run([*cmd, "--json"], env=_env(), capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    k = len(before)
    assert out["params"]["resumed_trials"] == k
    assert out["params"]["new_trials"] == trials - k
    after = _complete(db, "s")
    assert len(after) == trials
    # The trials the study had are kept as they were, and they come first in the walk.
    assert [(t.number, t.params, t.value) for t in after[:k]] == before
    walk = out["walk"]
    assert len(walk) == trials
    assert [w["median_nm"] for w in walk[:k]] == [v for _, _, v in before]
    # No cell of the first k trials was built again: builds = distinct new cells only.
    old = {tuple(t.user_attrs["cell"]["index"]) for t in after[:k]}
    new = {tuple(t.user_attrs["cell"]["index"]) for t in after[k:]} - old
    assert out["params"]["builds"] == len(new)
    for suffix in ("_walk.csv", "_walk.parquet", "_walk.png", "_best.png"):
        assert (tmp_path / f"t{suffix}").exists()


def test_anneal_sampler_walks_as_tt_anneal(log, tmp_path):
    from telemetry_tools.sinks.tables import read_table

    g = str(tmp_path / "g")
    assert main(["grid", str(log), "--l", "1000:3000:6", "--n", "1:5", "-q", "-o", g,
                 "--png", "", "--rrd", ""]) == 0
    assert main(["anneal", "--grid", g + ".csv", "--steps", "30", "--seed", "4", "-q",
                 "-o", str(tmp_path / "a"), "--png", "", "--rrd", ""]) == 0
    db = tmp_path / "a.db"
    args = ["tune", "--grid", g + ".csv", "--sampler", "anneal", "--seed", "4", "-q",
            "--storage", f"sqlite:///{db}", "--png", "", "--rrd", ""]
    # Interrupted after 12 trials (a study of 12), then continued to 31: the walk of one run.
    assert main([*args, "--trials", "12", "-o", str(tmp_path / "t1")]) == 0
    assert main([*args, "--trials", "31", "-o", str(tmp_path / "t")]) == 0
    a = read_table(tmp_path / "a_walk.csv")[0]
    t, params = read_table(tmp_path / "t_walk.csv")
    assert params["resumed_trials"] == 12 and params["new_trials"] == 19
    cols = ["step", "l", "n", "median_nm", "accepted", "best_l", "best_n", "best_nm", "builds"]
    assert a[cols].equals(t[cols])


def test_storage_urls(log, tmp_path, capsys):
    base = ["tune", str(log), "--l", "1000,2000", "--n", "1,2", "--trials", "3", "-q",
            "-o", str(tmp_path / "x"), "--png", "", "--rrd", ""]
    assert main([*base, "--storage", "postgresql://db.example.org/optuna"]) == 1
    assert "database server" in capsys.readouterr().err
    assert main([*base, "--storage", f"sqlite:///{tmp_path}/missing/s.db"]) == 1
    assert "does not exist" in capsys.readouterr().err
    db = tmp_path / "u.db"
    old = os.umask(0o027)
    try:
        assert main([*base, "--storage", f"sqlite:///{db}"]) == 0
    finally:
        os.umask(old)
    assert stat.S_IMODE(db.stat().st_mode) == 0o640


def test_two_processes_share_one_fresh_study(log, tmp_path):
    """Two tt tune started together on a new SQLite file both set it up and both finish; a cell
    scored by both has one value."""
    db = tmp_path / "shared.db"
    cmd = [sys.executable, "-m", "telemetry_tools", "tune", str(log), "--l", "1000:3000:3",
           "--n", "1:3", "--sampler", "random", "--trials", "6", "--storage",
           f"sqlite:///{db}", "--study-name", "shared", "-q", "--png", "", "--rrd", ""]
    procs = [subprocess.Popen([*cmd, "--seed", str(k), "-o", str(tmp_path / f"p{k}")],
                              env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for k in (1, 2)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err.decode()
    trials = _complete(db, "shared")
    assert len(trials) >= 6
    seen: dict[tuple, float] = {}
    for t in trials:
        key = tuple(t.user_attrs["cell"]["index"])
        assert seen.setdefault(key, t.value) == pytest.approx(t.value, rel=1e-12)
