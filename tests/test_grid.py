"""Grids: range parsing, the fit check, results tables, figures, recordings, and every EOF cell
equal to a single-cell fit and to ``replay``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from telemetry_tools.errors import TTError
from telemetry_tools.playback.split import grid_split
from telemetry_tools.search.grid import parse_range, run_grid, space_from_args
from telemetry_tools.search.scorers import CachingScorer, FunctionScorer, TableScorer
from telemetry_tools.search.space import Cell, SearchSpace

# -- ranges ---------------------------------------------------------------------------------------


def test_parse_range_forms():
    assert parse_range("5000:60000:12") == tuple(range(5000, 60001, 5000))
    assert parse_range("1:10", name="n") == tuple(range(1, 11))
    assert parse_range("3") == (3,)
    assert parse_range("1,2,5,8", name="n") == (1, 2, 5, 8)
    assert parse_range("100:200:3") == (100, 150, 200)
    # rounding of linspace to whole frames
    assert parse_range("1000:2000:4") == (1000, 1333, 1667, 2000)
    a = parse_range("0.1:1000:5", integer=False, name="alpha", minimum=0)
    np.testing.assert_allclose(a, [0.1, 1, 10, 100, 1000], rtol=1e-12)
    assert parse_range("0,1,6333.0", integer=False, name="alpha", minimum=0) == (0.0, 1.0, 6333.0)
    assert parse_range("7:7:1") == (7,)


@pytest.mark.parametrize("text, kw, needle", [
    ("", {}, "empty"),
    ("   ", {}, "empty"),
    ("60000:5000:12", {}, "reversed"),
    ("10:1", {"name": "n"}, "reversed"),
    ("5,3", {"name": "n"}, "not strictly increasing"),
    ("3,3", {"name": "n"}, "not strictly increasing"),
    ("1:3:10", {"name": "n"}, "repeats values"),
    ("1:10:0", {}, "count must be >= 1"),
    ("1:10:1", {}, "1 value"),
    ("0:10", {"name": "n"}, "below 1"),
    ("1.5:4", {"name": "n"}, "whole number"),
    ("a:b", {}, "not a number"),
    ("1:2:3:4", {}, "start:stop"),
    ("1,,2", {}, "empty item"),
    ("0.1:10", {"integer": False, "name": "alpha", "minimum": 0}, "needs a count"),
    ("-1", {"integer": False, "name": "alpha", "minimum": 0}, ">= 0"),
])
def test_parse_range_errors_are_one_line(text, kw, needle):
    with pytest.raises(TTError) as e:
        parse_range(text, **kw)
    msg = str(e.value)
    assert needle in msg and "\n" not in msg


def test_space_validation():
    s = space_from_args("5000:60000:12", "1:10", "1")
    assert s.shape == (12, 10, 1) and s.size == 120
    assert s.cells()[0] == Cell(5000, 1, 1.0) and s.cells()[-1] == Cell(60000, 10, 1.0)
    assert s.index_of(Cell(35000, 4, 1.0)) == (6, 3, 0)
    with pytest.raises(TTError, match="not on the grid"):
        s.index_of(Cell(35001, 4, 1.0))
    with pytest.raises(TTError, match="empty"):
        SearchSpace((), (1,))
    with pytest.raises(TTError, match="increasing"):
        SearchSpace((2, 1), (1,))


def test_largest_cell_must_fit():
    space = SearchSpace((5000, 60000), (1, 10))
    sp = grid_split(70000, space, lag=2)
    assert sp.start == 9 and sp.eval == 70000 - 9 - 60000 - 2
    assert sp.last_frame(60000) == 70000
    with pytest.raises(TTError) as e:
        grid_split(60005, space, lag=2)
    assert "largest l that fits is 59993" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(TTError) as e:
        grid_split(70000, space, lag=2, eval_frames=10000)
    # 70000 - 9 - 2 - 10000
    assert "largest l that fits is 59989" in str(e.value)
    with pytest.raises(TTError, match="--start"):
        grid_split(70000, space, lag=2, start=3)


# -- grid on a synthetic objective, tables, figures, recordings --------------------------------------

def synthetic_result():
    space = SearchSpace((1000, 2000, 4000, 8000), (1, 2, 3, 5, 8))
    def f(c):
        return 2.0 + 40.0 / np.sqrt(c.l) * c.n + 3.0 / c.n
    sc = FunctionScorer(space, f)
    return run_grid(sc), f


def test_run_grid_rows_and_optimum():
    res, f = synthetic_result()
    df = res.frame
    assert len(df) == 20
    assert list(df.columns[:3]) == ["l", "n", "alpha"]
    for row in df.itertuples():
        assert row.median_nm == pytest.approx(f(Cell(row.l, row.n, row.alpha)))
    vals = {(c.l, c.n): f(c) for c in res.space.cells()}
    best = min(vals, key=vals.get)
    assert (res.optimum["l"], res.optimum["n"]) == best
    tab = res.median_table()
    assert tab.shape == (4, 5)
    assert tab.loc[best[0], best[1]] == pytest.approx(vals[best])
    # the table scorer built from the frame gives the same optimum
    ts = TableScorer.from_frame(df)
    assert ts.optimum()[0] == Cell(*best, 1.0)
    np.testing.assert_array_equal(ts.median, res.array("median_nm"))


def test_table_scorer_rejects_incomplete_grids():
    res, _ = synthetic_result()
    with pytest.raises(TTError, match="covers 19 of the 20"):
        TableScorer.from_frame(res.frame.iloc[1:])
    with pytest.raises(TTError, match="twice"):
        import pandas as pd
        TableScorer.from_frame(pd.concat([res.frame, res.frame.iloc[:1]]))
    with pytest.raises(TTError, match="lacks columns"):
        TableScorer.from_frame(res.frame.drop(columns=["median_nm"]))


def test_tables_round_trip_with_parameters(tmp_path):
    from telemetry_tools.sinks.tables import read_table, write_csv, write_parquet, write_table

    res, _ = synthetic_result()
    params = {"log": "x.mcap", "lag": np.int64(2), "alpha": np.float64(6332.57),
              "l": np.array([1, 2]), "nan": float("nan"), "_private": 1}
    for name, writer in (("g.csv", write_csv), ("g.parquet", write_parquet)):
        path = tmp_path / name
        writer(res.frame, path, params)
        df, meta = read_table(path)
        assert list(df.columns) == list(res.frame.columns)
        np.testing.assert_array_equal(df["median_nm"].to_numpy(), res.frame["median_nm"])
        np.testing.assert_array_equal(df["l"].to_numpy(), res.frame["l"])
        assert meta == {"log": "x.mcap", "lag": 2, "alpha": 6332.57, "l": [1, 2], "nan": None}
        # never overwritten without force; with force it is
        before = path.read_bytes()
        with pytest.raises(TTError, match="--force"):
            writer(res.frame.iloc[:3], path, params)
        assert path.read_bytes() == before
        writer(res.frame.iloc[:3], path, params, force=True)
        assert len(read_table(path)[0]) == 3
    # plain pandas reads the CSV too (the header is a comment)
    import pandas as pd

    write_table(res.frame, tmp_path / "h.csv", {"a": 1})
    df = pd.read_csv(tmp_path / "h.csv", comment="#")
    np.testing.assert_array_equal(df["p90_nm"].to_numpy(), res.frame["p90_nm"])
    with pytest.raises(TTError, match=".csv or .parquet"):
        write_table(res.frame, tmp_path / "h.txt", {})
    assert not list(tmp_path.glob(".*part*"))  # no temporary files left behind


def _png_size(path):
    import struct

    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_figures_have_the_requested_size(tmp_path):
    from telemetry_tools.search.anneal import anneal, anneal_runs
    from telemetry_tools.sinks.figures import (
        best_so_far_png,
        convergence_png,
        grid_heatmap_png,
        walk_png,
    )

    res, _ = synthetic_result()
    p = grid_heatmap_png(res, tmp_path / "h.png", size=(8, 6), dpi=100)
    assert _png_size(p) == (800, 600)
    with pytest.raises(TTError, match="--force"):
        grid_heatmap_png(res, tmp_path / "h.png")
    table = TableScorer.from_frame(res.frame)
    run = anneal(table, steps=30, temp=10.0, step_size=2, seed=1)
    v = res.array()[:, :, 0]
    assert _png_size(walk_png(v, res.space.l, res.space.n, run, tmp_path / "w.png",
                              size=(14, 6), dpi=50)) == (700, 300)
    multi = anneal_runs(table, runs=5, steps=30, temp=10.0, step_size=2, seed=1)
    assert _png_size(best_so_far_png(multi.best_so_far, tmp_path / "b.png",
                                     optimum=multi.optimum_score)) == (1000, 450)
    assert _png_size(best_so_far_png(run.best_so_far, tmp_path / "b1.png")) == (1000, 450)
    assert _png_size(convergence_png(multi.best_so_far, multi.optimum_score,
                                     tmp_path / "c.png")) == (800, 500)
    # the heat map is not blank: it has many distinct colours
    import matplotlib.image as mpimg

    img = mpimg.imread(tmp_path / "h.png")
    assert len(np.unique(img.reshape(-1, img.shape[-1]), axis=0)) > 50


def rrd_entities(path):
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for c in RrdReader(path).stream().to_chunks():
        rows[c.entity_path] = rows.get(c.entity_path, 0) + c.num_rows
    return rows


def test_grid_recording_verifies_and_holds_the_cells(tmp_path):
    from telemetry_tools.search.anneal import anneal
    from telemetry_tools.search.scorers import CellScore
    from telemetry_tools.sinks.rerun import rrd_recording
    from telemetry_tools.sinks.rerun_search import log_anneal, log_grid, search_blueprint

    res, _ = synthetic_result()
    # give every cell a per-frame series, as the EOF scorer does
    res.scores = [CellScore(s.cell, s.median, s.mean, s.p90, 0.0, np.full(50, s.median))
                  for s in res.scores]
    path = tmp_path / "g.rrd"
    run = anneal(TableScorer.from_frame(res.frame), steps=20, temp=5.0, step_size=2, seed=0)
    with rrd_recording(path, "tt_grid", {"x": 1}, blueprint=search_blueprint(anneal=True)) as rec:
        log_grid(rec, res)
        log_anneal(rec, run)
    env = dict(os.environ, RERUN_ANALYTICS="off")
    p = subprocess.run(["rerun", "rrd", "verify", str(path)], capture_output=True, text=True,
                       env=env)
    assert p.returncode == 0, p.stderr
    rows = rrd_entities(path)
    assert {"/params", "/grid/median_nm", "/grid/heatmap", "/grid/heatmap/optimum"} <= set(rows)
    assert rows["/cells/l8000/n3"] == 50
    assert sum(1 for k in rows if k.startswith("/cells/")) == 20
    assert rows["/grid/by_n/n5"] >= 4
    assert rows["/anneal/scores/best_nm"] >= 21  # nm, apart from the counts and fractions
    assert rows["/anneal/builds"] >= 21 and rows["/anneal/accepted"] >= 21
    # the tensor holds the l × n medians, with its dimension names
    from rerun.chunk import RrdReader

    tensors = [c.to_record_batch().column("Tensor:data").to_pylist()[0][0]
               for c in RrdReader(path).stream().to_chunks()
               if c.entity_path == "/grid/median_nm"]
    assert len(tensors) == 1
    t = tensors[0]
    assert t["shape"] == [4, 5] and t["names"] == ["l", "n"]
    np.testing.assert_array_equal(np.reshape(t["buffer"], (4, 5)), res.array()[:, :, 0])


# -- EOF cells: shared-work grid == single-cell fit == replay ------------------------------------

def frozen_frames(T: int = 2400, side: int = 6, speed: float = 0.41, seed: int = 1) -> np.ndarray:
    """(T, side²) float32 OPD (nm): a smooth random screen translated ``speed`` px per frame."""
    rng = np.random.default_rng(seed)
    L = side + int(np.ceil(speed * T)) + 4
    k = np.fft.rfftfreq(4 * L)
    # von Kármán-like amplitude spectrum with an outer scale of ~ the aperture
    amp = (k ** 2 + (1.0 / side) ** 2) ** (-11 / 12)
    amp[0] = 0.0
    rows = []
    for _ in range(side):
        c = amp * (rng.standard_normal(len(k)) + 1j * rng.standard_normal(len(k)))
        rows.append(np.fft.irfft(c)[:L])
    screen = np.array(rows)
    x = np.arange(side)
    out = np.empty((T, side * side))
    for t in range(T):
        pos = x + speed * t
        i = np.floor(pos).astype(int)
        f = pos - i
        out[t] = (screen[:, i] * (1 - f) + screen[:, i + 1] * f).ravel()
    # piston removed, ~50 nm RMS, 0.3 nm of measurement noise (keeps D Dᵀ reasonably conditioned)
    out -= out.mean(axis=1, keepdims=True)
    out *= 50.0 / out.std()
    out += rng.normal(0.0, 0.3, out.shape)
    return out.astype(np.float32)


def naive_cell(X, l, n, alpha, lag, start, E):  # noqa: E741
    """The paper's formula for one cell, forming D: F = P Dᵀ (D Dᵀ + αI)⁻¹, then score."""
    from scipy.linalg import cho_factor, cho_solve

    from telemetry_tools.control.covariance import history_matrix
    from telemetry_tools.control.metrics import rms

    x = X.astype(np.float64)
    D = history_matrix(x, n, start, start + l)
    P = x[start + lag:start + l + lag].T
    G = D @ D.T + alpha * np.eye(D.shape[0])
    F = cho_solve(cho_factor(G), D @ P.T).T
    H = history_matrix(x, n, start + l, start + l + E)
    truth = x[start + l + lag:start + l + lag + E]
    return rms(truth - (F @ H).T)


EOF_SPACE = SearchSpace((300, 700, 1500), (1, 2, 4), (10.0, 6333.0))


@pytest.fixture(scope="module")
def eof_grid():
    from telemetry_tools.search.scorers import EOFScorer

    X = frozen_frames()
    sc = EOFScorer(X, EOF_SPACE, lag=2)
    return X, sc, run_grid(sc)


def test_every_grid_cell_equals_the_single_cell_formula(eof_grid):
    X, sc, res = eof_grid
    start, E = sc.split.start, sc.split.eval
    assert start == 3 and E == len(X) - 3 - 1500 - 2
    assert len(res.scores) == EOF_SPACE.size
    for s in res.scores:
        c = s.cell
        ref = naive_cell(X, c.l, c.n, c.alpha, 2, start, E)
        np.testing.assert_allclose(s.rms, ref, rtol=1e-6)
        assert s.median == pytest.approx(np.median(ref), rel=1e-6)
        assert s.p90 == pytest.approx(np.percentile(ref, 90), rel=1e-6)
    # the hold column is "no prediction" on each cell's own evaluation frames
    from telemetry_tools.control.metrics import rms

    for row in res.frame.itertuples():
        a = start + row.l
        ref = np.median(rms(X[a + 2:a + 2 + E].astype(np.float64) - X[a:a + E]))
        assert row.hold_nm == pytest.approx(ref, rel=1e-12)
    # frozen flow: EOF beats holding the last frame by a wide margin, and a second frame of
    # history (the wind's direction) helps at every l
    hold = np.median(np.sqrt(np.var(X[start + 1500 + 2:].astype(float)
                                    - X[start + 1500:-2].astype(float), axis=1)))
    assert res.optimum["median_nm"] * 3 < hold
    med = res.array("median_nm")
    assert np.all(med[:, 1, :] < med[:, 0, :])


def test_single_cell_path_equals_grid_path(eof_grid):
    """Annealing asks for cells one at a time (stored checkpoints); same numbers as the grid."""
    from telemetry_tools.search.scorers import EOFScorer

    X, sc, res = eof_grid
    lazy = CachingScorer(EOFScorer(X, EOF_SPACE, lag=2))
    by_cell = {s.cell: s for s in res.scores}
    for c in (Cell(700, 2, 6333.0), Cell(1500, 4, 10.0), Cell(300, 1, 10.0),
              Cell(700, 2, 6333.0)):
        got = lazy.evaluate([c])[0]
        np.testing.assert_allclose(got.rms, by_cell[c].rms, rtol=1e-9)
    assert lazy.builds == 3 and lazy.calls == 4


def test_grid_cells_equal_replay(eof_grid):
    from telemetry_tools.playback.engine import replay
    from telemetry_tools.playback.telemetry import Telemetry

    X, sc, res = eof_grid
    fr = np.arange(len(X), dtype=np.int64)
    tel = Telemetry(X=X, frames=fr, times_ns=fr * 1_000_000, mask=None, rate=1000.0,
                    units="nm", channel="/test", path="memory")
    by_cell = {s.cell: s for s in res.scores}
    for c in (Cell(300, 4, 10.0), Cell(1500, 2, 6333.0), Cell(700, 1, 6333.0)):
        r = replay(tel, l=c.l, n=c.n, alpha=c.alpha, lag=2, start=sc.split.start,
                   eval_frames=sc.split.eval, baselines=())
        np.testing.assert_allclose(by_cell[c].rms, r.controllers["eof"].rms_nm, rtol=1e-6)


def test_interrupted_recording_leaves_one_line_and_no_file(tmp_path):
    """Ctrl-C inside a recording: no file, and rerun adds nothing to stderr (it warned about
    dropping the unread stream under tt's one-line message)."""
    code = f"""
import numpy as np, rerun as rr
from telemetry_tools.sinks.rerun import rrd_recording
try:
    with rrd_recording({str(tmp_path / 'x.rrd')!r}, "t", {{"a": 1}}) as rec:
        for i in range(50):
            rec.set_time("frame", sequence=i)
            rec.log("m", rr.Image(np.zeros((64, 64), np.float32)))
        raise KeyboardInterrupt
except KeyboardInterrupt:
    print("interrupted")
"""
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "interrupted", r.stderr
    assert r.stderr == "", r.stderr
    assert list(tmp_path.iterdir()) == []
