"""Optuna studies over the ``l × n (× alpha)`` grid, beside the paper's annealing (``tt tune``).

Every trial scores one grid cell through the same :class:`~telemetry_tools.search.scorers.
CachingScorer` that ``tt anneal`` uses, so a cell is built once however often a sampler asks for
it. Parameters: ``i_l`` and ``i_n`` (indices on the grid's axes) and, when the alpha axis has
several positive values, ``alpha`` sampled log-uniformly between its ends and snapped to the
nearest grid value in log (the scored cell is recorded with each trial).

Samplers: ``tpe``, ``cmaes`` (with margin, for integer axes), ``random``, ``gp`` (Optuna's
``GPSampler``, which needs PyTorch) and ``anneal`` (:class:`~telemetry_tools.search.anneal.
Annealer`, its steps recorded as trials). With an RDB storage (``sqlite:///study.db``) the study
survives a kill: a restart loads it, takes the scores of its finished trials into the cache (no
cell is built again) and runs only the trials still missing. An annealing walk is rebuilt from
its seed, so a resumed walk is the uninterrupted one; Optuna samplers continue from the study's
history with seed ``seed + finished trials`` (their random state is not stored).

Optuna is imported inside the functions (an optional extra).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.progress import ProgressArg
from telemetry_tools.search.anneal import Annealer, AnnealRun, WalkStep
from telemetry_tools.search.objectives import objective_of
from telemetry_tools.search.scorers import CachingScorer, CellScore
from telemetry_tools.search.space import SearchSpace

SAMPLERS = ("tpe", "gp", "cmaes", "random", "anneal")


def _optuna() -> Any:
    try:
        import optuna
    except ImportError:
        raise TTError("tt tune needs Optuna: pip install 'telemetry_tools[optuna]'") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def check_storage(url: str | None, allow_server: bool = False) -> str | None:
    """The storage URL to use: ``None`` (in memory), a SQLite file (created here with the user's
    umask, its folder must exist) or, only with ``allow_server``, a database server URL."""
    if url is None:
        return None
    u = urlparse(url)
    scheme = u.scheme.split("+")[0]
    if scheme == "sqlite":
        path = url.split(":///", 1)[1] if ":///" in url else ""
        if not path:
            raise TTError(f"--storage {url!r} has no file; write sqlite:///study.db")
        p = Path(path)
        if not p.parent.exists():
            raise TTError(f"folder {p.parent} of --storage does not exist; create it first")
        if not p.exists():
            # open() honours the umask (0666 & ~umask); SQLite then opens the existing file.
            with open(p, "a", encoding="utf-8"):
                pass
        elif p.is_dir():
            raise TTError(f"--storage {p} is a directory; give a file name")
        return url
    if not scheme:
        raise TTError(f"--storage {url!r} is not a URL; write sqlite:///study.db")
    if not allow_server:
        raise TTError(f"--storage {url!r} points at a database server; pass --server-storage "
                      "to use it (or use a local file: sqlite:///study.db)")
    return url


def make_sampler(name: str, seed: int) -> Any:
    """An Optuna sampler by name (``tpe``, ``cmaes``, ``random``, ``gp``)."""
    optuna = _optuna()
    if name == "tpe":
        return optuna.samplers.TPESampler(seed=seed)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if name == "cmaes":
        try:
            import cmaes  # noqa: F401
        except ImportError:
            raise TTError("the cmaes sampler needs the cmaes package: pip install cmaes"
                          ) from None
        import warnings

        with warnings.catch_warnings():  # with_margin is marked experimental
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return optuna.samplers.CmaEsSampler(seed=seed, with_margin=True,
                                                warn_independent_sampling=False)
    if name == "gp":
        try:
            import torch  # noqa: F401
        except ImportError:
            raise TTError("the gp sampler (Optuna's GPSampler) needs PyTorch: pip install torch "
                          "(CPU wheel ≈ 200 MB); or use tpe, cmaes, random or anneal") from None
        return optuna.samplers.GPSampler(seed=seed)
    raise TTError(f"--sampler {name!r}: use one of {', '.join(SAMPLERS)}")


def snap_alpha(space: SearchSpace, alpha: float) -> int:
    """Index of the grid alpha nearest to ``alpha`` in log."""
    a = np.log(np.asarray(space.alpha))
    return int(np.argmin(np.abs(a - math.log(alpha))))


def _log_alpha(space: SearchSpace) -> bool:
    return len(space.alpha) > 1 and min(space.alpha) > 0


def suggest_cell(trial: Any, space: SearchSpace) -> tuple[int, int, int]:
    """The grid index a trial asks for."""
    i = trial.suggest_int("i_l", 0, len(space.l) - 1) if len(space.l) > 1 else 0
    j = trial.suggest_int("i_n", 0, len(space.n) - 1) if len(space.n) > 1 else 0
    if _log_alpha(space):
        k = snap_alpha(space, trial.suggest_float("alpha", space.alpha[0], space.alpha[-1],
                                                  log=True))
    elif len(space.alpha) > 1:
        k = trial.suggest_int("i_alpha", 0, len(space.alpha) - 1)
    else:
        k = 0
    return (i, j, k)


def _distributions(space: SearchSpace) -> dict[str, Any]:
    optuna = _optuna()
    d: dict[str, Any] = {}
    if len(space.l) > 1:
        d["i_l"] = optuna.distributions.IntDistribution(0, len(space.l) - 1)
    if len(space.n) > 1:
        d["i_n"] = optuna.distributions.IntDistribution(0, len(space.n) - 1)
    if _log_alpha(space):
        d["alpha"] = optuna.distributions.FloatDistribution(space.alpha[0], space.alpha[-1],
                                                            log=True)
    elif len(space.alpha) > 1:
        d["i_alpha"] = optuna.distributions.IntDistribution(0, len(space.alpha) - 1)
    return d


def _params(space: SearchSpace, idx: tuple[int, int, int]) -> dict[str, Any]:
    p: dict[str, Any] = {}
    if len(space.l) > 1:
        p["i_l"] = int(idx[0])
    if len(space.n) > 1:
        p["i_n"] = int(idx[1])
    if _log_alpha(space):
        p["alpha"] = float(space.alpha[idx[2]])
    elif len(space.alpha) > 1:
        p["i_alpha"] = int(idx[2])
    return p


@dataclass
class TuneRun:
    """A finished study: the trials as a walk (``AnnealRun``: ``frame()``, ``best``,
    ``best_so_far``), the study, how many trials were already there, the cache."""

    run: AnnealRun
    study: Any
    resumed_trials: int
    new_trials: int
    cache: CachingScorer
    params: dict[str, Any] = field(default_factory=dict)


def _trial_index(t: Any, space: SearchSpace) -> tuple[int, int, int]:
    return tuple(int(v) for v in t.user_attrs["cell"]["index"])  # type: ignore[return-value]


def _prefill(cache: CachingScorer, trials: list[Any], space: SearchSpace) -> None:
    """Finished trials' scores into the cache: a resumed study builds none of them again."""
    for t in trials:
        cell = space.cell_at(_trial_index(t, space))
        if cell not in cache.cache:
            a = t.user_attrs["cell"]
            cache.cache[cell] = CellScore(cell, float(t.value), float(a["mean_nm"]),
                                          float(a["p90_nm"]))


def _walk(trials: list[Any], space: SearchSpace, seed: int, objective: Any = None) -> AnnealRun:
    """Finished trials in order as a walk (every trial 'accepted'; current = the trial)."""
    steps: list[WalkStep] = []
    best_idx, best = None, math.inf
    seen: set[tuple[int, int, int]] = set()
    prev = math.nan
    for i, t in enumerate(trials):
        idx = _trial_index(t, space)
        cell = space.cell_at(idx)
        v = float(t.value)
        new = idx not in seen
        seen.add(idx)
        if v < best:
            best, best_idx = v, idx
        steps.append(WalkStep(i, idx, cell, v, True, v - prev if i else math.nan, math.nan,
                              math.nan, math.nan, cell, v, space.cell_at(best_idx), best, new,
                              len(seen)))
        prev = v
    return AnnealRun(steps, seed, math.nan, 0, space, objective or objective_of(None))


def _open_study(optuna: Any, storage: str | None, study_name: str, tries: int = 20) -> Any:
    """Create or load the study, retrying while another process sets up the same new file.

    Two processes opening one fresh SQLite file both create Optuna's tables; the loser gets
    "table ... already exists" or "database is locked" from SQLAlchemy. The winner finishes in
    milliseconds, so a short retry is all the sharing of one study needs.
    """
    import time

    for attempt in range(tries):
        try:
            return optuna.create_study(storage=storage, study_name=study_name,
                                       direction="minimize", load_if_exists=True)
        except Exception as exc:  # noqa: BLE001 - SQLAlchemy's errors, without importing it
            text = str(exc)
            racing = ("already exists" in text or "locked" in text or "UNIQUE" in text
                      or "alembic_version" in text)
            if storage is None or not racing or attempt == tries - 1:
                raise
            time.sleep(0.05 * (attempt + 1))
    raise AssertionError("unreachable")


def run_tune(scorer: Any, sampler: str = "tpe", trials: int = 100, seed: int = 0,
             storage: str | None = None, study_name: str = "tt-tune",
             describe: dict[str, Any] | None = None, temp: float = 119.0, step_size: int = 5,
             progress: ProgressArg = None, on_trial: Callable[[int], None] | None = None) -> TuneRun:
    """Run (or continue) a study of ``trials`` trials in all on ``scorer``'s grid.

    ``describe`` (what defines the scores) is stored with the study; continuing a study made
    with other settings or another sampler is a TTError.
    """
    from telemetry_tools.progress import track

    optuna = _optuna()
    if sampler not in SAMPLERS:
        raise TTError(f"--sampler {sampler!r}: use one of {', '.join(SAMPLERS)}")
    if int(trials) != trials or trials < 1:
        raise TTError(f"--trials must be a positive integer (got {trials})")
    cache = scorer if isinstance(scorer, CachingScorer) else CachingScorer(scorer)
    space = cache.space
    if space.rolling:
        raise TTError("tt tune searches l, n and alpha; a rolling EOF grid (every, blend) is "
                      "searched with tt grid or tt anneal")
    if space.size < 2:
        raise TTError("the grid has a single cell; give --l or --n ranges with several values")
    from telemetry_tools.serialize import jsonable

    meta = jsonable({"sampler": sampler, "seed": int(seed), "space": space.as_dict(),
                     "scorer": describe or {},
                     **({"temp": temp, "step_size": step_size} if sampler == "anneal" else {})})
    study = _open_study(optuna, storage, study_name)
    old = study.user_attrs.get("tt_tune")
    if old is None:
        study.set_user_attr("tt_tune", meta)
    elif _comparable(old) != _comparable(meta):
        raise TTError(f"study {study_name!r} in {storage} was made with other settings "
                      f"({old}); give another --study-name or the same options")
    done = [t for t in study.get_trials(deepcopy=False)
            if t.state == optuna.trial.TrialState.COMPLETE]
    done = done[:int(trials)]
    _prefill(cache, done, space)
    resumed = len(done)
    dists = _distributions(space)

    def record(idx: tuple[int, int, int], new: bool | None = None
               ) -> tuple[float, dict[str, Any]]:
        if new is None:
            new = not cache.is_cached(space.cell_at(idx))
        s = cache.evaluate([space.cell_at(idx)])[0]
        return s.median, {"index": list(idx), **space.cell_at(idx).as_dict(),
                          "mean_nm": s.mean, "p90_nm": s.p90, "new_build": new}

    with track(progress, int(trials), f"tune {sampler}", "trials") as bar:
        bar.update(resumed)
        if sampler == "anneal":
            ann = Annealer(cache, temp, step_size, seed)
            walk = ann.walk
            while len(walk) < trials:
                ann.step()
            for w in ann.walk[resumed:int(trials)]:
                v, attrs = record(w.index, w.new_build)
                study.add_trial(optuna.trial.create_trial(
                    params=_params(space, w.index), distributions=dists, value=v,
                    user_attrs={"cell": attrs}))
                bar.update()
                if on_trial is not None:
                    on_trial(len(study.trials))
        elif resumed < trials:
            study.sampler = make_sampler(sampler, int(seed) + resumed)

            def objective(trial: Any) -> float:
                idx = suggest_cell(trial, space)
                v, attrs = record(idx)
                # One attribute: each is a separate commit (≈ 15 ms on a busy disk).
                trial.set_user_attr("cell", attrs)
                return v

            def progress(st: Any, tr: Any) -> None:
                bar.update()
                if on_trial is not None:
                    on_trial(tr.number)

            study.optimize(objective, n_trials=int(trials) - resumed, callbacks=[progress],
                           catch=())
    finished = [t for t in study.get_trials(deepcopy=False)
                if t.state == optuna.trial.TrialState.COMPLETE][:int(trials)]
    if sampler == "anneal":
        run = AnnealRun(ann.walk[:int(trials)], int(seed), float(temp), int(step_size), space,
                        objective_of(cache))
    else:
        run = _walk(finished, space, int(seed), objective_of(cache))
    params = {"sampler": sampler, "trials": int(trials), "seed": int(seed),
              "storage": storage or "memory", "study_name": study_name,
              "resumed_trials": resumed, "new_trials": len(finished) - resumed,
              "builds": cache.builds, "space": space.as_dict()}
    return TuneRun(run, study, resumed, len(finished) - resumed, cache, params)


def _comparable(meta: dict[str, Any]) -> dict[str, Any]:
    m = dict(meta)
    sc = dict(m.get("scorer") or {})
    sc.pop("log", None)  # the same log may be named by another path
    m["scorer"] = sc
    if m.get("sampler") != "anneal":
        # Processes sharing one study each draw with their own seed; only the anneal walk
        # is defined by its seed.
        m.pop("seed", None)
    return m


def default_study_name(log: str, sampler: str, seed: int) -> str:
    return f"tt-tune:{os.path.basename(str(log))}:{sampler}:{seed}"
