"""Confidence intervals on medians: circular block bootstrap over correlated evaluation frames."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.signal import lfilter

from telemetry_tools.control.bootstrap import (
    block_indices,
    block_length,
    median_ci,
    median_difference,
    order_stat_quantiles,
)
from telemetry_tools.errors import TTError

PHI = 0.9


def ar1_rms(n: int, seed: int, mu: float = 0.0) -> np.ndarray:
    """A positive, right-skewed, time-correlated series like a per-frame RMS: ``exp`` of a
    stationary AR(1) (coefficient PHI, unit variance, mean ``mu``), whose median is
    ``exp(mu)`` exactly (``exp`` is monotone, the AR(1) is symmetric about ``mu``)."""
    rng = np.random.default_rng(seed)
    e = rng.standard_normal(n + 200)
    x = lfilter([np.sqrt(1 - PHI ** 2)], [1, -PHI], e)[200:]  # 200 frames of burn-in
    return np.exp(0.3 * (x + mu))


def coverage(block: int | None, seeds: int = 120, n: int = 2000) -> float:
    hits = 0
    for s in range(seeds):
        c = median_ci(ar1_rms(n, s), draws=400, seed=s, block=block)
        hits += c.low <= 1.0 <= c.high
    return hits / seeds


def test_block_bootstrap_covers_the_true_median_where_iid_under_covers():
    # Frames correlated over ~ (1 + φ) / (1 − φ) = 19 frames: an i.i.d. bootstrap counts them
    # as independent and its interval is ~ √19 ≈ 4× too narrow (coverage ≈ 35 %).
    # Measured: block 0.94 (200 seeds, E = 4000; 0.92 at E = 2000), i.i.d. 0.41-0.47.
    block = coverage(None, seeds=200, n=4000)
    iid = coverage(1, seeds=60)
    assert 0.90 <= block <= 0.99, block
    assert iid < 0.6, iid


def test_interval_shrinks_as_one_over_root_e():
    w = {n: np.mean([median_ci(ar1_rms(n, s), draws=400, seed=s).width for s in range(8)])
         for n in (2000, 8000)}
    assert w[2000] / w[8000] == pytest.approx(2.0, rel=0.2)


def test_block_length_follows_the_politis_white_rule():
    # AR(1): b = 6^(1/3) (φ / (1 − φ²))^(2/3) N^(1/3) = 64.6 at N = 2000; white noise: 1.
    b = np.mean([block_length(np.log(ar1_rms(2000, s))) for s in range(10)])
    assert b == pytest.approx(6 ** (1 / 3) * (PHI / (1 - PHI ** 2)) ** (2 / 3) * 2000 ** (1 / 3),
                              rel=0.3)
    assert block_length(np.random.default_rng(0).standard_normal(5000)) <= 2
    assert block_length(np.full(100, 3.0)) == 1
    assert block_length(np.log(ar1_rms(300, 0))) <= 300 / 3  # the cap: at least 3 blocks


def test_order_statistic_quantiles_equal_sorting_every_resample():
    x = ar1_rms(1001, 4)
    probs = [0.025, 0.5, 0.975]
    got = order_stat_quantiles(x, 37, 300, np.random.default_rng(1), probs, [500])[0]
    idx = block_indices(x.size, 37, 300, np.random.default_rng(1), circular=True)
    want = np.quantile(np.median(x[idx], axis=1), probs, method="inverted_cdf")
    np.testing.assert_array_equal(got, want)


def test_circular_blocks_draw_every_frame_equally():
    idx = block_indices(100, 30, 2000, np.random.default_rng(0), circular=True)
    counts = np.bincount(idx.ravel(), minlength=100)
    assert counts.min() > 0.85 * counts.mean()  # moving blocks would starve the ends
    moving = np.bincount(block_indices(100, 30, 2000, np.random.default_rng(0)).ravel(),
                         minlength=100)
    assert moving[0] < 0.2 * moving.mean()


def test_paired_difference_of_identical_series_is_zero_and_an_offset_is_not():
    a = ar1_rms(3000, 1)
    same = median_difference(a, a.copy(), paired=True, draws=300, seed=0)
    assert same.difference == 0 and same.low == 0 and same.high == 0 and same.contains_zero
    # 2 % worse on every frame: far below the width of either interval, yet the paired
    # difference is clear (the frames' fluctuation is common to both and cancels).
    b = a * 1.02
    d = median_difference(b, a, paired=True, draws=300, seed=0)
    assert d.low > 0
    ca, cb = median_ci(a, draws=300), median_ci(b, draws=300)
    assert ca.high > cb.low  # the two intervals overlap: comparing them could not tell
    unpaired = median_difference(b, a, paired=False, draws=300, seed=0)
    assert unpaired.low < 0 < unpaired.high


def test_seeded_and_recorded():
    a = ar1_rms(2000, 2)
    assert median_ci(a, seed=3) == median_ci(a, seed=3)
    assert median_ci(a, seed=3) != median_ci(a, seed=4)
    c = median_ci(a, seed=3, draws=200)
    assert c.as_dict()["seed"] == 3 and c.as_dict()["draws"] == 200
    assert c.low <= c.median <= c.high


def test_bad_levels_and_draws_are_one_line_errors():
    with pytest.raises(TTError, match="between 0 and 1"):
        median_ci(np.ones(10), level=95)
    from telemetry_tools.control.bootstrap import check_draws

    with pytest.raises(TTError, match="at least 100"):
        check_draws(10)
    with pytest.raises(TTError, match="no evaluation frames"):
        median_ci(np.array([]))


def grid_of(series: dict, ls=(100,), ns=(1, 2, 3)):
    from telemetry_tools.search.compare import cell_intervals
    from telemetry_tools.search.space import Cell, SearchSpace

    space = SearchSpace(ls, ns)
    cells = [Cell(lv, nv, 1.0) for lv in ls for nv in ns]
    return cells, cell_intervals(space, cells, [series[(c.l, c.n)] for c in cells],
                                 draws=300, seed=0)


def test_cells_with_identical_series_are_indistinguishable_and_an_offset_is_not():
    a = ar1_rms(3000, 5)
    cells, got = grid_of({(100, 1): a * 1.5, (100, 2): a, (100, 3): a.copy()})
    ind = dict(zip([c.n for c in cells], got["indistinguishable"], strict=True))
    assert ind == {1: False, 2: True, 3: True}
    assert got["vs_best_paired"].all()
    assert got["vs_best_lo_nm"][2] == 0 and got["vs_best_hi_nm"][2] == 0
    assert (got["median_lo_nm"] <= np.median([a * 1.5, a, a], axis=1)).all()


def test_cells_of_another_l_are_compared_on_their_own_frames():
    # Same l: paired; another l (other frames): independent intervals, wider.
    a, b = ar1_rms(3000, 6), ar1_rms(3000, 7)
    k = np.median(a) / np.median(b)
    series = {(100, 1): a, (100, 2): a * 1.01, (200, 1): b * k * 1.01, (200, 2): b * k * 3}
    cells, got = grid_of(series, ls=(100, 200), ns=(1, 2))
    by = {(c.l, c.n): i for i, c in enumerate(cells)}
    assert got["vs_best_paired"][by[(100, 2)]] and not got["vs_best_paired"][by[(200, 1)]]
    assert not got["indistinguishable"][by[(100, 2)]]  # 1 % on the same frames: resolved
    assert got["indistinguishable"][by[(200, 1)]]  # 1 % on other frames: within the noise
    assert not got["indistinguishable"][by[(200, 2)]]


def test_grid_reports_intervals_and_marks_cells(tmp_path):
    from telemetry_tools import api
    from telemetry_tools.playback.telemetry import Telemetry
    from telemetry_tools.sinks.tables import read_table

    # A stream EOF predicts: frozen flow of a smooth random field on a line of 24 points.
    rng = np.random.default_rng(0)
    f = np.convolve(rng.standard_normal(9000 + 64), np.hanning(15), "same")
    X = np.stack([f[t: t + 24] for t in range(9000)])[:, ::-1].astype(np.float32) * 100
    tel = Telemetry.from_array(X, units="nm", rate=1000.0)
    res = api.grid(tel, l="2000,6000", n="1,2,3", out=tmp_path / "g", rrd="")
    df = res.to_pandas()
    for c in ("median_lo_nm", "median_hi_nm", "ci_block", "indistinguishable", "hold_lo_nm"):
        assert c in df
    assert (df["hold_lo_nm"] <= df["hold_nm"]).all() and (df["hold_nm"] <= df["hold_hi_nm"]).all()
    assert (df["median_lo_nm"] <= df["median_nm"]).all()
    assert (df["median_nm"] <= df["median_hi_nm"]).all()
    assert df["indistinguishable"].sum() >= 2  # the optimum and others within the noise
    back, params = read_table(tmp_path / "g.csv")
    assert params["bootstrap"]["seed"] == 0 and params["bootstrap"]["draws"] == 1000
    np.testing.assert_allclose(back["median_hi_nm"], df["median_hi_nm"])
    assert json.loads(json.dumps(res.to_dict()))["cells"][0]["ci_block"] >= 1
    assert (tmp_path / "g.png").stat().st_size > 0
    # the heat map outlines (dashed) every indistinguishable cell but the boxed optimum
    import matplotlib

    matplotlib.use("Agg", force=True)
    ax = res.plot()
    dashed = [p for p in ax.patches if p.get_linestyle() in ("--", "dashed")]
    assert len(dashed) == int(df["indistinguishable"].sum()) - 1
    assert "indistinguishable" in ax.get_title()
    off = api.grid(tel, l="2000,6000", n="1,2,3", ci_draws=0)
    assert "median_lo_nm" not in off.to_pandas()
    assert off.params["bootstrap"]["draws"] == 0


def frozen_line(frames: int = 6000, seed: int = 0) -> np.ndarray:
    """Frozen flow of a smooth random field over 24 points (EOF predicts it well)."""
    rng = np.random.default_rng(seed)
    f = np.convolve(rng.standard_normal(frames + 64), np.hanning(15), "same")
    return np.stack([f[t: t + 24] for t in range(frames)])[:, ::-1].astype(np.float32) * 100


def test_replay_reports_an_interval_on_every_controller_median(tmp_path):
    from telemetry_tools import api
    from telemetry_tools.playback.telemetry import Telemetry
    from telemetry_tools.sinks.text import format_table

    tel = Telemetry.from_array(frozen_line(), units="nm", rate=1000.0)
    res = api.replay(tel, l=4000, n=2, focal=False)
    out = json.loads(json.dumps(res.to_dict()))
    assert out["bootstrap"]["seed"] == 0 and out["bootstrap"]["draws"] == 1000
    for name, c in res.controllers.items():
        ci = c.median_ci
        assert ci.low <= c.summary["median_rms_nm"] <= ci.high
        assert out["controllers"][name]["median_ci_nm"] == [ci.low, ci.high]
        assert out["controllers"][name]["ci_block_frames"] == ci.block
        # the interval of the integrator covers its own (settled) frames
        assert ci == median_ci(c.rms_nm, seed=0)
    assert "95 % CI" in format_table(res) and "seed 0" in format_table(res)
    off = api.replay(tel, l=4000, n=2, focal=False, ci_draws=0)
    assert all(c.median_ci is None for c in off.controllers.values())
    assert "median_ci_nm" not in off.to_dict()["controllers"]["eof"]
    assert "95 % CI" not in format_table(off)


def test_cli_refuses_too_few_draws_in_one_line_before_reading(tmp_path):
    import subprocess
    import sys

    x = tmp_path / "x.npy"
    np.save(x, frozen_line(3000))
    p = subprocess.run([sys.executable, "-m", "telemetry_tools", "replay", str(x), "--l", "2000",
                        "--n", "2", "--ci-draws", "10", "--rrd", "", "--quiet"],
                       capture_output=True, text=True)
    assert p.returncode == 1 and p.stderr.count("\n") == 1, p.stderr
    assert p.stderr.startswith("tt replay: error: --ci-draws") and "at least 100" in p.stderr


def test_anneal_best_cell_has_the_interval_the_grid_gives_it():
    from telemetry_tools import api
    from telemetry_tools.playback.telemetry import Telemetry

    tel = Telemetry.from_array(frozen_line(), units="nm", rate=1000.0)
    g = api.grid(tel, l="2000,4000", n="1,2,3").to_pandas()
    res = api.anneal(tel, l="2000,4000", n="1,2,3", steps=15, seed=1)
    b = res.best
    row = g[(g["l"] == b["l"]) & (g["n"] == b["n"])].iloc[0]
    assert b["median_ci_nm"] == pytest.approx([row["median_lo_nm"], row["median_hi_nm"]],
                                              rel=1e-9)
    assert res.params["bootstrap"]["seed"] == 0
    assert "median_ci_nm" not in api.anneal(tel, l="2000,4000", n="1,2,3", steps=15, seed=1,
                                            ci_draws=0).best


def _value_medians(x: np.ndarray, block: int, draws: int, rng: np.random.Generator
                   ) -> np.ndarray:
    """The resampled medians by gathering the float32 values themselves (the reference)."""
    from telemetry_tools.control.bootstrap import _CHUNK

    v32 = np.asarray(x, dtype=np.float32)
    E = v32.size
    k = -(-E // block)
    kth = [(E - 1) // 2, E // 2]
    w = np.lib.stride_tricks.sliding_window_view(np.concatenate([v32, v32[:block - 1]]), block)
    out = np.empty(draws)
    step = max(1, _CHUNK // max(1, k * block))
    for s in range(0, draws, step):
        d = min(step, draws - s)
        v = w[rng.integers(0, E, size=(d, k))].reshape(d, k * block)[:, :E]
        v.partition(kth, axis=1)
        out[s:s + d] = 0.5 * (v[:, kth[0]].astype(np.float64) + v[:, kth[1]])
    return out


@pytest.mark.parametrize("E,block", [(2000, 1), (2001, 37), (999, 999)])
def test_resampled_medians_by_rank_equal_the_values_bit_for_bit(E, block):
    from telemetry_tools.control.bootstrap import resampled_medians

    a = ar1_rms(E, 5)
    b = np.round(ar1_rms(E, 6), 2)  # many ties
    got = resampled_medians([a, b], block, 300, np.random.default_rng(7))
    rng = np.random.default_rng(7)
    # paired: both series share each chunk's draws
    ref = np.stack([_value_medians(a, block, 300, np.random.default_rng(7)),
                    _value_medians(b, block, 300, np.random.default_rng(7))])
    np.testing.assert_array_equal(got[0], ref[0])
    np.testing.assert_array_equal(got[1], ref[1])
    one = resampled_medians(b, block, 300, rng)
    np.testing.assert_array_equal(one, ref[1])
