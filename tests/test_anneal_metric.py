"""``tt anneal --metric strehl|contrast`` and ``tt tune --metric``: the walk scores each cell as
``tt grid --metric`` does (log10 of the same long-exposure value), its outputs are labelled in the
metric's units, and the optimum comparison of examples/contrast_vs_rms.py."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_focal_replay import ff_log, tt  # noqa: F401  (the 16 px frozen-flow log fixture)

COLUMN = {"contrast": "log10_contrast", "strehl": "log10_1_minus_strehl"}
OPTS = ["--l", "600:1800:3", "--n", "1:2", "--dark-zone", "2:6", "--wavelength", "800",
        "--quiet"]


def _score(metric: str, value: float) -> float:
    return math.log10(value if metric == "contrast" else 1.0 - value)


@pytest.mark.parametrize("metric", ["contrast", "strehl"])
def test_anneal_metric_scores_the_grid_cells_and_labels_its_outputs(ff_log, tmp_path,  # noqa: F811
                                                                    capsys, metric):
    from telemetry_tools.sinks.tables import read_table

    path, _ = ff_log
    code, out, err = tt(["grid", str(path), "-o", str(tmp_path / "g"), "--json", "--metric",
                         metric, *OPTS], capsys)
    assert code == 0, err
    grid = {(c["l"], c["n"]): c[metric] for c in json.loads(out)["cells"]}
    code, out, err = tt(["anneal", str(path), "-o", str(tmp_path / "a"), "--steps", "40",
                         "--metric", metric, "--json", *OPTS], capsys)
    assert code == 0, err
    res = json.loads(out)
    col = COLUMN[metric]
    # default temperature and tolerance in decades, the score's units recorded
    assert res["params"]["temp"] == 1.0 and res["params"]["units"] == "dex"
    assert res["params"]["objective"] == col and res["params"]["data_units"] == "nm"
    walk = res["walk"]
    assert {(w["l"], w["n"]) for w in walk} == set(grid)  # 40 steps visit all six cells
    for w in walk:  # cell by cell: the grid's long-exposure value, and its log10 as the score
        g = grid[(w["l"], w["n"])]
        assert w[metric] == pytest.approx(g, rel=1e-6)
        assert w[col] == pytest.approx(_score(metric, g), abs=1e-6)
        assert "median_nm" not in w and "diff_dex" in w
    best = (max if metric == "strehl" else min)(grid, key=grid.get)
    assert (res["best"]["l"], res["best"]["n"]) == best
    assert res["best"][metric] == pytest.approx(grid[best], rel=1e-6)
    df, params = read_table(tmp_path / "a_walk.csv")
    assert {col, metric, f"best_{col}", f"best_{metric}", "diff_dex"} <= set(df.columns)
    assert "median_nm" not in df.columns and params["units"] == "dex"
    for ext in ("_walk.png", "_best.png", ".rrd", "_walk.parquet"):
        assert (tmp_path / f"a{ext}").stat().st_size > 0
    from test_grid import rrd_entities

    rows = rrd_entities(tmp_path / "a.rrd")  # the recording's scores named in their units
    assert rows[f"/anneal/scores/best_{col}"] >= 41 and f"/grid/{metric}" in rows
    assert not any(k.endswith("_nm") for k in rows)
    # over the finished metric grid: every step a lookup, the same optimum
    code, out, err = tt(["anneal", "--grid", str(tmp_path / "g.csv"), "-o", str(tmp_path / "t"),
                         "--steps", "40", "--metric", metric, "--json", "--quiet"], capsys)
    assert code == 0, err
    t = json.loads(out)
    assert t["optimum"]["known"] and (t["optimum"]["l"], t["optimum"]["n"]) == best
    assert t["optimum"][col] == pytest.approx(_score(metric, grid[best]), abs=1e-6)
    # an RMS table is not a contrast table: one line
    code, _, err = tt(["anneal", "--grid", str(tmp_path / "g.csv"), "-o", str(tmp_path / "u"),
                       "--metric", "rms", "--quiet"], capsys)
    assert code == 1 and err.count("\n") == 1 and "median_nm" in err


def test_anneal_rms_keeps_its_nm_columns_and_defaults(ff_log, tmp_path, capsys):  # noqa: F811
    path, _ = ff_log
    code, out, err = tt(["anneal", str(path), "-o", str(tmp_path / "a"), "--steps", "5",
                         "--json", "--l", "600:1800:3", "--n", "1:2", "--quiet"], capsys)
    assert code == 0, err
    res = json.loads(out)
    assert res["params"]["temp"] == 119.0 and "median_nm" in res["walk"][0]
    assert "median_nm" in res["best"] and "objective" not in res["params"]


def test_metric_objective_maps_scores_and_defaults():
    from telemetry_tools.errors import TTError
    from telemetry_tools.search.objectives import objective, objective_defaults

    c, s = objective("contrast"), objective("strehl")
    assert c.metric_value(c.score(3e-6)) == pytest.approx(3e-6, rel=1e-12)
    assert s.metric_value(s.score(1 - 0.97)) == pytest.approx(0.97, rel=1e-12)
    assert objective_defaults("contrast", None, None) == (1.0, 0.01)
    assert objective_defaults("rms", None, 0.5) == (119.0, 0.5)
    assert np.allclose(c.shown(np.array([-5.0, -6.0])), [1e-5, 1e-6])
    with pytest.raises(TTError):
        objective("psd")


def test_tune_metric_labels_its_walk(ff_log, tmp_path, capsys):  # noqa: F811
    pytest.importorskip("optuna")
    path, _ = ff_log
    code, out, err = tt(["tune", str(path), "-o", str(tmp_path / "t"), "--trials", "6",
                         "--sampler", "random", "--metric", "contrast", "--json", *OPTS], capsys)
    assert code == 0, err
    res = json.loads(out)
    assert "log10_contrast" in res["walk"][0] and "median_nm" not in res["walk"][0]
    assert res["best"]["contrast"] == pytest.approx(10 ** res["best"]["log10_contrast"])


def test_block_bootstrap_standard_error_of_a_correlated_series():
    from scipy.signal import lfilter

    from telemetry_tools.search.compare import bootstrap_difference

    # AR(1), phi = 0.9, unit variance: SE of the mean = sqrt((1 + phi) / (1 - phi) / N), 4.4×
    # the naive sqrt(1 / N) of independent frames; blocks of 500 ≫ the 10-frame correlation.
    rng = np.random.default_rng(3)
    phi, n = 0.9, 20_000
    a = lfilter([np.sqrt(1 - phi ** 2)], [1, -phi], rng.normal(0, 1, n))
    d, se = bootstrap_difference(a, np.zeros_like(a), np.mean, paired=True, block=500,
                                 draws=400, seed=1)
    assert d == pytest.approx(a.mean())
    assert se == pytest.approx(math.sqrt((1 + phi) / (1 - phi) / n), rel=0.2)
    # paired resampling cancels a shared fluctuation, independent resampling does not
    _, se_p = bootstrap_difference(a + 1e-3, a, np.mean, paired=True, block=500,
                                     draws=200, seed=2)
    _, se_i = bootstrap_difference(a + 1e-3, a, np.mean, paired=False, block=500,
                                     draws=200, seed=2)
    assert se_p < 1e-9 and se_i > 0.5 * se


def test_contrast_vs_rms_example_quick_runs_and_reports_both_optima(tmp_path):
    script = Path(__file__).resolve().parents[1] / "examples" / "contrast_vs_rms.py"
    out = tmp_path / "q.json"
    p = subprocess.run([sys.executable, str(script), "--quick", "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("| case | RMS optimum")
    (row,) = json.loads(out.read_text())
    c = row["comparison"]
    cells = row["contrast"]
    best = min(cells, key=cells.get)
    assert f"{c['metric_optimum']['l']},{c['metric_optimum']['n']}" == best
    rms = row["median_rms_nm"]
    assert f"{c['rms_optimum']['l']},{c['rms_optimum']['n']}" == min(rms, key=rms.get)
    assert c["contrast"]["metric_optimum"] == pytest.approx(cells[best])
    assert c["same"] == (c["rms_optimum"] == c["metric_optimum"])


def test_rescored_scorer_shares_the_sums_and_equals_a_fresh_one():
    from test_search_cli import frozen_flow

    from telemetry_tools.search.scorers import EOFScorer
    from telemetry_tools.search.space import SearchSpace

    x = frozen_flow(1500, 8, speed=0.37, seed=4).reshape(1500, -1)
    space = SearchSpace((400, 800), (1, 2), (50.0,))

    def peak(rows):  # any per-frame score of the residual rows
        return np.abs(rows).max(axis=1)

    base = EOFScorer(x, space, lag=2, eval_frames=300)
    other = base.rescored(peak)
    assert other._engine is base._engine  # one accumulation for both
    fresh = EOFScorer(x, space, lag=2, eval_frames=300, rms_fn=peak)
    cells = space.cells()
    for a, b in zip(other.evaluate(cells), fresh.evaluate(cells), strict=True):
        assert a.mean == pytest.approx(b.mean, rel=1e-9) and a.median != 0
    plain = EOFScorer(x, space, lag=2, eval_frames=300)
    for a, b in zip(base.evaluate(cells), plain.evaluate(cells), strict=True):
        assert a.median == pytest.approx(b.median, rel=1e-9)  # the RMS scorer is unchanged
    assert other.evaluate(cells)[0].median != base.evaluate(cells)[0].median


def test_ranking_disagreements_finds_the_pair_the_scores_order_differently():
    from telemetry_tools.search.compare import ranking_disagreements
    from telemetry_tools.search.space import Cell

    rng = np.random.default_rng(5)
    cells = [Cell(100, n, 1.0) for n in (1, 2, 3)]
    noise = rng.normal(0, 0.01, 2000)
    rms = {cells[0]: 3.0 + noise, cells[1]: 2.0 + noise, cells[2]: 1.0 + noise}
    # the metric agrees on 1 vs 2 and 1 vs 3 but puts n = 2 ahead of n = 3
    met = {cells[0]: 5.0 + noise, cells[1]: 1.0 + noise, cells[2]: 2.0 + noise}
    (d,) = ranking_disagreements(cells, rms, met, block=50, draws=200)
    assert (d["rms_better"]["n"], d["metric_better"]["n"]) == (3, 2)
    assert d["rms_difference_nm"] == pytest.approx(1.0) and d["paired"]
    assert d["metric_difference"] == pytest.approx(1.0) and d["z_metric"] > 100


def test_api_anneal_metric_matches_the_metric_grid_and_labels_the_text(ff_log, tmp_path,  # noqa: F811
                                                                      capsys):
    import telemetry_tools as tt_api
    from telemetry_tools.errors import TTError

    path, _ = ff_log
    kw = {"l": "600:1800:3", "n": "1:2", "dark_zone": "2:6", "wavelength_nm": 800.0}
    mg = tt_api.grid(path, metric="contrast", **kw)
    cells = {(int(r.l), int(r.n)): float(r.contrast) for r in mg.frame.itertuples()}
    res = tt_api.anneal(path, metric="contrast", steps=40, **kw)
    # the API's own defaults for a focal-plane metric: decades, not nm
    assert res.params["temp"] == 1.0 and res.tol == 0.01 and res.params["units"] == "dex"
    best = min(cells, key=cells.get)
    assert (res.best["l"], res.best["n"]) == best
    assert res.best["contrast"] == pytest.approx(cells[best], rel=1e-6)
    assert res.best["log10_contrast"] == pytest.approx(math.log10(cells[best]), abs=1e-6)
    with pytest.raises(TTError, match="metric"):
        tt_api.anneal(path, metric="psd", steps=5, **kw)
    # the CLI's text names the score and the metric, not "median … nm"
    code, out, err = tt(["anneal", str(path), "-o", str(tmp_path / "a"), "--steps", "40",
                         "--metric", "contrast", "--png", "", "--rrd", "", *OPTS], capsys)
    assert code == 0, err
    line = out.splitlines()[1]
    assert "log10_contrast" in line and "dex (contrast " in line and "median" not in line
