"""A larger system: one replay at m ≈ 4 000 (72 px pupil), n = 3, l = 60 000, stage by stage.

Simulates a 72 px frozen-flow scenario (the paper's r0 = 15 cm, 11 m/s case, resampled), ingests
it with ``tt ingest``, and replays it in a child process with the library's own stages (the code
``tt replay`` runs: ``tt.load`` of the frames used, ``EOF.partial_fit`` blocks, ``finalize``,
``predict`` and the per-frame RMS), timing each one and reading the child's peak RSS. Each stage's
time is printed next to the cost model of ``docs/internals.md`` (flops and bytes as functions of
m, n, l, E) and the achieved rate. The naive baseline (form ``D``, ``D Dᵀ``, ``P Dᵀ``, solve) is
measured in the same run at a short ``l`` and extrapolated linearly in ``l`` (its cost is
``2·N²·l + 2·m·N·l`` for the products plus ``N³/3`` for the solve); at the full size it would
need ``8·N·l`` bytes for ``D`` alone.

    python benchmarks/bench_large.py             # 72 px (m = 4 060), n = 3, l = 60 000
    python benchmarks/bench_large.py --quick     # 24 px (m = 448), l = 6 000: seconds (CI size)

The machine is shared: timings are wall clock under whatever load there is.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
LAG = 2


def scenario_text(n_pix: int, frames: int) -> str:
    """The paper's r0 = 15 cm, 11 m/s scenario at ``n_pix`` across and ``frames`` frames."""
    from importlib.resources import files

    text = (files("telemetry_tools.sample_data") / "paper_r0-15cm_v11.toml").read_text()
    text = re.sub(r"(?m)^n_pix = .*$", f"n_pix = {n_pix}", text)
    text = re.sub(r"(?m)^frames = .*$", f"frames = {frames}", text)
    return re.sub(r'(?m)^name = .*$', f'name = "large_{n_pix}px"', text)


def model(m: int, n: int, l: int, E: int, n_pix: int) -> dict[str, tuple[float, float]]:  # noqa: E741
    """The cost model of docs/internals.md: stage -> (flops, bytes moved at least)."""
    K = n - 1 + LAG
    N = m * n
    T = l + K + E
    return {
        "read": (0.0, 4.0 * T * n_pix ** 2),                    # float32 maps, whole grid
        "accumulate": (2.0 * m * m * (K + 0.5) * (l + K), 8.0 * (K + 1) * m * m),
        # Cholesky, the rank (exact triangular inverse up to N = 4 000, else 64 probes), the
        # filter's triangular solves, the eigenvalue range, the spectrum of one frame's block
        "solve": (N ** 3 / 3 + (N ** 3 / 3 if N <= 4000 else 64.0 * N * N) + 2.0 * m * N ** 2
                  + 320.0 * N * N + 4.0 / 3 * m ** 3, 8.0 * (N * N + 2 * m * N)),
        "predict+score": (2.0 * m * N * E, 8.0 * m * E * 3),
    }


def child(args: argparse.Namespace) -> None:
    """The replay's stages on the log, timed (runs in its own process for its peak RSS)."""
    import resource
    import warnings

    import telemetry_tools as tt
    from telemetry_tools.control.eof import EOF
    from telemetry_tools.playback.telemetry import RAD2_500NM_IN_NM2

    n, l, E = args.n, args.l, args.eval  # noqa: E741
    stop = n - 1 + l + E + LAG
    out: dict[str, float] = {}
    t = time.perf_counter()
    tel = tt.load(args.log, stop=stop)
    out["read"] = time.perf_counter() - t
    X = tel.X
    est = EOF(n=n, alpha=RAD2_500NM_IN_NM2, lag=LAG)
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # l < 10·m·n at this size: the warning is expected
        for s in range(0, l + n - 1 + LAG, 8192):  # as playback.engine._fit_runs
            est.partial_fit(X[s:min(s + 8192, l + n - 1 + LAG)])
        out["accumulate"] = time.perf_counter() - t
        t = time.perf_counter()
        est.finalize(release=True)
        out["solve"] = time.perf_counter() - t
    t = time.perf_counter()
    a, b = n - 1 + l, n - 1 + l + E
    pred = est.predict(X[a - n + 1:b + LAG])[:E]
    rms = tel.rms(X[a + LAG:b + LAG].astype(np.float64) - pred)
    hold = tel.rms(X[a + LAG:b + LAG].astype(np.float64) - X[a:b])
    out["predict+score"] = time.perf_counter() - t
    out.update(m=int(X.shape[1]), eof_nm=float(np.median(rms)), hold_nm=float(np.median(hold)),
               rank=int(est.rank_),
               peak_gb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6)
    print(json.dumps(out))


def naive(X: np.ndarray, n: int, l: int) -> tuple[float, float]:  # noqa: E741
    """The dense formula at a short ``l``: (seconds for the products, seconds for the solve)."""
    from scipy.linalg import cho_factor, cho_solve

    X = X.astype(np.float64)
    ts = np.arange(n - 1, n - 1 + l)
    t = time.perf_counter()
    D = np.concatenate([X[ts - i].T for i in range(n)])  # (m n, l): what never to form
    G = D @ D.T
    C = X[ts + LAG].T @ D.T
    t_prod = time.perf_counter() - t
    del D
    t = time.perf_counter()
    G[np.diag_indices_from(G)] += 1.0
    cho_solve(cho_factor(G, lower=True, overwrite_a=True, check_finite=False), C.T,
              overwrite_b=True, check_finite=False)
    return t_prod, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="24 px, l = 6 000 (seconds)")
    ap.add_argument("--n-pix", type=int, default=72)
    ap.add_argument("--n", type=int, default=3)
    ap.add_argument("--l", type=int, default=60000)
    ap.add_argument("--eval", type=int, default=5000)
    ap.add_argument("--naive-l", type=int, default=3000, help="l of the naive baseline run")
    ap.add_argument("--no-naive", action="store_true")
    ap.add_argument("--log", help=argparse.SUPPRESS)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.quick:
        args.n_pix, args.l, args.eval, args.naive_l = 24, 6000, 1000, 2000
    if args.child:
        child(args)
        return
    frames = args.l + args.n - 1 + LAG + args.eval
    env = dict(os.environ, RERUN_ANALYTICS="off")
    rows: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        (d / "s.toml").write_text(scenario_text(args.n_pix, frames))
        log = d / "large.mcap"
        # simulate alone (first 2 000 frames, extrapolated), then simulate + write (tt ingest)
        from telemetry_tools.scenarios.frozen_flow import load_scenario
        from telemetry_tools.sim.frozen_flow import simulate

        sc = load_scenario(scenario_text(args.n_pix, min(frames, 2000)))
        t = time.perf_counter()
        for _ in simulate(sc):
            pass
        rows["simulate"] = (time.perf_counter() - t) * frames / min(frames, 2000)
        t = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "telemetry_tools", "ingest", str(d / "s.toml"),
                            "-o", str(log), "--quiet"], env=env, capture_output=True, text=True)
        if p.returncode:
            raise SystemExit(p.stderr)
        rows["ingest"] = time.perf_counter() - t
        size = log.stat().st_size
        p = subprocess.run([sys.executable, __file__, "--child", "--log", str(log),
                            "--n", str(args.n), "--l", str(args.l), "--eval", str(args.eval)],
                           env=env, capture_output=True, text=True)
        if p.returncode:
            raise SystemExit(p.stderr)
        res = json.loads(p.stdout.strip().splitlines()[-1])
        naive_s = None
        if not args.no_naive:
            import telemetry_tools as tt

            Xs = tt.load(log, stop=args.naive_l + args.n + LAG).X
            t_prod, t_solve = naive(Xs, args.n, args.naive_l)
            naive_s = t_prod * args.l / args.naive_l + t_solve
    m, n, l, E = res["m"], args.n, args.l, args.eval  # noqa: E741
    N = m * n
    cost = model(m, n, l, E, args.n_pix)
    print(f"\nOne replay at {args.n_pix} px: m = {m}, n = {n}, N = m·n = {N}, l = {l}, "
          f"E = {E}, {frames} frames, log {size / 1e9:.2f} GB (wall clock, shared 2-core "
          "machine, under load)\n")
    head = f"{'stage':<16}{'seconds':>9}{'GFLOP':>9}{'GFLOP/s':>9}{'model GB':>10}"
    print(head)
    print("-" * len(head))
    print(f"{'simulate':<16}{rows['simulate']:>9.1f}{'—':>9}{'—':>9}"
          f"{4.0 * frames * args.n_pix ** 2 / 1e9:>10.2f}   (extrapolated from 2 000 frames)")
    print(f"{'ingest':<16}{rows['ingest']:>9.1f}{'—':>9}{'—':>9}{size / 1e9:>10.2f}   "
          "(tt ingest: simulate + write)")
    total = 0.0
    for stage in ("read", "accumulate", "solve", "predict+score"):
        fl, by = cost[stage]
        s = res[stage]
        total += s
        rate = f"{fl / s / 1e9:>9.1f}" if fl else f"{'—':>9}"
        print(f"{stage:<16}{s:>9.1f}{fl / 1e9:>9.0f}{rate}{by / 1e9:>10.2f}")
    print(f"{'replay (sum)':<16}{total:>9.1f}   peak RSS {res['peak_gb']:.2f} GB (target ≤ 8 GB); "
          f"EOF {res['eof_nm']:.2f} nm, hold {res['hold_nm']:.2f} nm, rank {res['rank']}")
    if naive_s is not None:
        print(f"naive dense (D formed, l = {args.naive_l} measured, extrapolated to l = {l}): "
              f"{naive_s:.0f} s for its products and solve, {naive_s / (res['accumulate'] + res['solve']):.1f}× "
              f"the accumulate + solve above; D alone would be {8.0 * N * l / 1e9:.1f} GB")


if __name__ == "__main__":
    main()
