"""End-to-end replay: `tt ingest` + `tt replay --l 60000 --n 5` against a user's naive script.

Prints a table of sizes, wall times, peak memory and the ratio to the naive dense formula (form
``D``, ``D Dᵀ``, ``P Dᵀ``, ``np.linalg.inv``, predict) on the same frames, measured in this run.

    python benchmarks/bench_replay.py            # default scenario (24 px) and the 48 px case
    python benchmarks/bench_replay.py --quick    # default scenario only
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TT = [sys.executable, "-m", "telemetry_tools"]


def run(args: list[str], cwd: Path) -> tuple[float, float, str]:
    """Wall time, peak RSS (GB) of one child process, and its stdout."""
    code = ("import resource, subprocess, sys, time, json;"
            "t = time.perf_counter();"
            f"p = subprocess.run({args!r}, capture_output=True, text=True);"
            "dt = time.perf_counter() - t;"
            "rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1e6;"
            "sys.stderr.write(p.stderr);"
            "print(json.dumps({'dt': dt, 'rss': rss, 'rc': p.returncode, 'out': p.stdout}))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=cwd)
    res = json.loads(p.stdout.strip().splitlines()[-1])
    if res["rc"] != 0:
        raise SystemExit(f"{args} failed:\n{p.stderr}")
    return res["dt"], res["rss"], res["out"]


def naive(X: np.ndarray, l: int, n: int, lag: int, alpha: float) -> tuple[float, float]:  # noqa: E741
    """A user's script: form D, invert, predict; returns (seconds, median EOF RMS nm)."""
    t = time.perf_counter()
    X = X.astype(np.float64)
    start = n - 1
    ts = np.arange(start, start + l)
    D = np.concatenate([X[ts - i].T for i in range(n)])  # (m n, l)
    P = X[ts + lag].T
    F = (P @ D.T) @ np.linalg.inv(D @ D.T + alpha * np.eye(D.shape[0]))
    del D
    te = np.arange(start + l, len(X) - lag)
    H = np.concatenate([X[te - i].T for i in range(n)])
    R = X[te + lag] - (F @ H).T
    R -= R.mean(axis=1, keepdims=True)
    med = float(np.median(np.sqrt((R ** 2).mean(axis=1))))
    return time.perf_counter() - t, med


def naive_ci(X: np.ndarray, l: int, n: int, lag: int, res: dict) -> float:  # noqa: E741
    """Seconds of the naive bootstrap of the hold's and the EOF's medians: sort every one of
    the same number of resamples with the same blocks (the EOF series stands in for the
    integrator's: the same length and block)."""
    from telemetry_tools.control.bootstrap import resampled_medians
    from telemetry_tools.control.metrics import rms

    a, b = res["eval_frames"][0] - lag, res["eval_frames"][1] - lag
    hold = rms(np.asarray(X[a + lag:b + lag], np.float64) - X[a:b])
    draws, blocks = res["bootstrap"]["draws"], res["bootstrap"]["block_frames"]
    t = time.perf_counter()
    rng = np.random.default_rng(0)
    for name in blocks:
        resampled_medians(hold, blocks[name], draws, rng)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="default scenario only")
    ap.add_argument("--no-naive", action="store_true", help="skip the naive dense baseline")
    args = ap.parse_args()
    os.environ.setdefault("RERUN_ANALYTICS", "off")
    from telemetry_tools.log.reader import LogReader
    from telemetry_tools.playback.telemetry import RAD2_500NM_IN_NM2, load

    cases = [("default.toml (24 px, m = 448)", "default.toml", 60000, 5)]
    if not args.quick:
        cases.append(("paper r0 15 cm 11 m/s (48 px, m = 1804)", "paper_r0-15cm_v11.toml",
                      60000, 5))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for label, scen, l, n in cases:  # noqa: E741
            from importlib.resources import files

            src = str(files("telemetry_tools.sample_data") / scen)
            log = d / f"{scen}.mcap"
            t_ing, rss_ing, _ = run([*TT, "ingest", src, "-o", str(log), "--quiet"], d)
            t_rep, rss_rep, out = run([*TT, "replay", str(log), "--l", str(l), "--n", str(n),
                                       "--json", "--quiet", "--rrd", str(d / "r.rrd"),
                                       "--force"], d)
            res = json.loads(out)
            med = {k: v["median_rms_nm"] for k, v in res["controllers"].items()}
            row = {"case": label, "frames": res["eval_frames"][1], "l": l, "n": n,
                   "ingest_s": t_ing, "replay_s": t_rep, "replay_peak_GB": rss_rep,
                   "eof_nm": med["eof"], "hold_nm": med["no_prediction"],
                   "integ_nm": med["integrator"]}
            row["ci_s"] = res["timings_s"]["bootstrap"]
            row["ci_blocks"] = res["bootstrap"]["block_frames"]
            tel = load(LogReader(log))
            row.update(ci_naive_s=naive_ci(tel.X, l, n, 2, res))
            if not args.no_naive:
                t_naive, med_naive = naive(tel.X, l, n, 2, RAD2_500NM_IN_NM2)
                row.update(naive_s=t_naive, naive_eof_nm=med_naive)
            rows.append(row)
            print(f"done: {label}", file=sys.stderr)

    print("\nEnd-to-end replay (wall clock, 2-core machine; targets: ingest ≤ 10 s, replay ≤ 15 s"
          " on the default scenario, peak ≤ 2 GB at 48 px n = 5)\n")
    head = (f"{'case':<42}{'frames':>8}{'l':>7}{'n':>3}{'ingest s':>10}{'replay s':>10}"
            f"{'peak GB':>9}{'EOF nm':>8}{'hold nm':>9}{'integ nm':>9}{'naive s':>9}"
            f"{'naive/tt':>9}")
    print(head)
    print("-" * len(head))
    for r in rows:
        naive_cols = (f"{r['naive_s']:>9.1f}{r['naive_s'] / r['replay_s']:>8.1f}×"
                      if "naive_s" in r else f"{'—':>9}{'—':>9}")
        print(f"{r['case']:<42}{r['frames']:>8}{r['l']:>7}{r['n']:>3}{r['ingest_s']:>10.1f}"
              f"{r['replay_s']:>10.1f}{r['replay_peak_GB']:>9.2f}{r['eof_nm']:>8.2f}"
              f"{r['hold_nm']:>9.2f}{r['integ_nm']:>9.2f}" + naive_cols)
    for r in rows:
        if "naive_eof_nm" in r:
            print(f"check ({r['case']}): naive EOF median {r['naive_eof_nm']:.3f} nm vs tt "
                  f"{r['eof_nm']:.3f} nm")
    print("\nConfidence intervals of the medians (in the replay above; tt replay --ci-draws 0 "
          "skips them)\n")
    head = f"{'case':<42}{'CIs s':>8}{'of replay':>10}{'naive CIs s':>12}{'naive/tt':>9}  blocks"
    print(head)
    print("-" * (len(head) + 30))
    for r in rows:
        nv = (f"{r['ci_naive_s']:>12.2f}{r['ci_naive_s'] / max(r['ci_s'], 1e-9):>8.1f}×"
              if "ci_naive_s" in r else f"{'—':>12}{'—':>9}")
        print(f"{r['case']:<42}{r['ci_s']:>8.2f}{r['ci_s'] / r['replay_s']:>10.1%}" + nv
              + f"  {r['ci_blocks']}")
    print(f"(self peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6:.2f} GB)")


if __name__ == "__main__":
    main()
