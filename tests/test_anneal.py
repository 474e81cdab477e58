"""Simulated annealing on the discrete grid: moves, Metropolis rule, caching, convergence."""

from __future__ import annotations

import math

import numpy as np
import pytest

from telemetry_tools.errors import TTError
from telemetry_tools.search.anneal import (
    Annealer,
    accept,
    anneal,
    anneal_runs,
    check_anneal_params,
    convergence,
)
from telemetry_tools.search.scorers import CachingScorer, FunctionScorer, TableScorer
from telemetry_tools.search.space import Cell, SearchSpace

L_VALUES = tuple(range(5000, 65000, 5000))  # 12 values
N_VALUES = tuple(range(1, 11))  # 10 values
SPACE = SearchSpace(L_VALUES, N_VALUES)
GLOBAL = (10, 3)  # index of the global minimum


def bowl(i: np.ndarray | int, j: np.ndarray | int) -> np.ndarray | float:
    """A bowl centred on GLOBAL plus a ripple that makes several local minima (nm)."""
    i = np.asarray(i, float)
    j = np.asarray(j, float)
    base = 0.15 * ((i - GLOBAL[0]) ** 2 + 1.5 * (j - GLOBAL[1]) ** 2)
    ripple = 2.0 * (1 - np.cos(2 * np.pi * (i - GLOBAL[0]) / 4)) \
        + 1.5 * (1 - np.cos(2 * np.pi * (j - GLOBAL[1]) / 3))
    return 5.0 + base + ripple


def bowl_cell(c: Cell) -> float:
    return float(bowl(SPACE.l.index(c.l), SPACE.n.index(c.n)))


def bowl_table() -> TableScorer:
    ii, jj = np.meshgrid(range(12), range(10), indexing="ij")
    return TableScorer(SPACE, bowl(ii, jj)[:, :, None])


def local_minima(values: np.ndarray) -> list[tuple[int, int]]:
    """Cells lower than all 8 neighbours."""
    out = []
    for i in range(values.shape[0]):
        for j in range(values.shape[1]):
            nb = values[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2]
            if values[i, j] == nb.min() and np.sum(nb == nb.min()) == 1:
                out.append((i, j))
    return out


def test_bowl_has_local_minima_and_one_global():
    ii, jj = np.meshgrid(range(12), range(10), indexing="ij")
    v = bowl(ii, jj)
    mins = local_minima(v)
    assert len(mins) >= 4  # a real trap for a greedy walk
    assert np.unravel_index(np.argmin(v), v.shape) == GLOBAL
    # second best is clearly worse than the global one (> 0.1 nm)
    assert np.sort(v.ravel())[1] - v.min() > 0.1


# A larger bowl with ripples (40 × 30 cells): here random search with 400 samples finds the
# minimum about a quarter of the time, so finding it reliably says the walk descends.
BIG = SearchSpace(tuple(range(100, 4100, 100)), tuple(range(1, 31)))
BIG_MIN = (31, 9)


def big_bowl(i, j):
    i = np.asarray(i, float)
    j = np.asarray(j, float)
    return (5.0 + 0.02 * ((i - BIG_MIN[0]) ** 2 + 1.5 * (j - BIG_MIN[1]) ** 2)
            + (1 - np.cos(2 * np.pi * (i - BIG_MIN[0]) / 5))
            + (1 - np.cos(2 * np.pi * (j - BIG_MIN[1]) / 4)))


def big_table() -> TableScorer:
    ii, jj = np.meshgrid(range(40), range(30), indexing="ij")
    return TableScorer(BIG, big_bowl(ii, jj)[:, :, None])


def test_seeded_runs_find_the_global_minimum():
    table = big_table()
    assert len(local_minima(table.median[:, :, 0])) >= 10
    assert table.optimum() == (BIG.cell_at((*BIG_MIN, 0)), 5.0)
    scorer = FunctionScorer(BIG, lambda c: float(big_bowl(BIG.l.index(c.l), BIG.n.index(c.n))))
    cache = CachingScorer(scorer)
    runs = [anneal(cache, steps=400, temp=119.0, step_size=5, seed=s) for s in range(40)]
    exact = np.mean([r.best == BIG.cell_at((*BIG_MIN, 0)) for r in runs])
    assert exact >= 0.85
    # the misses end in a nearby local minimum, not anywhere
    assert max(r.best_score for r in runs) < 6.0
    # each distinct cell was computed once, however many walks visited it
    assert scorer.evaluations == cache.builds < BIG.size
    assert cache.calls == 40 * 401
    # the same seeds without the Metropolis descent do much worse: a walk at infinite
    # temperature (accept everything) and a greedy unit-step descent (accept only improvements)
    hot = anneal_runs(table, runs=40, steps=400, temp=1e12, step_size=5, seed=0)
    greedy = anneal_runs(table, runs=40, steps=400, temp=1e-12, step_size=1, seed=0)
    assert hot.convergence()["exact"].iloc[-1] < 0.5
    assert greedy.convergence()["exact"].iloc[-1] < 0.2


def test_metropolis_hand_cases():
    # improvement: always accepted whatever u is
    assert accept(-1.0, 1.0, 0.999999) == (True, 1.0)
    # a tie: exp(0) = 1 > any u in [0, 1)
    assert accept(0.0, 0.5, 0.999999)[0] is True
    # diff = 2 nm at the first step of T = 119: exp(-2/119) = 0.983333...
    ok, m = accept(2.0, 119.0, 0.98)
    assert m == pytest.approx(math.exp(-2 / 119), rel=1e-15)
    assert m == pytest.approx(0.98333, abs=1e-5)
    assert ok is True
    assert accept(2.0, 119.0, 0.99)[0] is False
    # late in the run (i = 399, t = 119/400 = 0.2975): a 1 nm worse cell is exp(-400/119) = 0.034689
    ok, m = accept(1.0, 119.0 / 400, 0.03)
    assert m == pytest.approx(0.034689, abs=1e-6)
    assert ok is True
    assert accept(1.0, 119.0 / 400, 0.04)[0] is False
    # 10 nm worse late in the run is essentially never accepted
    assert accept(10.0, 119.0 / 400, 1e-12)[0] is False


def test_walk_follows_the_rule_step_by_step():
    table = bowl_table()
    run = anneal(table, steps=300, temp=30.0, step_size=3, seed=7)
    walk = run.walk
    assert walk[0].step == 0 and walk[0].accepted
    n_acc_worse = n_rej = 0
    for prev, w in zip(walk, walk[1:], strict=False):
        t = 30.0 / w.step  # step k is iteration i = k - 1: T / (i + 1)
        assert w.temperature == pytest.approx(t)
        assert w.diff == pytest.approx(w.score - prev.current_score)
        expect = w.diff < 0 or w.u < math.exp(-w.diff / t)
        assert w.accepted == expect
        assert w.current == (w.cell if expect else prev.current)
        assert w.best_score == min(prev.best_score, w.score)
        assert w.score == pytest.approx(float(table.median[w.index]))
        n_acc_worse += expect and w.diff > 0
        n_rej += not expect
    # the walk exercised both branches of the rule
    assert n_acc_worse > 5 and n_rej > 5
    df = run.frame()
    assert len(df) == 301
    assert (df["best_nm"].diff().dropna() <= 0).all()


@pytest.mark.parametrize("start", [(0, 0), (11, 9), (5, 0), (6, 5)])
def test_moves_are_integers_within_step_and_clipped(start):
    table = bowl_table()
    s = 4
    a = Annealer(table, temp=1.0, step_size=s, seed=3, start=SPACE.cell_at((*start, 0)))
    cands = np.array([a.propose() for _ in range(4000)])
    assert cands.dtype.kind == "i"
    d = cands - np.array([*start, 0])
    assert np.all(np.abs(d[:, :2]) <= s)
    assert np.all(d[:, 2] == 0)  # single alpha: no move on that axis
    assert np.all((d != 0).any(axis=1))  # never the current cell
    assert np.all(cands[:, 0] >= 0) and np.all(cands[:, 0] <= 11)
    assert np.all(cands[:, 1] >= 0) and np.all(cands[:, 1] <= 9)
    reachable = {(i, j) for i in range(max(start[0] - s, 0), min(start[0] + s, 11) + 1)
                 for j in range(max(start[1] - s, 0), min(start[1] + s, 9) + 1)} - {start}
    assert {tuple(c[:2]) for c in cands} == reachable
    if start == (0, 0):
        # clipping piles the negative moves onto the edge. Of the 81 moves (di, dj) in
        # [-4, 4]², the 25 with di <= 0 and dj <= 0 clip back onto (0, 0) and are redrawn; of the
        # other 56, the 5 × 4 with di <= 0 < dj land on i = 0: P = 20/56, against 4/24 for a
        # uniform pick among the 24 reachable cells.
        assert np.mean(cands[:, 0] == 0) == pytest.approx(20 / 56, abs=0.03)
        assert np.mean((cands[:, 0] == 4) & (cands[:, 1] == 4)) == pytest.approx(1 / 56, abs=0.01)


def test_three_axes_move_on_alpha_too():
    space = SearchSpace((100, 200, 300), (1, 2), (0.1, 1.0, 10.0, 100.0))
    sc = FunctionScorer(space, lambda c: c.l / 100 + c.n + abs(math.log10(c.alpha) - 1))
    a = Annealer(sc, temp=1.0, step_size=2, seed=0)
    cands = np.array([a.propose() for _ in range(2000)])
    assert set(cands[:, 2]) == {0, 1, 2, 3}
    run = anneal(sc, steps=200, temp=1.0, step_size=2, seed=0)
    assert run.best == Cell(100, 1, 10.0)


def test_caching_counts_distinct_builds():
    calls = []
    sc = FunctionScorer(SPACE, lambda c: calls.append(c) or bowl_cell(c))
    cache = CachingScorer(sc)
    run = anneal(cache, steps=200, temp=119.0, step_size=5, seed=11)
    distinct = {w.cell for w in run.walk}
    assert len(calls) == len(distinct) == cache.builds == run.builds
    assert len(set(calls)) == len(calls)  # nothing built twice
    assert cache.calls == 201
    # a second walk on the same cache only builds cells the first did not visit
    run2 = anneal(cache, steps=200, temp=119.0, step_size=5, seed=12)
    new = {w.cell for w in run2.walk} - distinct
    assert cache.builds == len(distinct) + len(new)
    # per-walk builds are counted from the walk itself
    assert run2.builds == len({w.cell for w in run2.walk})
    assert sum(w.new_build for w in run2.walk) == run2.builds
    # batch with repeats builds each distinct cell once
    sc2 = FunctionScorer(SPACE, bowl_cell)
    c2 = CachingScorer(sc2)
    cells = [SPACE.cell_at((1, 1, 0))] * 5 + [SPACE.cell_at((2, 2, 0))] * 3
    out = c2.evaluate(cells)
    assert sc2.evaluations == 2 and c2.builds == 2 and c2.calls == 8
    assert [o.median for o in out] == [bowl(1, 1)] * 5 + [bowl(2, 2)] * 3


def test_seed_reproducible_and_runs_are_seed_offsets():
    table = bowl_table()
    a = anneal(table, steps=100, temp=119.0, step_size=5, seed=42).frame()
    b = anneal(table, steps=100, temp=119.0, step_size=5, seed=42).frame()
    assert a.equals(b)
    multi = anneal_runs(table, runs=3, steps=100, temp=119.0, step_size=5, seed=42)
    assert multi.runs[1].frame().equals(
        anneal(table, steps=100, temp=119.0, step_size=5, seed=43).frame())
    c = anneal(table, steps=100, temp=119.0, step_size=5, seed=43).frame()
    assert not a[["l", "n"]].equals(c[["l", "n"]])


def test_convergence_table_on_bowl():
    multi = anneal_runs(bowl_table(), runs=200, steps=400, temp=119.0, step_size=5, seed=0)
    assert multi.optimum_known and multi.optimum == SPACE.cell_at((*GLOBAL, 0))
    conv = multi.convergence(tol=0.1)
    assert list(conv["step"]) == [1, 2, 5, 10, 20, 50, 100, 200, 400]
    w = conv["within_tol"].to_numpy()
    e = conv["exact"].to_numpy()
    assert np.all(np.diff(w) >= 0) and np.all(np.diff(e) >= 0)
    assert np.all(e <= w)
    assert w[0] < 0.2  # one random cell of 120 is rarely the best
    # the 12 × 10 bowl's second-best cell is 2 nm off, so within 0.1 nm means exact here
    assert np.array_equal(w, e)
    assert e[-1] >= 0.9
    assert e[4] < e[-1]  # it takes steps, not luck
    # direct recomputation of one entry
    b = multi.best_so_far
    assert w[3] == pytest.approx(np.mean(b[:, 10] <= multi.optimum_score + 0.1))
    first = multi.first_within(0.1)
    assert np.mean(first >= 0) == pytest.approx(e[-1])
    assert np.all(first <= 400)
    assert np.all(b[np.arange(200), np.where(first >= 0, first, 0)][first >= 0]
                  <= multi.optimum_score + 0.1)
    assert conv["mean_builds"].iloc[-1] <= SPACE.size


def test_table_fast_path_equals_scorer_path():
    table = bowl_table()
    fn = FunctionScorer(SPACE, bowl_cell)
    builds = 0
    for seed in (0, 5):
        ra = anneal(table, steps=150, temp=119.0, step_size=5, seed=seed)
        rb = anneal(fn, steps=150, temp=119.0, step_size=5, seed=seed)
        assert ra.frame().equals(rb.frame())
        builds += rb.builds
    assert fn.evaluations == builds  # one fresh cache per walk: each cell computed once per walk


def test_convergence_function_hand_case():
    b = np.array([[3.0, 2.0, 1.05, 1.0], [3.0, 3.0, 1.2, 1.2]])
    df = convergence(b, 1.0, 0.1, at=(0, 1, 2, 3, 9))
    assert list(df["step"]) == [0, 1, 2, 3]
    assert list(df["within_tol"]) == [0.0, 0.0, 0.5, 0.5]
    assert list(df["exact"]) == [0.0, 0.0, 0.0, 0.5]


def test_unknown_optimum_uses_best_sampled():
    sc = FunctionScorer(SPACE, bowl_cell)
    multi = anneal_runs(sc, runs=2, steps=5, temp=1.0, step_size=1, seed=0)
    assert not multi.optimum_known
    assert multi.optimum_score == min(r.best_score for r in multi.runs)


@pytest.mark.parametrize("kw, flag", [
    ({"steps": 0}, "--steps"), ({"steps": -3}, "--steps"), ({"temp": 0.0}, "--temp"),
    ({"temp": -1.0}, "--temp"), ({"temp": float("nan")}, "--temp"),
    ({"step_size": 0}, "--step-size"), ({"runs": 0}, "--runs"),
    ({"seed": -1}, "--seed"),  # numpy's default_rng raised a ValueError (a traceback)
])
def test_bad_parameters_are_one_line_errors(kw, flag):
    """The library names the Python argument; the command line shows its flag."""
    from telemetry_tools.cli import render_error

    (name,) = kw
    with pytest.raises(TTError) as e:
        check_anneal_params(**kw)
    text = str(e.value)
    assert text.startswith(f"{name} must") and "\n" not in text and "--" not in text
    assert e.value.params == (name,)
    assert render_error(e.value, "anneal").startswith(f"{flag} must")


def test_bad_start_and_single_cell():
    with pytest.raises(TTError, match="not on the grid"):
        Annealer(bowl_table(), start=Cell(5001, 1))
    one = SearchSpace((100,), (1,))
    with pytest.raises(TTError, match="single cell"):
        Annealer(FunctionScorer(one, lambda c: 1.0))
    with pytest.raises(TTError, match="^temp must"):
        anneal(bowl_table(), steps=10, temp=0)
