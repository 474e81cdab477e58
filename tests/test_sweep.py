"""``tt sweep`` on a real 2-worker LocalCluster over 3 small simulated logs (12 px, 4 000 frames):
cells equal serial ``tt grid``; a killed worker changes nothing; ``--resume`` after SIGTERM
redoes no finished cell; a damaged log is reported and the rest goes on."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")

from telemetry_tools.cli import main  # noqa: E402

R0 = (10, 15, 20)  # cm
L = (1000, 1800, 2600, 3400)
N = (1, 2, 3)
ROOT = Path(__file__).resolve().parents[1]


def scenario(path: Path, r0_cm: int, frames: int = 4000) -> Path:
    path.write_text(f"""name = "r{r0_cm}"
type = "simulate"
n_pix = 12
rate = 1000.0
frames = {frames}
lag = 2
seed = {r0_cm}
[[layers]]
r0 = {r0_cm / 100}
speed = {5 + r0_cm / 2}
""", encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> list[Path]:
    d = tmp_path_factory.mktemp("sweep_logs")
    out = []
    for r in R0:
        log = d / f"r{r}.mcap"
        assert main(["ingest", str(scenario(d / f"r{r}.toml", r)), "-o", str(log), "-q"]) == 0
        out.append(log)
    return out


@pytest.fixture(scope="module")
def damaged(logs) -> Path:
    bad = logs[0].parent / "damaged.mcap"
    bad.write_bytes(logs[0].read_bytes()[:4000])
    return bad


@pytest.fixture(scope="module")
def client():
    from distributed import Client

    from telemetry_tools.search.sweep import local_cluster

    cluster = local_cluster(2)
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


def spec():
    from telemetry_tools.search.sweep import SweepSpec

    return SweepSpec(L, N)


@pytest.fixture(scope="module")
def serial(logs):
    """Serial tt grid on each log (the reference), as DataFrames; in float64, as sweeps
    score (``api.scorer``'s default; tt grid's is float32)."""
    from telemetry_tools.sinks.tables import read_table

    out = {}
    for log in logs:
        prefix = log.with_suffix("")
        assert main(["grid", str(log), "--l", ",".join(map(str, L)), "--n", "1:3", "-q",
                     "-o", str(prefix) + "_grid", "--png", "", "--rrd", "",
                     "--precision", "float64"]) == 0
        out[log.stem] = read_table(str(prefix) + "_grid.csv")[0]
    return out


def _cells(table, stem: str):
    sel = table[table["path"].str.endswith(f"/{stem}.mcap") & (table["error"] == "")]
    return sel.sort_values(["l", "n", "alpha"]).reset_index(drop=True)


VALUES = ["median_nm", "mean_nm", "p90_nm", "hold_nm"]


@pytest.mark.parametrize("split,cov", [("log", "auto"), ("l", "ship"), ("l", "recompute")])
def test_cells_equal_serial_grid_and_damage_is_reported(client, logs, damaged, serial, tmp_path,
                                                        split, cov):
    from telemetry_tools.search.sweep import run_sweep

    res = run_sweep([*map(str, logs), str(damaged)], spec(), client, tmp_path / "cells",
                    split=split, covariances=cov)
    for log in logs:
        got, ref = _cells(res.table, log.stem), serial[log.stem]
        assert len(got) == len(L) * len(N)
        np.testing.assert_array_equal(got[["l", "n", "eval", "start"]].to_numpy(),
                                      ref[["l", "n", "eval", "start"]].to_numpy())
        np.testing.assert_allclose(got[VALUES].to_numpy(float), ref[VALUES].to_numpy(float),
                                   rtol=1e-9, atol=0)
    # Conditions come from each log's metadata (the scenario's r0 and wind).
    opt = res.optima.set_index(res.optima["path"].map(lambda p: Path(p).stem))
    for r in R0:
        assert opt.loc[f"r{r}", "r0_m"] == pytest.approx(r / 100)
        assert opt.loc[f"r{r}", "wind_ms"] == pytest.approx(5 + r / 2)
        assert opt.loc[f"r{r}", "source"] == "simulate"
        ref = serial[f"r{r}"]
        assert opt.loc[f"r{r}", "median_nm"] == pytest.approx(ref["median_nm"].min(), rel=1e-9)
    # The damaged log: one row with its error, the others complete.
    bad = res.table[res.table["path"] == str(damaged.resolve())]
    assert len(bad) == 1 and "damaged" in bad["error"].iloc[0]
    assert res.computed == 3 * len(L) * len(N)
    # Every finished cell is a file of its own in the results folder.
    assert len(list((tmp_path / "cells").glob("*/l*_n*_a*.json"))) == res.computed


def test_killed_worker_gives_the_identical_table(client, logs, tmp_path):
    from telemetry_tools.search.sweep import run_sweep

    ref = run_sweep(list(map(str, logs)), spec(), client, tmp_path / "ref", split="l",
                    covariances="recompute")
    before = set(client.run(os.getpid).values())
    killed = []

    def kill(landed: int) -> None:
        if killed:
            return
        busy = [w for w, keys in client.processing().items() if keys]
        if busy:
            pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    got = run_sweep(list(map(str, logs)), spec(), client, tmp_path / "kill", split="l",
                    covariances="recompute", on_result=kill)
    assert killed and killed[0] in before
    # The nanny restarted the worker; the lost tasks ran again elsewhere.
    deadline = time.time() + 30
    while len(client.scheduler_info()["workers"]) < 2 and time.time() < deadline:
        time.sleep(0.2)
    assert killed[0] not in set(client.run(os.getpid).values())
    cols = [c for c in ref.table.columns if c != "seconds"]
    a = ref.table[cols].sort_values(["path", "l", "n"]).reset_index(drop=True)
    b = got.table[cols].sort_values(["path", "l", "n"]).reset_index(drop=True)
    assert a.equals(b)
    assert got.computed == ref.computed == 3 * len(L) * len(N)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def test_resume_after_sigterm_redoes_no_finished_cell(logs, tmp_path):
    ls = "1000:3400:13"  # 13 l × 3 n on 3 logs: long enough to interrupt
    cmd = [sys.executable, "-m", "telemetry_tools", "sweep", *map(str, logs), "--l", ls,
           "--n", "1:3", "--workers", "2", "--split", "l", "--covariances", "recompute",
           "-q", "-o", str(tmp_path / "sw")]
    proc = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    folder = tmp_path / "sw_cells"
    deadline = time.time() + 120
    while time.time() < deadline:
        if len(list(folder.glob("*/l*.json"))) >= 12 or proc.poll() is not None:
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert not (tmp_path / "sw.csv").exists()
    first = {f: (f.stat().st_mtime_ns, f.read_bytes()) for f in folder.glob("*/l*.json")}
    total = 13 * 3 * 3
    assert 12 <= len(first) < total
    # The same sweep without --resume refuses to touch the folder.
    again = subprocess.run(cmd, env=_env(), capture_output=True, text=True)
    assert again.returncode == 1 and "--resume" in again.stderr
    done = subprocess.run([*cmd, "--resume", "--json"], env=_env(), capture_output=True,
                          text=True)
    assert done.returncode == 0, done.stderr
    params = json.loads(done.stdout)["params"]
    assert params["cells_reused"] == len(first)
    assert params["cells_computed"] == total - len(first)
    for f, (mtime, data) in first.items():  # no finished cell was written again
        assert f.stat().st_mtime_ns == mtime and f.read_bytes() == data
    from telemetry_tools.sinks.tables import read_table

    table = read_table(tmp_path / "sw.parquet")[0]
    assert len(table) == total and (table["error"] == "").all()
    assert np.isfinite(table["median_nm"]).all()
