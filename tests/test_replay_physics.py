"""Replay physics on the paper's frozen-flow case and the default bench-like scenario.

Reference (DESIGN.md, α = 1 rad², lag 2, 10 000 evaluation frames): 48 px, r0 = 15 cm, 11 m/s:
no prediction 24.0 nm; EOF l = 60 000, n = 2 → 0.67 nm; n = 1, l = 20 000 → 84 nm (worse than
none); the increment target at l = 20 000, n = 1 → 11.8 nm. Default 24 px case: 26.6 / 4.1 nm.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from telemetry_tools.playback.engine import replay
from telemetry_tools.playback.telemetry import RAD2_500NM_IN_NM2, Telemetry

pytestmark = pytest.mark.slow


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
def paper_case() -> Telemetry:
    return simulated("paper_r0-15cm_v11.toml", 70_000)


def test_paper_case_long_training_beats_the_hold_fivefold(paper_case):
    res = replay(paper_case, l=60_000, n=2, alpha=RAD2_500NM_IN_NM2, lag=2, eval=9_000,
                 baselines=("no_prediction",))
    hold = res.controllers["no_prediction"].summary["median_rms_nm"]
    eof = res.controllers["eof"].summary["median_rms_nm"]
    assert 24.0 * 0.85 < hold < 24.0 * 1.15, hold
    assert eof * 5 < hold, (eof, hold)


def test_paper_case_short_training_is_worse_and_says_so(paper_case):
    res = replay(paper_case, l=20_000, n=1, alpha=RAD2_500NM_IN_NM2, lag=2, eval=9_000,
                 baselines=("no_prediction",))
    hold = res.controllers["no_prediction"].summary["median_rms_nm"]
    eof = res.controllers["eof"].summary["median_rms_nm"]
    assert eof > hold, (eof, hold)
    assert any("worse than no prediction" in w for w in res.warnings), res.warnings
    assert 0 < res.eof_info["rank"] <= res.eof_info["mn"]
    inc = replay(paper_case, l=20_000, n=1, alpha=RAD2_500NM_IN_NM2, lag=2, eval=9_000,
                 target="increment", baselines=("no_prediction",))
    assert inc.controllers["eof"].summary["median_rms_nm"] <= hold


def test_default_scenario_cli_beats_both_baselines(tmp_path):
    run = [sys.executable, "-m", "telemetry_tools"]
    subprocess.run([*run, "ingest", "--quiet"], check=True, cwd=tmp_path)
    p = subprocess.run([*run, "replay", "--l", "60000", "--n", "5", "--json", "--quiet"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    med = {k: v["median_rms_nm"] for k, v in out["controllers"].items()}
    assert med["eof"] < med["no_prediction"] < med["integrator"], med
    assert 26.6 * 0.85 < med["no_prediction"] < 26.6 * 1.15, med
    assert med["eof"] * 3 < med["no_prediction"], med
    assert (tmp_path / "replay.rrd").exists()
