"""Benchmark: blocked Cholesky / triangular solves on every thread against LAPACK, and EOF's solve stage.

    python benchmarks/bench_linalg.py [--quick] [--skip-16000] [--skip-solve]

1. ``N = 16 000``: :func:`telemetry_tools.control.linalg.cholesky_blocked` on 2 threads against
   LAPACK ``dpotrf`` on 1 thread (what the old guard forced: ``dpotrf`` with 2 threads segfaulted
   at this size with OpenBLAS 0.3.31), each in its own subprocess; target ≥ 1.4×. Residual
   ``‖A v − L Lᵀ v‖ / (‖A‖ ‖v‖)`` on random vectors.
2. EOF's solve stage at 48 px, n = 5 (m = 1 804, N = 9 020): the normal equations of 20 000
   random frames, then every step of ``EOF._solve`` timed as it ran before (3edd805: a float32
   copy of the gram, the eigenvalue range by float32 passes, 14 + 10) and as it runs now (no
   ``N × N`` copy, float64 passes on the factor, 6 + 6, the frame spectrum alongside them),
   alternating in one process (the faster of two runs each); both once more in a fresh process
   each (the first-call figure, with its system time and the fresh huge pages it touched:
   fresh memory costs this VM seconds per GB), and the whole ``EOF._solve``; target ≤ 5 s on
   2 idle cores (11.7 s in issue 10). With ``--exact`` the ranges' errors against ``eigvalsh``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

RAD2_NM2 = (500.0 / (2 * np.pi)) ** 2


def spd(N: int, seed: int = 16, r: int = 48) -> np.ndarray:
    """``U Uᵀ + diag`` (F order): ``2·N²·r`` flops to build, not ``N³``."""
    rng = np.random.default_rng(seed)
    U = rng.standard_normal((N, r))
    A = np.empty((N, N), order="F")
    np.matmul(U, U.T, out=A)
    A[np.arange(N), np.arange(N)] += 1.0 + rng.random(N)
    return A


def child_factor(N: int, how: str) -> dict:
    from scipy.linalg import lapack
    from threadpoolctl import threadpool_limits

    from telemetry_tools.control import linalg as la

    A = spd(N)
    V = np.random.default_rng(1).standard_normal((N, 3))
    AV = A @ V
    threads = 2 if how == "blocked" else 1
    with threadpool_limits(limits=threads, user_api="blas"):
        t0 = time.perf_counter()
        if how == "blocked":
            info = la.cholesky_blocked(A)
        else:
            _, info = lapack.dpotrf(A, lower=1, clean=0, overwrite_a=1)
        dt = time.perf_counter() - t0
    assert info == 0
    L = A
    LtV = np.empty_like(V)
    for j0 in range(0, N, 2000):
        j1 = min(j0 + 2000, N)
        LtV[j0:j1] = np.tril(L[j0:j1, j0:j1]).T @ V[j0:j1] + L[j1:, j0:j1].T @ V[j1:]
    LLtV = np.empty_like(V)
    for i0 in range(0, N, 2000):
        i1 = min(i0 + 2000, N)
        LLtV[i0:i1] = L[i0:i1, :i0] @ LtV[:i0] + np.tril(L[i0:i1, i0:i1]) @ LtV[i0:i1]
    norm_a = float(np.linalg.norm(AV, axis=0).max() / np.linalg.norm(V, axis=0).min())
    res = float((np.linalg.norm(AV - LLtV, axis=0) / (norm_a * np.linalg.norm(V, axis=0))).max())
    return {"seconds": dt, "threads": threads, "residual": res}


def child_gemm(size: int) -> dict:
    from _timing import gemm_seconds

    best = gemm_seconds(size)
    return {"gflops": 2 * size ** 3 / best / 1e9}


def old_range(L: np.ndarray, alpha: float, gram32: np.ndarray) -> tuple[float, float]:
    """The eigenvalue range as it ran before (3edd805), for the baseline: block Krylov with
    float32 passes (λ_max on a float32 copy of the gram, λ_min through a float32 copy of the
    factor put in the gram copy's memory), 16-vector blocks, 14 and 10 passes, float64 values
    from ``L`` on the Ritz vectors."""
    from scipy.linalg import blas

    from telemetry_tools.control import linalg as la

    N, f32 = L.shape[0], np.float32
    Y = la.top_ritz(lambda V: gram32 @ V, N, 16, 14, 1e-4, 0, f32)[1]
    B = blas.dtrmm(1.0, L, np.linalg.qr(Y)[0], lower=1, trans_a=1)
    hi = float(np.linalg.eigvalsh(B.T @ B)[-1]) - alpha
    gram32[...] = L
    L32 = gram32

    def inv(V: np.ndarray) -> np.ndarray:
        X = blas.strsm(1.0, L32, V, lower=1)
        return blas.strsm(1.0, L32, X, lower=1, trans_a=1, overwrite_b=1)

    Y = la.top_ritz(inv, N, 16, 10, 1e-4, 1, f32)[1]
    Z = blas.dtrsm(1.0, L, np.linalg.qr(Y)[0], lower=1)
    lo = max(1.0 / float(np.linalg.eigvalsh(Z.T @ Z)[-1]) - alpha, 0.0)
    return lo, hi


def _steps(how: str, g: np.ndarray, c: np.ndarray, m: int, t: dict | None = None) -> dict:
    """EOF._solve's steps on ``g`` (factored in place) and ``c`` (overwritten), as they ran
    before (``how="old"``: float32 gram copy, blocked solves, float32 range) or now."""
    from scipy.linalg import eigvalsh
    from threadpoolctl import threadpool_limits

    from telemetry_tools.control import linalg as la

    t = {} if t is None else t
    c_ = time.perf_counter
    x = c_()
    with threadpool_limits(limits=1, user_api="blas"):
        eigvalsh(np.array(g[:m, :m]), overwrite_a=True, check_finite=False)
    t["m×m spectrum (1 thread)"] = c_() - x
    g32 = None
    if how == "old":
        x = c_()
        g32 = np.asarray(g, dtype=np.float32, order="F")
        t["float32 copy of the gram"] = c_() - x
    x = c_()
    L = la.cholesky_inplace(g, RAD2_NM2)
    t["factor (cholesky_inplace: dpotrf)"] = c_() - x
    B = c.T  # (F-ordered view, solved in place, as solve_ridge does)
    x = c_()
    F = la.cho_solve_blocked(L, B)
    t["filter solves (blocked)"] = c_() - x
    x = c_()
    la.ridge_df_from_factor(L, RAD2_NM2)
    t["rank (64 probes)"] = c_() - x
    x = c_()
    ev = old_range(L, RAD2_NM2, g32) if how == "old" else la.eigenvalue_range(L, RAD2_NM2)
    t["λ range (before: f32, 14+10; now: f64 on L, {}+{})".format(*la.RANGE_PASSES)] = c_() - x
    return {"seconds": t, "eig": list(ev), "F": F}


def child_first(how: str, path: str, m: int) -> dict:
    """The solve's steps once in a fresh process (the gram read from disk, as an accumulator
    would have left it: touched): the first-call figure, page faults of fresh memory included
    (this process's own: its system time, minor faults and peak-RSS growth; the machine-wide
    huge-page counter also counts the other users' faults)."""
    import resource
    import warnings

    import scipy.linalg  # noqa: F401  (imports outside the clock: the first call is of the work)
    import threadpoolctl  # noqa: F401

    import telemetry_tools.control.linalg  # noqa: F401
    from telemetry_tools.control.covariance import NormalEquations
    from telemetry_tools.control.eof import EOF

    g = np.load(os.path.join(path, "gram.npy"))
    c = np.load(os.path.join(path, "cross.npy"))
    with open(os.path.join(path, "eq.json")) as f:
        meta = json.load(f)
    eq = NormalEquations(g, c, meta["l"], meta["n"], meta["lag"], m, meta["target"],
                         meta["alpha_unit"])
    u0 = resource.getrusage(resource.RUSAGE_SELF)
    r0, x = os.times(), time.perf_counter()
    if how == "old":
        _steps(how, g, c, m)
    else:  # the whole EOF._solve
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            EOF(n=meta["n"], alpha=RAD2_NM2)._solve(eq)
    r1, u1 = os.times(), resource.getrusage(resource.RUSAGE_SELF)
    return {"seconds": time.perf_counter() - x, "sys": r1.system - r0.system,
            "user": r1.user - r0.user, "faults": u1.ru_minflt - u0.ru_minflt,
            "peak_mb": (u1.ru_maxrss - u0.ru_maxrss) / 1024.0}


def child_solve(m: int, n: int, l: int, path: str, exact: bool = False) -> dict:  # noqa: E741
    import warnings

    from scipy.linalg import eigvalsh
    from threadpoolctl import threadpool_limits

    from telemetry_tools.control.covariance import LagCovariances
    from telemetry_tools.control.eof import EOF

    rng = np.random.default_rng(0)
    acc = LagCovariances(m, n, 2)
    T = l + n + 1
    for s in range(0, T, 4096):
        acc.update((300.0 * rng.standard_normal((min(4096, T - s), m))).astype(np.float32))
    eq = acc.sums(copy=False).equations()
    del acc
    N = eq.N
    g0, c0 = np.array(eq.gram, order="F"), np.array(eq.cross)
    np.save(os.path.join(path, "gram.npy"), g0)
    np.save(os.path.join(path, "cross.npy"), c0)
    with open(os.path.join(path, "eq.json"), "w") as f:
        json.dump({"l": eq.l, "n": eq.n, "lag": eq.lag, "target": eq.target,
                   "alpha_unit": eq.alpha_unit}, f)
    # Each way on copies made outside the clock (touched memory: the steps' own allocations
    # are inside it), old and new alternating twice; the faster of the two runs of each step.
    t: dict[str, dict[str, float]] = {"old": {}, "new": {}}
    res = {}
    for _ in range(2):
        for how in ("old", "new"):
            g, c = g0.copy(order="F"), c0.copy()
            tt: dict[str, float] = {}
            res[how] = _steps(how, g, c, m, tt)
            for k, v in tt.items():
                t[how][k] = min(v, t[how].get(k, np.inf))
            del g, c
    F_old, F_new = res["old"].pop("F"), res["new"].pop("F")
    diff = float(np.abs(F_new - F_old).max() / np.abs(F_old).max())
    del F_old, F_new
    x = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fitted = EOF(n=n, alpha=RAD2_NM2)._solve(eq)
    whole = time.perf_counter() - x
    out = {"N": N, "seconds": t, "whole": whole, "filter_diff": diff, "rank": fitted["rank_"],
           "eig": list(fitted["eigenvalues_"]), "old_eig": res["old"]["eig"],
           "new_eig": res["new"]["eig"]}
    if exact:  # (N³ work on one thread: minutes)
        with threadpool_limits(limits=1, user_api="blas"):
            lam = eigvalsh(g0, overwrite_a=True, check_finite=False)
        out["exact"] = [float(lam[0]), float(lam[-1])]
    return out


CHILDREN = {"factor": child_factor, "gemm": child_gemm, "solve": child_solve,
            "first": child_first}


def run_child(name: str, **kw) -> dict:
    cmd = [sys.executable, __file__, "--child", name, json.dumps(kw)]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"child {name} failed (exit {p.returncode}):\n{p.stderr[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke run)")
    ap.add_argument("--skip-16000", action="store_true")
    ap.add_argument("--skip-solve", action="store_true")
    ap.add_argument("--exact", action="store_true",
                    help="also the exact spectrum's ends (eigvalsh, minutes) for the errors")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(CHILDREN[a.child[0]](**json.loads(a.child[1]))))
        return 0
    N = 3000 if a.quick else 16_000
    print(f"# blocked linear algebra benchmark; {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.1f} (other work may be running)")
    gemm = run_child("gemm", size=1000 if a.quick else 4000)["gflops"]
    print(f"# float64 GEMM, this run: {gemm:.1f} GFLOP/s", flush=True)
    if not a.skip_16000:
        fl = N ** 3 / 3.0
        one = run_child("factor", N=N, how="lapack")
        blk = run_child("factor", N=N, how="blocked")
        print(f"\nCholesky N = {N} ({fl:.2g} flop)")
        print(f"{'':<34}{'seconds':>9}{'GFLOP/s':>9}{'residual':>10}")
        for name, r in (("LAPACK dpotrf, 1 thread", one), ("blocked, 2 threads", blk)):
            print(f"{name:<34}{r['seconds']:>9.1f}{fl / r['seconds'] / 1e9:>9.1f}"
                  f"{r['residual']:>10.1e}")
        print(f"speed-up blocked (2 threads) / dpotrf (1 thread): "
              f"{one['seconds'] / blk['seconds']:.2f}× (target ≥ 1.4×)", flush=True)
    if not a.skip_solve:
        import tempfile

        m, n, l = (400, 5, 4000) if a.quick else (1804, 5, 20_000)  # noqa: E741
        with tempfile.TemporaryDirectory() as path:
            r = run_child("solve", m=m, n=n, l=l, path=path, exact=a.exact)
            first = {how: run_child("first", how=how, path=path, m=m) for how in ("old", "new")}
        print(f"\nEOF solve stage, m = {m}, n = {n}, N = {r['N']} (normal equations of {l} "
              "random frames); before = 3edd805's steps, now = this code's, same run")
        old, new = r["seconds"]["old"], r["seconds"]["new"]
        print(f"  {'step':<48}{'before':>8}{'now':>8}")
        keys = list(old) + [k for k in new if k not in old]
        for k in keys:
            o = f"{old[k]:>8.2f}" if k in old else f"{'':>8}"
            w = f"{new[k]:>8.2f}" if k in new else f"{'—':>8}"
            print(f"  {k:<48}{o}{w}")
        so = sum(old.values())
        sn = sum(new.values())
        print(f"  {'steps, total (second call in a process)':<48}{so:>8.2f}{sn:>8.2f}  "
              f"({so / sn:.2f}×; target ≤ 5 s on 2 idle cores)")
        fo, fn = first["old"], first["new"]
        print(f"  {'first call (fresh process; now: EOF._solve), wall':<48}{fo['seconds']:>8.2f}{fn['seconds']:>8.2f}  "
              f"({fo['seconds'] / fn['seconds']:.2f}×)")
        print(f"  {'  user / system CPU seconds':<48}{fo['user']:>8.2f}{fn['user']:>8.2f}  /"
              f"{fo['sys']:>6.2f}{fn['sys']:>6.2f}")
        print(f"  {'  minor page faults':<48}{fo['faults']:>8d}{fn['faults']:>8d}")
        print(f"  {'  peak RSS growth, MB (fresh memory touched)':<48}{fo['peak_mb']:>8.0f}"
              f"{fn['peak_mb']:>8.0f}")
        print(f"  {'EOF._solve now (all of it)':<48}{'':>8}{r['whole']:>8.2f}")
        print(f"  max |F_now − F_before| / max |F_before| = {r['filter_diff']:.1e} "
              f"(contract: ≤ 1e-12); rank {r['rank']}")
        ref = r.get("exact")
        for name, ev in (("before", r["old_eig"]), ("now", r["new_eig"]),
                         ("EOF._solve", r["eig"])):
            line = f"  eigenvalues {name:<11}{ev[0]:.6g} … {ev[1]:.6g}"
            if ref:
                line += (f"   error {(ev[0] - ref[0]) / (ref[0] + RAD2_NM2):+.1e} (of λ_min + α), "
                         f"{(ev[1] - ref[1]) / ref[1]:+.1e}")
            print(line)
        if ref:
            print(f"  eigenvalues exact      {ref[0]:.6g} … {ref[1]:.6g} (eigvalsh)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
