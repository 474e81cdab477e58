"""Grids over many logs on Dask distributed (``tt sweep``).

The unit of work is a *task*: either a whole grid on one log (``split = "log"``: one streaming
pass, the least total work) or one training length ``l`` of one log (``split = "l"``: a large
grid on a single log spreads over the workers). A per-``l`` task needs the lag covariances of
its training window, and gets them one of two ways (``covariances``):

- ``"ship"``: one task per log streams the log once, exactly as ``tt grid`` does, and hands the
  sums of each ``l`` checkpoint (``(n_max + lag)·m²`` float64) to that ``l``'s scoring task, which
  may run on another worker: the sums travel between workers;
- ``"recompute"``: each ``l`` task streams its own training window on its worker (more
  arithmetic in all: ``Σ l`` frames instead of ``max l``, nothing but small results travel).

:func:`choose_covariances` picks by size from the measured transfer rate and accumulation speed
(``benchmarks/bench_sweep.py`` measures both and the break-even ``l``).

Every finished cell is written at once, atomically, as one small JSON file in the results
folder, so an interrupted sweep resumes (``resume=True``) without redoing a finished cell. A log
that fails (damaged, too short…) becomes rows with its error; the rest goes on. Workers return
plain JSON text; nothing read back from the results folder is ever unpickled.

Scenario TOML files are simulated first (one task each) into ``<folder>/logs/``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.progress import ProgressArg

# Measured by benchmarks/bench_sweep.py on the shared 2-core machine (under load, load average
# ≈ 12): lag sums of 16-84 MB moved between two local worker processes at 300-770 MB/s, and one
# BLAS thread accumulated them at 12-26 GFLOP/s; break-even l = 4 flops / rate ≈ 270.
SHIP_BYTES_PER_S = 3.0e8
ACCUMULATE_FLOPS = 2.0e10
# The ship strategy keeps every checkpoint's sums of a log in one worker until they are scored.
SHIP_MEMORY_LIMIT = 2.0e9

CONDITIONS = ("source", "r0_m", "wind_ms", "noise_nm", "rate_hz")
TABLE_COLUMNS = ("log", "path", *CONDITIONS, "l", "n", "alpha", "lag", "start", "eval",
                 "median_nm", "mean_nm", "p90_nm", "hold_nm", "seconds", "error")


@dataclass(frozen=True)
class SweepSpec:
    """What to compute on every log (plain values: it travels to workers and into JSON)."""

    l: tuple[int, ...]  # noqa: E741
    n: tuple[int, ...]
    alpha: tuple[float, ...] | None = None  # None: replay's default for the log's units
    lag: int | None = None
    eval: int | None = None
    start: int | None = None
    channel: str | None = None
    space: str = "actuator"
    blas_threads: int = 1

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k in ("l", "n", "alpha"):
            if d[k] is not None:
                d[k] = list(d[k])
        return d


@dataclass
class SweepItem:
    """One input: a log, or a scenario TOML simulated into ``log``."""

    key: str
    source: str
    kind: str  # "log" | "scenario"
    log: str

    def as_dict(self) -> dict[str, str]:
        return asdict(self)


def item_key(path: str | os.PathLike[str]) -> str:
    """A stable name for an input: its stem and a hash of its absolute path."""
    p = Path(path)
    h = hashlib.sha1(str(p.resolve()).encode()).hexdigest()[:8]
    return f"{p.stem}-{h}"


def fingerprint(path: str) -> str:
    """What identifies an input's content: a scenario's SHA-256, a log's size and mtime."""
    p = Path(path)
    try:
        if p.suffix.lower() == ".toml":
            return hashlib.sha256(p.read_bytes()).hexdigest()
        st = p.stat()
        return f"{st.st_size}:{st.st_mtime_ns}"
    except OSError:
        return "missing"


def make_items(sources: Sequence[str], folder: Path) -> list[SweepItem]:
    """Inputs to items; scenario TOML files get a log path inside ``folder/logs``."""
    items, seen = [], set()
    for s in sources:
        p = Path(s)
        key = item_key(p)
        if key in seen:
            raise TTError(f"{s} is given twice; list each log once")
        seen.add(key)
        if p.suffix.lower() == ".toml":
            if not p.exists():
                raise TTError(f"scenario {s} does not exist; give a path to a TOML file")
            items.append(SweepItem(key, str(p.resolve()), "scenario",
                                   str((folder / "logs" / f"{key}.mcap").resolve())))
        else:
            # A missing or damaged log is reported in the table, not fatal to the sweep.
            items.append(SweepItem(key, str(p.resolve()), "log", str(p.resolve())))
    if not items:
        raise TTError("give at least one log or scenario TOML to sweep")
    return items


# -- conditions -----------------------------------------------------------------------------------

def _float(v: Any) -> float:
    try:
        x = json.loads(v) if isinstance(v, str) else v
        if isinstance(x, list):
            x = x[0] if len(x) == 1 else math.nan
        return float(x)
    except (TypeError, ValueError, json.JSONDecodeError):
        return math.nan


def log_conditions(metadata: dict[str, dict[str, str]]) -> dict[str, Any]:
    """The log's observing conditions from its metadata: ``source``, ``r0_m`` (at 500 nm),
    ``wind_ms`` (turbulence-weighted ``(Σ w v^{5/3})^{3/5}`` over the layers), ``noise_nm``
    (bench slope noise), ``rate_hz``; NaN where the log does not say (listed in
    ``assumed``)."""
    tt = metadata.get("telemetry_tools", {})
    atm = metadata.get("atmosphere", {})
    bench = metadata.get("bench", {})
    out: dict[str, Any] = {"source": tt.get("source", ""), "r0_m": _float(tt.get("r0_m")),
                           "wind_ms": math.nan,
                           "noise_nm": _float(tt.get("noise_nm", bench.get("noise_nm"))),
                           "rate_hz": _float(tt.get("rate_hz"))}
    if not math.isfinite(out["r0_m"]):
        out["r0_m"] = _float(atm.get("r0_m"))
    toml_text = tt.get("scenario_toml")
    if toml_text:
        try:
            from telemetry_tools.scenarios.frozen_flow import load_scenario

            sc = load_scenario(toml_text)
            w = np.array([r ** (-5.0 / 3.0) for r in sc.r0_layers])
            v = np.array([abs(float(layer.speed)) for layer in sc.layers])
            out["wind_ms"] = float((np.sum(w * v ** (5.0 / 3.0)) / np.sum(w)) ** 0.6)
            if not math.isfinite(out["r0_m"]):
                out["r0_m"] = float(sc.r0_total)
        except Exception:  # a bench scenario or an older text: the wind stays unknown
            pass
    if not math.isfinite(out["wind_ms"]):
        out["wind_ms"] = _float(atm.get("wind_speed_ms"))
    out["assumed"] = ",".join(k for k in CONDITIONS[1:]
                              if not math.isfinite(out[k]))
    return out


# -- worker side ----------------------------------------------------------------------------------

_LOADED: dict[tuple, Any] = {}


def _loaded(log: str, spec: SweepSpec) -> tuple[Any, dict[str, Any]]:
    """The log's EOF scorer over the whole space and its conditions, cached per process
    (a worker scoring several ``l`` of one log reads it once)."""
    st = os.stat(log)
    key = (log, st.st_mtime_ns, st.st_size, json.dumps(spec.as_dict(), sort_keys=True))
    if key not in _LOADED:
        from telemetry_tools.api import scorer as eof_scorer
        from telemetry_tools.log.reader import LogReader

        scorer = eof_scorer(log, l=spec.l, n=spec.n, alpha=spec.alpha, lag=spec.lag,
                            eval_frames=spec.eval, start=spec.start, channel=spec.channel,
                            space=spec.space, keep_series=False)  # no bar in a worker
        cond = log_conditions(LogReader(log).metadata)
        _LOADED.clear()  # one log at a time: frames can be large
        _LOADED[key] = (scorer, cond)
    return _LOADED[key]


def _blas(spec: SweepSpec) -> Any:
    # threadpoolctl limits only the BLAS libraries already loaded: load scipy's first. (On the
    # shared 2-core machine, 2 OpenBLAS threads under load ran a grid 6x slower than 1.)
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=spec.blas_threads, user_api="blas")


def _error_text(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return text if isinstance(exc, TTError) else f"{type(exc).__name__}: {text}"


def _rows(scorer: Any, l: int, got: dict[tuple[float, int], np.ndarray],  # noqa: E741
          seconds: float) -> list[dict[str, Any]]:
    from telemetry_tools.control.metrics import summary

    sp = scorer.split
    hold = float(np.median(scorer.hold_rms(l)))
    rows = []
    for (a, n), r in sorted(got.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        s = summary(r)
        rows.append({"l": int(l), "n": int(n), "alpha": float(a), "lag": sp.lag,
                     "start": sp.start, "eval": int(s["frames"]),
                     "median_nm": float(s["median_rms_nm"]), "mean_nm": float(s["mean_rms_nm"]),
                     "p90_nm": float(s["p90_rms_nm"]), "hold_nm": hold,
                     "seconds": seconds / max(len(got), 1)})
    return rows


def _want(scorer: Any, cells: Sequence[tuple[int, int]] | None) -> dict[float, list[int]]:
    """alpha -> ns wanted, from ``(i_n, i_alpha)`` pairs (None: all)."""
    sp = scorer.space
    pairs = cells if cells is not None else [(j, k) for j in range(len(sp.n))
                                             for k in range(len(sp.alpha))]
    want: dict[float, list[int]] = {}
    for j, k in pairs:
        want.setdefault(sp.alpha[k], []).append(sp.n[j])
    return {a: sorted(set(v)) for a, v in want.items()}


def _result(rows: list[dict[str, Any]] | None = None, error: str | None = None,
            cond: dict[str, Any] | None = None, **extra: Any) -> str:
    from telemetry_tools.serialize import jsonable

    return json.dumps(jsonable({"rows": rows or [], "error": error, "conditions": cond or {},
                                **extra}))


def ingest_task(item: dict[str, str], progress: ProgressArg = None) -> str:
    """Simulate a scenario TOML into ``item["log"]`` (kept if already there: a resumed sweep)."""
    try:
        out = Path(item["log"])
        if out.exists():  # simulated by an earlier run: keep it only if the TOML is the same
            from telemetry_tools.log.reader import LogReader

            text = Path(item["source"]).read_text(encoding="utf-8")
            have = LogReader(str(out)).metadata.get("telemetry_tools", {})
            if have.get("source_sha256") != hashlib.sha256(text.encode("utf-8")).hexdigest():
                out.unlink()
        if not out.exists():
            from telemetry_tools.errors import TTError
            from telemetry_tools.importers.dispatch import ingest_source

            out.parent.mkdir(parents=True, exist_ok=True)
            try:
                ingest_source(item["source"], out)
            except TTError as exc:
                return _result(error=str(exc))
        return _result()
    except Exception as exc:  # reported in the table; the sweep goes on
        return _result(error=_error_text(exc))


def grid_task(log: str, spec: SweepSpec, ingest: str | None = None) -> str:
    """The whole grid of one log (``split = "log"``): exactly ``tt grid``."""
    if ingest is not None and json.loads(ingest)["error"]:
        return ingest
    try:
        from telemetry_tools.search.grid import run_grid

        with _blas(spec):
            scorer, cond = _loaded(log, spec)
            scorer._engine = None  # a fresh streaming pass
            res = run_grid(scorer)
        rows = res.frame.to_dict(orient="records")
        return _result(rows, cond=cond, params=res.params)
    except Exception as exc:
        return _result(error=_error_text(exc))


def _stream(scorer: Any, checkpoints: Sequence[int]) -> Any:
    """Yield the lag sums of each checkpoint, streaming exactly as ``EOFScorer`` does."""
    from telemetry_tools.control.covariance import LagCovariances

    x = scorer.frames
    ls = sorted(checkpoints)
    acc = LagCovariances(x.shape[1], scorer.n_max, scorer.lag, checkpoints=ls)
    a = scorer.split.start - scorer.n_max + 1
    b = scorer.split.start + ls[-1] + scorer.lag
    for s in range(a, b, 4096):
        yield from acc.update(x[s:min(s + 4096, b)])


def sums_task(log: str, spec: SweepSpec, ls: Sequence[int],
              ingest: str | None = None) -> list[Any]:
    """``split = "l"``, ``covariances = "ship"``: one pass; the sums of each ``l`` (plain
    arrays) or the error text."""
    if ingest is not None and json.loads(ingest)["error"]:
        return [json.loads(ingest)["error"]] * len(ls)
    try:
        with _blas(spec):
            scorer, _ = _loaded(log, spec)
            t0 = time.perf_counter()
            out = []
            for snap in _stream(scorer, ls):
                t1 = time.perf_counter()
                out.append((snap.S, snap.head, snap.tail, int(snap.l), t1 - t0))
                t0 = t1
        return out
    except Exception as exc:
        return [_error_text(exc)] * len(ls)


def l_task(log: str, spec: SweepSpec, l: int, cells: Sequence[tuple[int, int]] | None,  # noqa: E741
           sums: Any = None, ingest: str | None = None) -> str:
    """The cells of one ``l`` (``(i_n, i_alpha)`` pairs, None: all) with shipped sums, or with
    sums recomputed here when ``sums`` is None."""
    if ingest is not None and json.loads(ingest)["error"]:
        return ingest
    if isinstance(sums, str):
        return _result(error=sums)
    try:
        with _blas(spec):
            scorer, cond = _loaded(log, spec)
            t0 = time.perf_counter()
            if sums is None:
                (snap,) = list(_stream(scorer, [l]))
                acc_s = time.perf_counter() - t0
            else:
                from telemetry_tools.control.covariance import LagSums

                S, head, tail, ls, acc_s = sums
                snap = LagSums(S, head, tail, int(ls), scorer.n_max, scorer.lag)
            want = _want(scorer, cells)
            t1 = time.perf_counter()
            got = scorer._score_sums(snap, l, sorted(want), want)
            rows = _rows(scorer, l, got, acc_s + time.perf_counter() - t1)
        return _result(rows, cond=cond)
    except Exception as exc:
        return _result(error=_error_text(exc))


def pick(items: list[Any], k: int) -> Any:
    """``items[k]`` (a task of its own so each ``l`` ships only its own sums)."""
    return items[k]


# -- choosing the split ---------------------------------------------------------------------------

def choose_covariances(m: int, n_max: int, lag: int, ls: Sequence[int],
                       ship_rate: float = SHIP_BYTES_PER_S, flops: float = ACCUMULATE_FLOPS,
                       memory_limit: float = SHIP_MEMORY_LIMIT) -> tuple[str, dict[str, float]]:
    """``"ship"`` or ``"recompute"`` for a log of ``m`` points and the training lengths ``ls``.

    Shipping one ``l``'s sums moves ``8 (K+1) m²`` bytes (``K = n_max - 1 + lag``); recomputing
    them costs ``2 (K+1) m² (l + K)`` flops. Per ``l`` shipping wins when
    ``l > 4 flops / ship_rate`` (the break-even ``l``); summed over the grid, ship when it
    moves less time than it saves, and when every checkpoint's sums fit ``memory_limit``.
    """
    K = n_max - 1 + lag
    size = 8.0 * (K + 1) * m * m
    ship_s = size / ship_rate * len(ls)
    # Recomputing repeats the pass up to every l but the largest (that one is needed anyway).
    extra_s = sum(2.0 * (K + 1) * m * m * (int(v) + K) for v in ls) / flops
    extra_s -= 2.0 * (K + 1) * m * m * (max(ls) + K) / flops
    info = {"bytes_per_l": size, "ship_s": ship_s, "recompute_extra_s": extra_s,
            "break_even_l": 4.0 * flops / ship_rate, "ship_memory": size * len(ls)}
    if size * len(ls) > memory_limit:
        return "recompute", info
    return ("ship" if ship_s < extra_s else "recompute"), info


# -- the driver -----------------------------------------------------------------------------------

def cell_name(l: int, n: int, k_alpha: int) -> str:  # noqa: E741
    return f"l{int(l)}_n{int(n)}_a{int(k_alpha)}.json"


@dataclass
class SweepResult:
    """The sweep's table (one row per log × cell, or one error row per failed log), the
    per-log optimum table and what ran."""

    table: Any
    optima: Any
    params: dict[str, Any]
    computed: int = 0
    reused: int = 0
    tasks: list[dict[str, Any]] = field(default_factory=list)


class ResultsFolder:
    """One JSON file per finished cell: ``<folder>/<log key>/l…_n…_a….json`` (atomic), plus
    ``sweep.json`` (what the sweep computes, to refuse resuming a different one)."""

    def __init__(self, folder: str | os.PathLike[str], spec: SweepSpec,
                 items: Sequence[SweepItem], resume: bool, force: bool) -> None:
        self.path = Path(folder)
        self.spec = spec
        prints = {i.key: fingerprint(i.source) for i in items}
        meta = {"spec": spec.as_dict(), "items": [i.as_dict() for i in items],
                "fingerprints": prints}
        head = self.path / "sweep.json"
        if head.exists():
            old = json.loads(head.read_text(encoding="utf-8"))
            if resume:
                if old.get("spec") != meta["spec"]:
                    raise TTError(f"{self.path} holds a sweep with other settings "
                                  f"({old.get('spec')}); resume with the same --l/--n/--alpha/"
                                  "--lag/--eval/--start or choose another -o")
                for i in items:  # finished cells of an input that changed since are stale
                    was = old.get("fingerprints", {}).get(i.key)
                    if was is not None and was != prints[i.key] and self.done(i.key):
                        raise TTError(f"{i.source} changed since this sweep started; remove "
                                      f"{self.path / i.key} to recompute it, or use --force")
                meta["fingerprints"] = {**old.get("fingerprints", {}), **prints}
            elif not force:
                raise TTError(f"{self.path} holds a sweep already; pass --resume to continue "
                              "it or --force to start over")
            else:
                self._clear()
        elif resume and self.path.exists() and any(self.path.iterdir()):
            raise TTError(f"{self.path} is not a sweep's results folder; choose another -o")
        self.path.mkdir(parents=True, exist_ok=True)
        self._write(head, meta)

    def _clear(self) -> None:
        for f in self.path.glob("*/l*_n*_a*.json"):
            f.unlink()

    @staticmethod
    def _write(path: Path, obj: Any) -> None:
        from telemetry_tools.fileio import atomic_output
        from telemetry_tools.serialize import jsonable

        with atomic_output(path, force=True) as fh:
            fh.write(json.dumps(jsonable(obj), sort_keys=True).encode())

    def done(self, key: str) -> dict[str, dict[str, Any]]:
        """Finished cells of a log: file name -> row."""
        d = self.path / key
        out = {}
        if d.is_dir():
            for f in d.glob("l*_n*_a*.json"):
                out[f.name] = json.loads(f.read_text(encoding="utf-8"))
        return out

    def save(self, key: str, row: dict[str, Any], k_alpha: int) -> None:
        d = self.path / key
        d.mkdir(exist_ok=True)
        self._write(d / cell_name(row["l"], row["n"], k_alpha), row)


def run_sweep(sources: Sequence[str], spec: SweepSpec, client: Any, folder: str | Path,
              split: str = "auto", covariances: str = "auto", resume: bool = False,
              force: bool = False, progress: ProgressArg = None,
              on_result: Callable[[int], None] | None = None) -> SweepResult:
    """Run the sweep of ``spec`` over ``sources`` on a Dask ``client``; see the module docs.

    ``on_result(landed)`` is called after each finished task (tests use it to kill a worker).
    """
    from distributed import as_completed

    from telemetry_tools.progress import track

    if split not in ("auto", "log", "l"):
        raise TTError(f"--split {split!r}: use auto, log or l")
    if covariances not in ("auto", "ship", "recompute"):
        raise TTError(f"--covariances {covariances!r}: use auto, ship or recompute")
    folder = Path(folder)
    items = make_items(sources, folder)
    store = ResultsFolder(folder, spec, items, resume, force)
    t_start = time.perf_counter()
    workers = max(len(client.scheduler_info().get("workers", {})), 1)
    if split == "auto":
        # Whole logs are the least work; split by l only when logs alone cannot fill the workers.
        split = "log" if len(items) >= 2 * workers else "l"
    n_alpha = None if spec.alpha is None else len(spec.alpha)
    per_l = len(spec.n) * (n_alpha or 1)
    total = len(items) * len(spec.l) * per_l

    results: dict[str, dict[str, Any]] = {i.key: {"rows": {}, "error": None, "cond": {}}
                                          for i in items}
    reused = 0
    futures: dict[Any, tuple[SweepItem, int | None]] = {}
    ingests: dict[str, Any] = {}
    choices: list[dict[str, Any]] = []
    # Cell files are named by the alpha's index on the axis (one alpha, index 0, when the
    # default alpha depends on each log's units).
    alpha_index = {} if spec.alpha is None else {float(a): k for k, a in enumerate(spec.alpha)}
    # Task keys name the log (readable on the dashboard) and this run (two sweeps may share a
    # cluster).
    run = os.urandom(4).hex()

    for it in items:
        done = store.done(it.key)
        for name, row in done.items():
            results[it.key]["rows"][name] = row
        reused += len(done)
        missing_by_l: dict[int, list[tuple[int, int]]] = {}
        for lv in spec.l:
            for j, nv in enumerate(spec.n):
                for k in range(n_alpha or 1):
                    if cell_name(lv, nv, k) not in done:
                        missing_by_l.setdefault(lv, []).append((j, k))
        if not missing_by_l:
            continue
        ing = None
        if it.kind == "scenario":
            ing = ingests[it.key] = client.submit(ingest_task, it.as_dict(),
                                                  key=f"ingest-{it.key}-{run}", pure=False)
        if split == "log" and not done:  # a partly finished log resumes by l, below
            fut = client.submit(grid_task, it.log, spec, ing, key=f"grid-{it.key}-{run}",
                                pure=False)
            futures[fut] = (it, None)
            choices.append({"log": it.key, "split": "log"})
            continue
        mode = covariances
        if mode == "auto":
            mode = _auto_mode(it, spec)
        choices.append({"log": it.key, "split": "l", "covariances": mode})
        ls = sorted(missing_by_l)
        sums = None
        if mode == "ship":
            sums = client.submit(sums_task, it.log, spec, ls, ing, key=f"sums-{it.key}-{run}",
                                 pure=False)
        for i, lv in enumerate(ls):
            cells = None if len(missing_by_l[lv]) == per_l else missing_by_l[lv]
            s_i = None if sums is None else client.submit(
                pick, sums, i, key=f"sums-{it.key}-l{lv}-{run}", pure=False)
            fut = client.submit(l_task, it.log, spec, lv, cells, s_i, ing,
                                key=f"l-{it.key}-l{lv}-{run}", pure=False)
            futures[fut] = (it, lv)

    computed = 0
    with track(progress, total, "sweep", "cells") as bar:
        bar.update(reused)
        landed = 0
        for fut in as_completed(list(futures)):
            it, lv = futures[fut]
            res = json.loads(fut.result())
            entry = results[it.key]
            if res["error"]:
                entry["error"] = res["error"]
                # The failed cells count as handled, so the bar still ends at the total.
                bar.update(per_l * (len(spec.l) if lv is None else 1))
            else:
                entry["cond"] = res["conditions"]
                for row in res["rows"]:
                    k = alpha_index.get(float(row["alpha"]), 0)
                    store.save(it.key, row, k)
                    entry["rows"][cell_name(row["l"], row["n"], k)] = row
                    computed += 1
                    bar.update(1)
            landed += 1
            if on_result is not None:
                on_result(landed)
    for it in items:  # conditions of a log whose cells were all reused
        if not results[it.key]["cond"] and results[it.key]["error"] is None:
            try:
                from telemetry_tools.log.reader import LogReader

                results[it.key]["cond"] = log_conditions(LogReader(it.log).metadata)
            except Exception as exc:
                results[it.key]["error"] = _error_text(exc)
    table, optima = _tables(items, results, spec)
    params = {"spec": spec.as_dict(), "items": [i.as_dict() for i in items], "split": split,
              "choices": choices, "workers": workers, "cells_computed": computed,
              "cells_reused": reused, "seconds": time.perf_counter() - t_start,
              "results_folder": str(folder)}
    return SweepResult(table, optima, params, computed, reused, choices)


def _auto_mode(it: SweepItem, spec: SweepSpec) -> str:
    """Ship or recompute for one log, from its size (points per frame) and the grid."""
    try:
        from telemetry_tools.log.reader import LogReader
        from telemetry_tools.playback.telemetry import default_channel, log_lag

        r = LogReader(it.log)
        ch = spec.channel or default_channel(r)
        m = _points(r, ch)
        lag = spec.lag if spec.lag is not None else log_lag(r.metadata)
        return choose_covariances(m, max(spec.n), lag, spec.l)[0]
    except Exception:
        return "ship"  # a scenario not simulated yet, or a log that will report its own error


def _points(reader: Any, channel: str) -> int:
    info = reader.channels[channel]
    if info.kind == "image":
        try:
            return int(reader.array_attachment("pupil_mask.npy").sum())
        except Exception:
            return int(np.prod(info.shape))
    return int(np.prod(info.shape))


def _tables(items: Sequence[SweepItem], results: dict[str, dict[str, Any]],
            spec: SweepSpec) -> tuple[Any, Any]:
    import pandas as pd

    rows, best = [], []
    for it in items:
        e = results[it.key]
        cond = {k: e["cond"].get(k, math.nan) for k in CONDITIONS}
        base = {"log": it.key, "path": it.source, **cond}
        cells = sorted(e["rows"].values(), key=lambda r: (r["l"], r["n"], r["alpha"]))
        for r in cells:
            rows.append({**base, **{k: r.get(k) for k in TABLE_COLUMNS if k in r},
                         "error": ""})
        if e["error"]:
            rows.append({**base, "error": e["error"]})
        if cells:
            b = min(cells, key=lambda r: r["median_nm"])
            best.append({**base, "l": b["l"], "n": b["n"], "alpha": b["alpha"],
                         "median_nm": b["median_nm"], "hold_nm": b["hold_nm"],
                         "cells": len(cells), "error": e["error"] or ""})
        else:
            best.append({**base, "cells": 0, "error": e["error"] or "no cell finished"})
    table = pd.DataFrame(rows, columns=list(TABLE_COLUMNS))
    optima = pd.DataFrame(best, columns=["log", "path", *CONDITIONS, "l", "n", "alpha",
                                         "median_nm", "hold_nm", "cells", "error"])
    return table, optima


# -- clusters -------------------------------------------------------------------------------------

def local_cluster(workers: int, dashboard: bool = False) -> Any:
    """An embedded ``LocalCluster`` for one user on one machine: worker processes with one
    thread each, scheduler, workers and (optional) dashboard bound to 127.0.0.1."""
    from distributed import LocalCluster

    return LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                        host="127.0.0.1",
                        dashboard_address="127.0.0.1:0" if dashboard else None,
                        worker_dashboard_address="127.0.0.1:0" if dashboard else None,
                        silence_logs=40)
