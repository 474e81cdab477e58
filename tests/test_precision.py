"""Scoring in float32 (``precision="float32"``): the medians stay within 1e-4 relative of
float64 at the paper's conditioning, the float32 path really runs in float32, and the choice is
a parameter recorded in every output."""

from __future__ import annotations

import json

import numpy as np
import pytest

from telemetry_tools.errors import TTError
from telemetry_tools.search.grid import run_grid
from telemetry_tools.search.scorers import EOFScorer
from telemetry_tools.search.space import SearchSpace

RAD2_NM2 = (500.0 / (2 * np.pi)) ** 2  # 1 rad² at 500 nm: tt replay's and the paper's alpha
LAG, E = 2, 3000
#: l / (m·n_max) = 5.6 at 24 px (the paper's largest cell: 3.3); n = 1…8 makes the grid score
#: by the running scheme (one L⁻¹ h for every n), the paper grid's.
LS, NS = (20000,), tuple(range(1, 9))
#: λ_max(D Dᵀ) / α of the paper's grid (48 px, l = 60 000, n = 10, α = 1 rad²): λ_max =
#: 2.245e14 nm², measured by block power iteration on D (and printed by
#: ``benchmarks/bench_paper_grid.py``). The test's smallest α (1/100 rad²) must be at least
#: as ill-conditioned; at 24 px λ_max is 9.3e12 (1.5e11 / α).
PAPER_KAPPA = 3.5e10
ALPHAS = (RAD2_NM2 / 100, RAD2_NM2)


def paper_frames(n_pix: int, count: int) -> np.ndarray:
    """Valid points (float32 nm, as a log holds them) of the paper scenario (r0 = 15 cm,
    11 m/s, D = 10 m), simulated at ``n_pix`` across."""
    from importlib.resources import files

    from telemetry_tools.optics.pupil import circular_mask
    from telemetry_tools.scenarios.frozen_flow import load_scenario
    from telemetry_tools.sim.frozen_flow import simulate

    sc = load_scenario(files("telemetry_tools.sample_data") / "paper_r0-15cm_v11.toml")
    sc = sc.replace(frames=count, n_pix=n_pix)
    mask = circular_mask(sc.n_pix, sc.obstruction)
    return np.concatenate([blk[:, mask] for blk in simulate(sc)])


@pytest.fixture(scope="module")
def paper24():
    X = paper_frames(24, max(NS) - 1 + max(LS) + LAG + E)
    space = SearchSpace(LS, NS, ALPHAS)
    got = {}
    for p in ("float64", "float32"):
        sc = EOFScorer(X, space, lag=LAG, eval_frames=E, precision=p)
        got[p] = (sc, run_grid(sc, ci_draws=0))
    return X, space, got


def test_float32_medians_within_1e_4_of_float64_at_the_papers_conditioning(paper24):
    from telemetry_tools.control.linalg import largest_from_factor

    X, space, got = paper24
    (sc64, r64), (_sc32, r32) = got["float64"], got["float32"]
    by64 = {s.cell: s for s in r64.scores}
    worst = 0.0
    for s in r32.scores:
        ref = by64[s.cell]
        for stat in ("median", "mean", "p90"):
            rel = abs(getattr(s, stat) - getattr(ref, stat)) / getattr(ref, stat)
            assert rel < 1e-4, (s.cell, stat, rel)
            worst = max(worst, rel)
    assert worst > 0.0  # float32 really ran (it cannot be bit-equal to float64)
    # the filters are good ones (EOF far below holding the frame), so the residual the
    # float32 error is set against is as small as in the paper's grid (optimum 2.85 nm vs
    # 24 nm held)
    opt = r64.optimum
    hold = float(np.median(sc64.hold_rms(opt["l"])))
    assert opt["median_nm"] * 5 < hold
    # conditioning at least the paper's: the last filters are l = 20 000, alpha = 1 rad²
    ff = sc64.last_filters_
    assert ff.l == max(LS) and ff.alpha_ == pytest.approx(RAD2_NM2)
    lam = largest_from_factor(ff.L, ff.alpha_)
    assert lam / min(ALPHAS) > PAPER_KAPPA


def test_float32_path_computes_in_float32(paper24):
    """Evidence without timing: the work arrays the solve and projections ran on are float32,
    and the per-frame series differ from float64 (by round-off of the float32 kind)."""
    X, space, got = paper24
    (sc64, r64), (sc32, r32) = got["float64"], got["float32"]
    ws = sc32._workspace
    for name in ("factor32", "projection32", "histories32", "product32"):
        assert ws[name].dtype == np.float32, name
    assert ws["residual"].dtype == np.float64  # residuals against float64 targets
    # the float64 check of the first CHECK_FRAMES frames passed: no fallback
    assert sc32.describe()["float64_fallback"] == [] and not sc32.warnings_
    assert sc32.last_filters_.precision_used_ == "float32"
    assert sc32.last_filters_.float32_check_["deviation"] < 5e-5
    assert "factor32" not in sc64._workspace and "histories32" not in sc64._workspace
    assert sc64._workspace["histories"].dtype == np.float64
    by64 = {s.cell: s for s in r64.scores}
    for s in r32.scores:
        d = np.abs(s.rms - by64[s.cell].rms) / by64[s.cell].rms
        assert 0 < d.max() < 1e-3  # float32 round-off, not float64's (≈ 1e-12)
    assert sc32.describe()["precision"] == "float32"
    assert sc64.describe()["precision"] == "float64"


def test_filters_scheme_in_float32_matches_running_scheme(paper24):
    """Both scoring schemes take the precision; each float32 result within 1e-4 of float64."""
    X, space, got = paper24
    ff = got["float64"][0].last_filters_
    t0 = got["float64"][0].split.start + ff.l
    out = {}
    for p in ("float64", "float32"):
        ff.precision = p
        for scheme in ("running", "filters"):
            out[(p, scheme)] = ff.residual_rms(X, t0, 2000, [1, 3], scheme=scheme)
    ff.precision = "float64"
    for n in (1, 3):
        ref = np.median(out[("float64", "running")][n])
        assert np.median(out[("float64", "filters")][n]) == pytest.approx(ref, rel=1e-9)
        for scheme in ("running", "filters"):
            r = out[("float32", scheme)][n]
            assert np.median(r) == pytest.approx(ref, rel=1e-4)
            assert not np.array_equal(r, out[("float64", scheme)][n])


def test_trsm_blocked_float32():
    from telemetry_tools.control.linalg import cholesky_blocked, trsm_blocked

    rng = np.random.default_rng(3)
    N, r = 700, 130
    A = rng.standard_normal((N, N)) / np.sqrt(N)
    L = np.asfortranarray(np.tril(A) + 2 * np.eye(N))
    B = rng.standard_normal((N, r))
    ref = np.linalg.solve(np.tril(L), B)
    for trans in (False, True):
        ref = np.linalg.solve(np.tril(L).T if trans else np.tril(L), B)
        for block in (64, 1000):
            X = trsm_blocked(np.asfortranarray(L, dtype=np.float32),
                             np.array(B, dtype=np.float32, order="F"), trans, block)
            assert X.dtype == np.float32
            assert np.abs(X - ref).max() / np.abs(ref).max() < 1e-5
    with pytest.raises(ValueError, match="one precision"):
        trsm_blocked(L, np.array(B, dtype=np.float32, order="F"))
    with pytest.raises(ValueError, match="float64"):
        cholesky_blocked(np.asfortranarray(np.eye(4, dtype=np.float32)))


def test_precision_is_checked_and_recorded(tmp_path):
    import telemetry_tools as tt
    from telemetry_tools.control.filters import check_precision

    with pytest.raises(TTError, match="precision must be 'float32' or 'float64'"):
        check_precision("float16")
    X = paper_frames(12, 1400)
    tel = tt.Telemetry.from_array(X, rate=1000.0)
    with pytest.raises(TTError, match="precision"):
        tt.grid(tel, l="600,1000", n="1:2", lag=2, precision="half")
    res = tt.grid(tel, l="600,1000", n="1:2", lag=2, ci_draws=0, out=tmp_path / "g")
    assert res.params["precision"] == "float32"  # the grid's default
    first = (tmp_path / "g.csv").read_text().splitlines()[0]
    assert json.loads(first.split(":", 1)[1])["precision"] == "float32"
    r64 = tt.grid(tel, l="600,1000", n="1:2", lag=2, ci_draws=0, precision="float64")
    assert r64.params["precision"] == "float64"
    np.testing.assert_allclose(res.frame["median_nm"], r64.frame["median_nm"], rtol=1e-4)
    # the default scorer (sweeps, tune) stays float64; a rolling grid records float64
    assert tt.scorer(tel, l="600,1000", n="1:2", lag=2).describe()["precision"] == "float64"
    roll = tt.grid(tel, l="600,1000", n="1", lag=2, ci_draws=0, retrain_every="400",
                   precision="float32")
    assert roll.params["precision"] == "float64"
    an = tt.anneal(tel, l="600,1000", n="1:2", lag=2, steps=3, ci_draws=0)
    assert an.params["precision"] == "float32"


def test_near_exact_predictions_fall_back_to_float64():
    """Residuals at float32 round-off of the data (a process a filter predicts exactly): the
    check on the first frames fails, the cells are scored in float64 (equal to a float64
    grid), and the output says so."""
    import telemetry_tools as tt

    rng = np.random.default_rng(5)
    t = np.arange(2600)[:, None]
    A, B = rng.standard_normal((2, 1, 24)) * 100.0
    X = (A * np.sin(0.05 * t) + B * np.cos(0.05 * t)).astype(np.float32)  # rank-2 in time
    tel = tt.Telemetry.from_array(X, rate=1000.0)
    kw = dict(l="800,1500", n="1:3", alpha=1e-6, lag=2, ci_draws=0)
    r32 = tt.grid(tel, **kw, precision="float32")
    r64 = tt.grid(tel, **kw, precision="float64")
    assert r32.params["precision"] == "float32"
    assert r32.params["float64_fallback"] == [[800, 1e-6], [1500, 1e-6]]
    assert any("scored in float64" in w for w in r32.params["warnings"])
    np.testing.assert_array_equal(r32.frame["median_nm"], r64.frame["median_nm"])
    assert r64.optimum["median_nm"] < 1e-6 * float(np.median(np.abs(X)))  # near exact
