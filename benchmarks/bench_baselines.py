"""Benchmark the baselines: integrator throughput and the vectorised gain scan.

    python benchmarks/bench_baselines.py [--frames 10000] [--gains 20]

Prints two tables:
1. Closed-loop integrator (gain 0.2, lag 2) on ``frames × m`` float32 input at m = 448 (24 px) and
   1 804 (48 px): our loop (time-stepped in Python, vectorised over points) against a naive
   per-point, per-frame pure-Python loop, and against ``scipy.signal.lfilter`` of the same
   closed-loop transfer. The naive loop is timed on a subset (a few points × all frames) and
   extrapolated linearly to all ``m`` points — it is marked "(extrapolated)".
2. Gain scan over G gains: all gains in one pass with a (G, m) state against one
   ``Integrator.residuals`` + ``metrics.rms`` per gain (same medians, checked).
3. Rolling EOF retrains: lag covariances updated incrementally (add the entering frames,
   subtract the leaving ones) against re-fitting every window with ``EOF.fit``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _timing import best as _best
from _timing import timed as _timed

from telemetry_tools.control.baselines import Integrator, gain_scan
from telemetry_tools.control.metrics import rms
from telemetry_tools.control.rolling import RollingEOF


def one_at_a_time(X: np.ndarray, gains: np.ndarray, lag: int) -> np.ndarray:
    """The gain scan done the obvious way: one closed loop and one RMS per gain."""
    T = X.shape[0]
    return np.array([np.median(rms(Integrator(gi, lag=lag).residuals(X, 0, T - lag)))
                     for gi in gains])


def naive_integrator(x: list[float], gain: float, lag: int) -> list[float]:
    """One point, plain Python floats: e = x - c; c[t+lag] = c[t+lag-1] + g e[t]."""
    c = [0.0] * (len(x) + lag)
    e = [0.0] * len(x)
    for t, xt in enumerate(x):
        e[t] = xt - c[t]
        c[t + lag] = c[t + lag - 1] + gain * e[t]
    return e


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--gains", type=int, default=20)
    ap.add_argument("--naive-points", type=int, default=8,
                    help="points the naive loop really runs (then extrapolated)")
    ap.add_argument("--rolling-l", type=int, default=20_000)
    ap.add_argument("--rolling-every", type=int, default=1_000)
    args = ap.parse_args()
    from scipy.signal import lfilter

    T, lag, g = args.frames, 2, 0.2
    rng = np.random.default_rng(0)
    print(f"Integrator closed loop, gain {g}, lag {lag}, {T} frames, float32 input "
          "(best of 3; times in s)")
    hdr = (f"{'m':>6} {'ours':>8} {'frames/s':>10} {'lfilter':>8} {'naive':>9} "
           f"{'':14} {'vs naive':>9} {'vs lfilter':>10} {'max|diff|':>9}")
    print(hdr)
    print("-" * len(hdr))
    for m in (448, 1804):
        X = rng.standard_normal((T, m)).astype(np.float32)
        integ = Integrator(gain=g, lag=lag)
        t_ours = _best(lambda X=X, integ=integ: integ.residuals(X, 0, T - lag))
        t_lf = _best(lambda X=X: lfilter([1.0, -1.0, 0.0], [1.0, -1.0, g],
                                         X.astype(np.float64), axis=0), repeat=1)
        k = min(args.naive_points, m)
        cols = [X[:, j].astype(np.float64).tolist() for j in range(k)]
        t0 = time.perf_counter()
        naive = [naive_integrator(c, g, lag) for c in cols]
        t_naive = (time.perf_counter() - t0) * m / k
        ours = integ.residuals(X, 0, T - lag)
        diff = float(np.abs(np.array(naive).T[lag:] - ours[:, :k]).max())
        print(f"{m:>6} {t_ours:>8.3f} {T / t_ours:>10,.0f} {t_lf:>8.3f} {t_naive:>9.2f} "
              f"{'(extrapolated)':14} {t_naive / t_ours:>8.0f}x {t_lf / t_ours:>9.1f}x "
              f"{diff:>9.1e}")
    print(f"naive: pure-Python loop run on {args.naive_points} points x {T} frames, "
          "scaled by m / points")

    G = args.gains
    gains = np.linspace(0.05, 1.0, G)
    print()
    print(f"Gain scan, {G} gains, lag {lag}, {T} frames (one pass; best of 2; times in s)")
    hdr = f"{'m':>6} {'vectorised':>11} {'one-at-a-time':>14} {'speed-up':>9} {'max rel diff':>12}"
    print(hdr)
    print("-" * len(hdr))
    for m in (448, 1804):
        X = rng.standard_normal((T, m)).astype(np.float32)
        # integrate white noise once so the input looks like turbulence (red spectrum)
        X = np.cumsum(X, axis=0, dtype=np.float64).astype(np.float32)
        t_vec, res = _timed(lambda X=X: gain_scan(X, 0, T - lag, gains=gains, lag=lag), 2)
        t_one, one_meds = _timed(lambda X=X: one_at_a_time(X, gains, lag), 2)
        rel = float(np.max(np.abs(res.median_rms_nm - one_meds) / one_meds))
        print(f"{m:>6} {t_vec:>11.3f} {t_one:>14.3f} {t_one / t_vec:>8.2f}x {rel:>12.1e}")

    import warnings

    m, n, l, every, R = 448, 2, args.rolling_l, args.rolling_every, 5  # noqa: E741
    X = np.cumsum(rng.standard_normal((l + (R + 1) * every, m)), axis=0).astype(np.float32)
    t0 = l + n - 1
    t1 = t0 + R * every
    print()
    print(f"Rolling EOF, m = {m}, n = {n}, l = {l}, every = {every}, {R} trainings (times in s)")
    hdr = f"{'incremental':>11} {'refit':>8} {'speed-up':>9} {'max rel diff':>12}"
    print(hdr)
    print("-" * len(hdr))
    kw = dict(n=n, alpha=1.0, lag=lag, l=l, every=every)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # random-walk data: EOF's rank warnings are not the point
        t_inc, r_inc = _timed(lambda: RollingEOF(**kw, incremental=True).residuals(X, t0, t1), 1)
        t_ref, r_ref = _timed(lambda: RollingEOF(**kw, incremental=False).residuals(X, t0, t1), 1)
    rel = float(np.abs(r_inc - r_ref).max() / np.abs(r_ref).max())
    print(f"{t_inc:>11.3f} {t_ref:>8.3f} {t_ref / t_inc:>8.2f}x {rel:>12.1e}")
    print("both include the same solves and predictions; the first window is accumulated in full")


if __name__ == "__main__":
    main()
