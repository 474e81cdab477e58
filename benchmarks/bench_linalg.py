"""Benchmark: blocked Cholesky / triangular solves on every thread against LAPACK, and EOF's solve stage.

    python benchmarks/bench_linalg.py [--quick] [--skip-16000] [--skip-solve]

1. ``N = 16 000``: :func:`telemetry_tools.control.linalg.cholesky_blocked` on 2 threads against
   LAPACK ``dpotrf`` on 1 thread (what the old guard forced: ``dpotrf`` with 2 threads segfaulted
   at this size with OpenBLAS 0.3.31), each in its own subprocess; target ≥ 1.4×. Residual
   ``‖A v − L Lᵀ v‖ / (‖A‖ ‖v‖)`` on random vectors.
2. EOF's solve stage at 48 px, n = 5 (m = 1 804, N = 9 020): the normal equations of 20 000
   random frames, then every step of ``EOF._solve`` timed the way it ran before (scipy
   ``eigvalsh`` on 2 threads, ``dpotrf``, ``dpotrs``, ``dtrsm``) and as it runs now (one thread for
   the ``m × m`` spectrum, the blocked factor and solves), and the whole ``EOF._solve``; target
   ≤ 5 s on 2 idle cores (11.7 s in issue 10). The eigenvalue range before (LOBPCG on the
   float64 gram and on ``(L Lᵀ)⁻¹``) against now (:func:`~telemetry_tools.control.linalg.eigenvalue_range`:
   block Krylov with float32 passes, float64 values), with ``--exact`` their errors against
   ``eigvalsh``.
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


def old_largest_eigenvalue(apply, N: int, block: int = 8, iters: int = 60, tol: float = 1e-3,
                           seed: int = 0) -> float:
    """The eigenvalue-range step as it was before (LOBPCG on 8-vector blocks), for the baseline."""
    import warnings

    from scipy.sparse.linalg import LinearOperator, lobpcg

    rng = np.random.default_rng(seed)
    op = LinearOperator((N, N), matvec=lambda v: apply(v.reshape(N, 1)).ravel(), matmat=apply,
                        dtype=np.float64)
    X0 = rng.standard_normal((N, block))
    AX = apply(X0)
    scale = float(np.max(np.linalg.norm(AX, axis=0) / np.linalg.norm(X0, axis=0)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        w, _ = lobpcg(op, X0, largest=True, tol=tol * scale, maxiter=iters)
    return float(np.max(w))


def child_solve(m: int, n: int, l: int, exact: bool = False) -> dict:  # noqa: E741
    import warnings

    from scipy.linalg import blas, eigvalsh, lapack
    from threadpoolctl import threadpool_limits

    from telemetry_tools.control import linalg as la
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
    t: dict[str, float] = {}
    c = time.perf_counter
    # -- before: the calls as they were (N < 12 000: 2 threads everywhere) -------------------
    x = c()
    eigvalsh(np.array(g0[:m, :m]), overwrite_a=True, check_finite=False)
    t["old m×m spectrum (2 threads)"] = c() - x
    x = c()
    old_max = old_largest_eigenvalue(lambda V: g0 @ V, N, iters=12)
    t["old λ_max: LOBPCG on the float64 gram"] = c() - x
    A = g0.copy(order="F")
    A[np.arange(N), np.arange(N)] += RAD2_NM2
    x = c()
    L, _ = lapack.dpotrf(A, lower=1, clean=0, overwrite_a=1)
    t["old dpotrf"] = c() - x
    B = np.array(c0.T, order="F")  # (touched before the clock starts: see 'fresh' below)
    x = c()
    F_old, _ = lapack.dpotrs(L, B, lower=1, overwrite_b=1)
    t["old dpotrs (filter)"] = c() - x
    Om = np.asfortranarray(np.random.default_rng(0).choice([-1.0, 1.0], size=(N, 64)))
    x = c()
    blas.dtrsm(1.0, L, Om, side=0, lower=1, trans_a=0, diag=0, overwrite_b=1)
    t["old dtrsm (rank, 64 probes)"] = c() - x
    x = c()
    mu = old_largest_eigenvalue(
        lambda V, L=L: la.cho_solve_blocked(L, np.array(V, order="F")), N, iters=8)
    t["old λ_min: LOBPCG on (L Lᵀ)⁻¹"] = c() - x
    old_ev = (max(1.0 / mu - RAD2_NM2, 0.0), old_max)
    del L, A, B
    # -- now ---------------------------------------------------------------------------------
    x = c()
    with threadpool_limits(limits=1, user_api="blas"):
        eigvalsh(np.array(g0[:m, :m]), overwrite_a=True, check_finite=False)
    t["new m×m spectrum (1 thread)"] = c() - x
    x = c()
    g32 = np.asarray(g0, dtype=np.float32, order="F")
    t["new float32 copy of the gram"] = c() - x
    A = g0.copy(order="F")
    x = c()
    la.cholesky_inplace(A, RAD2_NM2)
    t["new cholesky_inplace (dpotrf ≤ 12 000, else blocked)"] = c() - x
    B = np.array(c0.T, order="F")
    x = c()
    F_new = la.cho_solve_blocked(A, B)
    t["new blocked solves (filter)"] = c() - x
    x = c()
    la.cho_solve_blocked(A, np.array(c0.T, order="F"))
    fresh = c() - x  # the same with its right-hand side a fresh copy inside the clock
    Om = np.asfortranarray(np.random.default_rng(0).choice([-1.0, 1.0], size=(N, 64)))
    x = c()
    la.trsm_blocked(A, Om)
    t["new blocked trsm (rank)"] = c() - x
    x = c()
    hi = la.largest_from_factor(A, RAD2_NM2, g32)  # as EOF._solve runs them
    new_ev = (la.smallest_from_factor(A, RAD2_NM2, work=g32), hi)
    t["new λ range: largest/smallest_from_factor"] = c() - x
    diff = float(np.abs(F_new - F_old).max() / np.abs(F_old).max())
    del A, B, g32
    x = c()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fitted = EOF(n=n, alpha=RAD2_NM2)._solve(eq)
    t["EOF._solve now (all of it)"] = c() - x
    out = {"N": N, "seconds": t, "filter_diff": diff, "rank": fitted["rank_"],
           "eig": list(fitted["eigenvalues_"]), "old_eig": list(old_ev),
           "new_eig": list(new_ev), "fresh_filter": fresh}
    if exact:  # (N³ work on one thread: minutes)
        with threadpool_limits(limits=1, user_api="blas"):
            lam = eigvalsh(g0, overwrite_a=True, check_finite=False)
        out["exact"] = [float(lam[0]), float(lam[-1])]
    return out


CHILDREN = {"factor": child_factor, "gemm": child_gemm, "solve": child_solve}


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
        m, n, l = (400, 5, 4000) if a.quick else (1804, 5, 20_000)  # noqa: E741
        r = run_child("solve", m=m, n=n, l=l, exact=a.exact)
        print(f"\nEOF solve stage, m = {m}, n = {n}, N = {r['N']} (normal equations of {l} "
              "random frames)")
        for k, v in r["seconds"].items():
            print(f"  {k:<52}{v:>8.2f} s")
        old = sum(v for k, v in r["seconds"].items() if k.startswith("old"))
        new = sum(v for k, v in r["seconds"].items() if k.startswith("new"))
        print(f"  {'steps, before':<52}{old:>8.2f} s")
        print(f"  {'steps, now':<52}{new:>8.2f} s  ({old / new:.2f}×)")
        so = sum(v for k, v in r["seconds"].items() if k.startswith("old λ"))
        sn = r["seconds"]["new λ range: largest/smallest_from_factor"] + \
            r["seconds"]["new float32 copy of the gram"]
        print(f"  {'eigenvalue range, before / now':<52}{so:>8.2f} / {sn:.2f} s  ({so / sn:.2f}×)")
        print(f"  {'filter solves with a fresh right-hand side':<52}{r['fresh_filter']:>8.2f} s  "
              "(first touch of the copy inside the clock, as this bench timed it before)")
        print(f"  max |F_new − F_old| / max |F_old| = {r['filter_diff']:.1e}; rank {r['rank']}")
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
