"""Every script in examples/ runs in CI on small data, or is skipped with the reason."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"

# How each example runs small (arguments after the script), or why it cannot run here.
QUICK = {
    "api_notebook.py": ["--quick"],
    "paper_grids.py": ["--quick"],
    "open_questions.py": ["--quick"],
    # run by tests/test_anneal_metric.py::test_contrast_vs_rms_example_quick_runs_and_reports_both_optima
    "contrast_vs_rms.py": ["--quick"],
}
NEEDS_VIEWER = {"rrd_screenshot.py"}


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    env["RERUN_ANALYTICS"] = "off"
    return env


def _vulkan() -> bool:
    """A Vulkan loader and driver the headless viewer could use."""
    return bool(shutil.which("vulkaninfo")) and subprocess.run(
        ["vulkaninfo", "--summary"], capture_output=True).returncode == 0


def test_every_example_is_covered():
    scripts = {p.name for p in EXAMPLES.glob("*.py")}
    assert scripts == set(QUICK) | NEEDS_VIEWER, "a new example needs a quick mode here"


def test_api_notebook_builds_frames_replays_grids_and_plots(tmp_path):
    png = tmp_path / "heat.png"
    p = subprocess.run([sys.executable, str(EXAMPLES / "api_notebook.py"), "--quick",
                        "--png", str(png)], capture_output=True, text=True, env=_env(),
                       cwd=tmp_path, timeout=600)
    assert p.returncode == 0, p.stderr
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "optimum:" in p.stdout
    # EOF must beat no prediction on frozen flow once trained long enough (l = 6000, n = 2)
    med = {ln.split()[0]: float(ln.split()[2]) for ln in p.stdout.splitlines()
           if ln.split() and ln.split()[0] in ("eof", "no_prediction", "integrator")}
    assert med["eof"] < med["no_prediction"] < med["integrator"], p.stdout
    assert list(tmp_path.iterdir()) == [png]  # no file but the one asked for


def test_api_notebook_cells_are_cells():
    text = (EXAMPLES / "api_notebook.py").read_text()
    assert text.count("\n# %%") >= 5


def test_paper_grids_quick(tmp_path):
    out = tmp_path / "pg"
    p = subprocess.run([sys.executable, str(EXAMPLES / "paper_grids.py"), "--quick",
                        "--out", str(out)], capture_output=True, text=True, env=_env(),
                       timeout=900)
    assert p.returncode == 0, p.stderr
    rows = json.loads((out / "optima.json").read_text())
    assert len(rows) == 5 and all(r["l_max"] == 4000 for r in rows)
    for fig in ("fig3_same_speed.png", "fig4_same_r0.png"):
        assert (out / fig).stat().st_size > 10_000


@pytest.mark.skipif(not _vulkan(), reason="rrd_screenshot.py needs the rerun viewer and a "
                    "Vulkan driver (mesa-vulkan-drivers); none here")
def test_rrd_screenshot(tmp_path):
    import rerun as rr

    from telemetry_tools.sinks.rerun import rrd_recording

    rrd = tmp_path / "t.rrd"
    with rrd_recording(rrd, "tt_test", {"what": "test"}) as rec:
        rec.log("x", rr.Scalars(1.0))
    p = subprocess.run([sys.executable, str(EXAMPLES / "rrd_screenshot.py"), str(rrd), "-o",
                        str(tmp_path / "t.png"), "--size", "400x300"], capture_output=True,
                       text=True, env=_env(), timeout=300)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "t.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_open_questions_quick(tmp_path):
    out = tmp_path / "oq"
    doc = tmp_path / "results.md"
    doc.write_text("# R\n\n<!-- open-questions:begin -->\nSTALE-TABLES\n<!-- open-questions:end -->\ntail\n")
    p = subprocess.run([sys.executable, str(EXAMPLES / "open_questions.py"), "--quick",
                        "--out", str(out), "--docs", str(doc)], capture_output=True, text=True,
                       env=_env(), timeout=900)
    assert p.returncode == 0, p.stderr
    rec = json.loads((out / "open_questions.json").read_text())
    assert set("ABCDE") <= set(rec)
    # More noise, or a faster-boiling screen, leaves EOF less to predict: worse against the truth.
    a = {float(k): v["best"]["median_nm"] for k, v in rec["A"].items()}
    assert a[0.0] < a[10.0]
    b = {k: v["best"]["median_nm"] for k, v in rec["B"].items()}
    assert b["None"] < b["0.2"]
    # Every median carries its interval, and the docs section was replaced between the markers.
    best = rec["A"]["2.0"]["best"]
    assert best["median_lo_nm"] <= best["median_nm"] <= best["median_hi_nm"]
    text = doc.read_text()
    assert "STALE-TABLES" not in text and text.endswith("tail\n") and "### E." in text
    assert "rolling EOF" in text
