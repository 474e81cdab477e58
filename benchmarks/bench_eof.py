"""Benchmark: the EOF build from streamed lag covariances against the naive formula.

Real size of the paper's case: 48 px (m = 1 804 points), n = 5, lag 2, l = 60 000 histories.

Measures in one run (each heavy part in its own subprocess, so peak memory is its own):
- the streaming build (``EOF.partial_fit`` over 4 096-frame blocks + solve) against the naive
  formula (form ``D``, ``D Dᵀ``, ``P Dᵀ``, ``np.linalg.inv``) on the same random data, and how far
  apart the two filters are — target ≥ 3× faster;
- the lag-covariance accumulation's GFLOP/s (``2·m²·(K + ½)`` useful flops per frame,
  ``K = n - 1 + lag``) against numpy's own float64 matrix-multiply rate — target ≥ 70 %;
- peak resident memory of the streaming build — target ≤ 2 GB;
- the break-even number of α values between one eigen-decomposition and a Cholesky per α
  (``N = 5 412``, m = 1 804, n = 3);
- a physics sanity check on the simulated paper scenario (r0 = 15 cm, 11 m/s, α = 1 rad²):
  median residual RMS for n = 1, 2, 3 from one grid pass, against DESIGN.md's 4.8 / 0.67 /
  0.52 nm and 24 nm for no prediction.

Usage: ``python benchmarks/bench_eof.py [--quick] [--skip-naive] [--skip-physics]``.
``--quick`` shrinks every size (a smoke run of the script, not a measurement).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np

RAD2_NM2 = (500.0 / (2 * np.pi)) ** 2  # 1 rad² at 500 nm in nm²


def frames_blocks(T: int, m: int, block: int, seed: int):
    """Random float32 frames (nm-like scale), generated block by block from one seed."""
    rng = np.random.default_rng(seed)
    for s in range(0, T, block):
        k = min(block, T - s)
        yield (300.0 * rng.standard_normal((k, m))).astype(np.float32)


def maxrss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


# -- children ---------------------------------------------------------------------------------

def child_stream(m: int, n: int, lag: int, l: int, seed: int, out: str | None) -> dict:  # noqa: E741
    import warnings

    from telemetry_tools.control.covariance import LagCovariances
    from telemetry_tools.control.eof import EOF

    T = l + n - 1 + lag
    block = 4096
    # accumulation alone (for GFLOP/s)
    acc = LagCovariances(m, n, lag)
    t0 = time.perf_counter()
    for blk in frames_blocks(T, m, block, seed):
        acc.update(blk)
    acc.sums()
    t_acc = time.perf_counter() - t0
    del acc
    # generating the random blocks is part of t_acc above: time it alone to subtract
    t0 = time.perf_counter()
    for _ in frames_blocks(T, m, block, seed):
        pass
    t_gen = time.perf_counter() - t0
    # the whole build through the estimator
    model = EOF(n=n, alpha=RAD2_NM2, lag=lag)
    t0 = time.perf_counter()
    for blk in frames_blocks(T, m, block, seed):
        model.partial_fit(blk)
    t1 = time.perf_counter()
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        model.finalize(release=True)
    t2 = time.perf_counter()
    F = model.filter_
    if out:
        np.save(out, F)
    return {"accumulate_s": t_acc - t_gen, "gen_s": t_gen, "build_stream_s": t1 - t0 - t_gen,
            "build_solve_s": t2 - t1, "build_total_s": t2 - t0 - t_gen,
            "maxrss": maxrss_bytes(), "rank": model.rank_, "eig": list(model.eigenvalues_),
            "warnings": [str(x.message)[:90] for x in w]}


def child_naive(m: int, n: int, lag: int, l: int, seed: int, out: str | None) -> dict:  # noqa: E741
    T = l + n - 1 + lag
    X = np.concatenate(list(frames_blocks(T, m, 4096, seed)))
    t0 = time.perf_counter()
    x = X.astype(np.float64)
    D = np.concatenate([x[n - 1 - b:n - 1 - b + l].T for b in range(n)], axis=0)
    P = x[n - 1 + lag:n - 1 + lag + l].T
    del x
    t1 = time.perf_counter()
    G = D @ D.T
    t2 = time.perf_counter()
    C = P @ D.T
    t3 = time.perf_counter()
    del D, P
    G[np.arange(len(G)), np.arange(len(G))] += RAD2_NM2
    Ginv = np.linalg.inv(G)
    F = C @ Ginv
    t4 = time.perf_counter()
    if out:
        np.save(out, F)
    return {"form_D_s": t1 - t0, "DDt_s": t2 - t1, "PDt_s": t3 - t2, "inv_s": t4 - t3,
            "total_s": t4 - t0, "maxrss": maxrss_bytes()}


def child_gemm(size: int) -> dict:
    from _timing import gemm_seconds

    best = gemm_seconds(size)
    return {"gflops": 2 * size ** 3 / best / 1e9, "seconds": best}


def child_breakeven(m: int, n: int, l: int) -> dict:  # noqa: E741
    """Cholesky (factor + filter) per α against eigh once + 2·m·N² per α."""
    from scipy.linalg import cho_factor, cho_solve, eigh

    N = m * n
    rng = np.random.default_rng(1)
    Y = rng.standard_normal((l, N))
    G = np.asfortranarray(Y.T @ Y)
    C = rng.standard_normal((m, N))
    del Y
    t0 = time.perf_counter()
    A = G.copy(order="F")
    A[np.arange(N), np.arange(N)] += 1.0
    c = cho_factor(A, lower=True, overwrite_a=True, check_finite=False)
    cho_solve(c, C.T, check_finite=False)
    t_chol = time.perf_counter() - t0
    del A, c
    t0 = time.perf_counter()
    w, V = eigh(G, overwrite_a=True, check_finite=False)
    BV = C @ V
    t_eigh = time.perf_counter() - t0
    t0 = time.perf_counter()
    (BV / (w + 1.0)) @ V.T
    t_alpha = time.perf_counter() - t0
    k = t_eigh / max(t_chol - t_alpha, 1e-9)
    return {"N": N, "chol_per_alpha_s": t_chol, "eigh_once_s": t_eigh,
            "eigh_per_alpha_s": t_alpha, "break_even_alphas": k}


def child_physics(frames: int, eval_frames: int) -> dict:
    from importlib.resources import files

    from telemetry_tools.control.covariance import GridCovariance
    from telemetry_tools.control.metrics import rms
    from telemetry_tools.optics.pupil import circular_mask
    from telemetry_tools.scenarios.frozen_flow import load_scenario
    from telemetry_tools.sim.frozen_flow import simulate

    sc = load_scenario(files("telemetry_tools.sample_data") / "paper_r0-15cm_v11.toml")
    l = frames - 2 - 2 - eval_frames  # noqa: E741
    sc = sc.replace(frames=frames)
    mask = circular_mask(sc.n_pix, sc.obstruction)
    t0 = time.perf_counter()
    X = np.concatenate([blk[:, mask] for blk in simulate(sc)])
    t_sim = time.perf_counter() - t0
    n_max, lag, start = 3, 2, 2
    t0 = time.perf_counter()
    grid = GridCovariance(n_max, lag, start, [l]).fit(X)
    t_acc = time.perf_counter() - t0
    t0 = time.perf_counter()
    series = grid.score(X, l, [1, 2, 3], RAD2_NM2, eval_frames)
    t_score = time.perf_counter() - t0
    t = start + l
    hold = rms(X[t + lag:t + lag + eval_frames].astype(np.float64) - X[t:t + eval_frames])
    return {"m": int(X.shape[1]), "l": l, "sim_s": t_sim, "accumulate_s": t_acc,
            "score_s": t_score, "hold_nm": float(np.median(hold)),
            "eof_nm": {str(k): float(np.median(v)) for k, v in series.items()}}


CHILDREN = {"stream": child_stream, "naive": child_naive, "gemm": child_gemm,
            "breakeven": child_breakeven, "physics": child_physics}


def run_child(name: str, **kw) -> dict:
    cmd = [sys.executable, __file__, "--child", name, json.dumps(kw)]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"child {name} failed:\n{p.stderr}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def blas_info() -> str:
    from threadpoolctl import threadpool_info

    parts = []
    for p in threadpool_info():
        if p.get("user_api") == "blas":
            parts.append(f"{p.get('internal_api')} {p.get('version')} kernel "
                         f"{p.get('architecture')} threads {p.get('num_threads')}")
    env = {k: os.environ.get(k) for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE",
                                            "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    return "; ".join(parts) + f"; env {env}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    ap.add_argument("--skip-naive", action="store_true")
    ap.add_argument("--skip-physics", action="store_true")
    ap.add_argument("--skip-breakeven", action="store_true")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        res = CHILDREN[a.child[0]](**json.loads(a.child[1]))
        print(json.dumps(res))
        return 0

    m, n, lag, l = (300, 5, 2, 6000) if a.quick else (1804, 5, 2, 60_000)  # noqa: E741
    K = n - 1 + lag
    N = m * n
    import tempfile

    tmp = tempfile.mkdtemp(prefix="bench_eof_")
    f_stream, f_naive = os.path.join(tmp, "F_stream.npy"), os.path.join(tmp, "F_naive.npy")
    print(f"# EOF build benchmark: m = {m}, n = {n}, lag = {lag}, l = {l}, N = m·n = {N}")
    print(f"# BLAS: {blas_info()}")
    print(f"# machine: {os.cpu_count()} cores; other work may be running at the same time")
    sys.stdout.flush()

    gemm = run_child("gemm", size=1500 if a.quick else 4000)
    st = run_child("stream", m=m, n=n, lag=lag, l=l, seed=0, out=f_stream)
    flops = l * 2.0 * m * m * (K + 0.5)
    acc_gflops = flops / st["accumulate_s"] / 1e9
    rows = [
        ("numpy float64 GEMM (big square)", f"{gemm['gflops']:.1f} GFLOP/s", ""),
        ("accumulation (lag covariances)", f"{st['accumulate_s']:.2f} s",
         f"{acc_gflops:.1f} GFLOP/s = {acc_gflops / gemm['gflops']:.0%} of GEMM (target ≥ 70 %)"),
        ("EOF build: stream + assemble", f"{st['build_stream_s']:.2f} s", ""),
        ("EOF build: solve (+ rank, eigen range)", f"{st['build_solve_s']:.2f} s", ""),
        ("EOF build total", f"{st['build_total_s']:.2f} s",
         f"peak RSS {st['maxrss'] / 1e9:.2f} GB (target ≤ 2 GB)"),
    ]
    if not a.skip_naive:
        nv = run_child("naive", m=m, n=n, lag=lag, l=l, seed=0, out=f_naive)
        F1, F0 = np.load(f_stream), np.load(f_naive)
        diff = float(np.abs(F1 - F0).max() / np.abs(F0).max())
        rows += [
            ("naive: form D", f"{nv['form_D_s']:.2f} s", ""),
            ("naive: D Dᵀ", f"{nv['DDt_s']:.2f} s", ""),
            ("naive: P Dᵀ", f"{nv['PDt_s']:.2f} s", ""),
            ("naive: inv + F", f"{nv['inv_s']:.2f} s", ""),
            ("naive total", f"{nv['total_s']:.2f} s", f"peak RSS {nv['maxrss'] / 1e9:.2f} GB"),
            ("speed-up streaming / naive", f"{nv['total_s'] / st['build_total_s']:.2f}×",
             f"target ≥ 3×; max |F - F_naive| / max |F| = {diff:.1e}"),
        ]
    if not a.skip_breakeven:
        be = run_child("breakeven", m=m, n=3, l=3 * m + 200)
        rows += [
            (f"Cholesky per α (N = {be['N']})", f"{be['chol_per_alpha_s']:.2f} s", ""),
            ("eigh once + BV", f"{be['eigh_once_s']:.2f} s",
             f"then {be['eigh_per_alpha_s']:.2f} s per α"),
            ("eigen path pays from", f"{be['break_even_alphas']:.1f} α values",
             "DESIGN.md: ≈ 14 at N = 5 412"),
        ]
    print()
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    print(f"{'step':<{w0}}  {'result':>{w1}}  note")
    for r in rows:
        print(f"{r[0]:<{w0}}  {r[1]:>{w1}}  {r[2]}")
    print(f"\nstreaming build: effective rank {st['rank']} of {N}, eigenvalues of D Dᵀ "
          f"{st['eig'][0]:.3g} … {st['eig'][1]:.3g}; warnings: {st['warnings'] or 'none'}")
    sys.stdout.flush()
    if not a.skip_physics:
        ph = run_child("physics", frames=8000 if a.quick else 70_004,
                       eval_frames=1000 if a.quick else 10_000)
        ref = {"1": 4.8, "2": 0.67, "3": 0.52}
        print(f"\nphysics sanity check: paper scenario r0 = 15 cm, 11 m/s, 48 px (m = {ph['m']}), "
              f"lag 2, α = 1 rad² = {RAD2_NM2:.0f} nm², l = {ph['l']}, 10 000 eval frames")
        print(f"  simulate {ph['sim_s']:.1f} s, one pass for n ≤ 3 {ph['accumulate_s']:.1f} s, "
              f"score n = 1, 2, 3 from one factor {ph['score_s']:.1f} s")
        print(f"  {'controller':<16} {'median nm':>10} {'DESIGN.md':>10}")
        print(f"  {'no prediction':<16} {ph['hold_nm']:>10.2f} {24.0:>10.2f}")
        for k, v in ph["eof_nm"].items():
            print(f"  {'EOF n = ' + k:<16} {v:>10.3f} {ref[k]:>10.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
