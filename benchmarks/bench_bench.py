"""Benchmark the bench emulator, POL reconstruction and the latency scan.

    python benchmarks/bench_bench.py [--frames 20000]

Prints three tables (the SEAL-like default: 24 actuators across, m = 448, 632 slopes):
1. Emulator frames/s (turbulence, noise, sensing and the integrator loop, everything the log
   needs) for our blocked emulator (turbulence and noise in blocks, the integrator mode by mode
   with ``lfilter``) against a naive per-frame loop (one WFS measurement, reconstruction and
   command per frame, the same physics), checked equal on the same frames. Target ≥ 5 000
   frames/s on 2 cores.
2. POL reconstruction frames/s: ``reconstruct`` (blocked GEMMs, exact command gather)
   against a per-frame loop, checked equal.
3. Latency scan: ``estimate_latency`` time (closed-form minimum over 1 … 6 frames) and the
   latency it finds, for a whole and a fractional simulated latency.
4. ``--end-to-end``: ``tt ingest sample_data/bench_seal.toml`` (70 000 frames; wall time of the
   fresh process and the SHA-256 of the log, which the writer's block encoding must not change)
   and ``tt replay`` of it with the closed-loop check: the replay alone, then the check as it was
   (it re-runs the latency scan and trains its own EOF: the baseline) against the check given the
   replay's filter and POL latency (what ``tt replay`` does now), in the same run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _timing import timed as _timed

from telemetry_tools.control.latency import estimate_latency, split_latency
from telemetry_tools.control.pol import reconstruct
from telemetry_tools.scenarios.bench import default_bench_path, load_bench_scenario
from telemetry_tools.sim.bench import Bench


def naive_bench(bench: Bench, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame by frame: turbulence, slopes = D (x − c_a) + n, r = R s, c = c + g r."""
    D, R = bench.interaction_matrix, bench.control_matrix
    d, f = split_latency(bench.scenario.latency)
    g = bench.scenario.gain
    hist = [np.zeros(bench.m) for _ in range(d + 1)]      # c(t − 1 − j), newest first
    c = np.zeros(bench.m)
    slopes = np.empty((frames, bench.n_slopes))
    cmds = np.empty((frames, bench.m))
    for t in range(frames):
        x, noise = bench.disturbance(1)
        ca = (1 - f) * hist[d - 1] + f * hist[d] if f else hist[d - 1]
        s = D @ (x[0] - ca) + noise[0]
        c = c + g * (R @ s)
        hist = [c] + hist[:-1]
        slopes[t], cmds[t] = s, c
    return slopes, cmds


def naive_pol(slopes, commands, R, latency):
    d, f = split_latency(latency)
    out = []
    for t in range(d + (1 if f else 0), slopes.shape[0]):
        ca = (1 - f) * commands[t - d] + (f * commands[t - d - 1] if f else 0.0)
        out.append(R @ slopes[t] + ca)
    return np.array(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20000)
    ap.add_argument("--naive-frames", type=int, default=2000)
    ap.add_argument("--end-to-end", action="store_true",
                    help="only table 4: bench ingest and tt replay with the closed-loop check")
    args = ap.parse_args()
    if args.end_to_end:
        end_to_end()
        return
    sc = load_bench_scenario(default_bench_path())
    F, Fn = args.frames, args.naive_frames

    print(f"1. emulator, m = 448 actuators, 632 slopes, integrator g = {sc.gain}, latency "
          f"{sc.latency:g}")
    print(f"{'implementation':<34}{'frames':>8}{'seconds':>10}{'frames/s':>11}{'ratio':>8}")
    t0 = time.perf_counter()
    Bench(sc)
    setup = time.perf_counter() - t0

    def ours(k):
        b = Bench(sc)
        b.step(sc.block)                              # start-up of the turbulence, not timed
        t = time.perf_counter()
        done = 0
        while done < k:
            blk = b.step(min(sc.block, k - done))
            done += blk.frames.size
        return time.perf_counter() - t

    t_ours = min(ours(F) for _ in range(2))
    # Both from a flat mirror at frame 0 (the naive loop keeps no other state).
    b1, b2 = Bench(sc), Bench(sc)
    t_naive, (s_n, c_n) = _timed(lambda: naive_bench(b2, Fn))
    blk = b1.step(Fn)
    err = float(np.abs(blk.slopes - s_n).max())
    r_ours, r_naive = F / t_ours, Fn / t_naive
    print(f"{'blocked (modal lfilter)':<34}{F:>8}{t_ours:>10.3f}{r_ours:>11.0f}{1.0:>8.1f}")
    print(f"{'naive per-frame loop':<34}{Fn:>8}{t_naive:>10.3f}{r_naive:>11.0f}"
          f"{r_naive / r_ours:>8.3f}")
    print(f"(bench set-up: poke matrix, Tikhonov, modes: {setup:.2f} s; the loops differ by "
          f"{err:.1e} nm (slopes) on the naive frames)")

    print(f"\n2. POL reconstruction (commands method), {F} frames")
    print(f"{'implementation':<34}{'frames':>8}{'seconds':>10}{'frames/s':>11}{'ratio':>8}")
    b = Bench(sc)
    run = b.step(F)
    R = b.control_matrix
    for lat in (2.0, 2.3):
        t_pol, (pf, P) = _timed(lambda lat=lat: reconstruct(run.slopes, run.commands, R,
                                                                  lat, dtype=np.float64), 3)
        t_nv, Pn = _timed(lambda lat=lat: naive_pol(run.slopes[:Fn], run.commands[:Fn], R, lat))
        err = float(np.abs(P[:len(Pn)] - Pn).max())
        print(f"{'reconstruct, latency ' + format(lat, 'g'):<34}{F:>8}{t_pol:>10.3f}"
              f"{F / t_pol:>11.0f}{1.0:>8.1f}")
        print(f"{'naive per-frame, latency ' + format(lat, 'g'):<34}{Fn:>8}{t_nv:>10.3f}"
              f"{Fn / t_nv:>11.0f}{(Fn / t_nv) / (F / t_pol):>8.3f}   (max diff {err:.1e} nm)")

    print("\n3. latency scan (1 … 6 frames, slope-space criterion, closed-form minimum)")
    print(f"{'simulated':>10}{'frames':>8}{'seconds':>10}{'estimated':>11}{'contrast':>10}")
    for lat in (2.0, 2.3):
        b = Bench(sc.replace(latency=lat))
        run = b.step(F)
        t_est, est = _timed(lambda run=run, b=b: estimate_latency(
            run.slopes, run.commands, b.control_matrix, interaction_matrix=b.interaction_matrix))
        print(f"{lat:>10g}{F:>8}{t_est:>10.3f}{est.latency:>11.4f}{est.contrast():>10.1f}")


def end_to_end() -> None:
    """Table 4: bench ingest and ``tt replay`` with the closed-loop check, check before / now."""
    import hashlib
    import os
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    import telemetry_tools as tt
    from telemetry_tools.experiments.closed_loop import closed_loop_check_for_log

    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "bench.mcap"
        env = dict(os.environ, RERUN_ANALYTICS="off")
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "telemetry_tools", "ingest", str(default_bench_path()),
                        "-o", str(log), "-q"], check=True, env=env)
        t_ing = time.perf_counter() - t
        h = hashlib.sha256()
        with open(log, "rb") as fh:
            while piece := fh.read(1 << 24):
                h.update(piece)
        t = time.perf_counter()
        res = tt.replay(log, closed_loop="off", rrd=None)
        t_rep = time.perf_counter() - t
        kw = dict(l=60000, n=5, alpha=res.eof_info["alpha_abs"], lag=2, eval_frames=10000)
        meta = tt.load(log, stop=1).metadata
        t_own, own = _timed(lambda: closed_loop_check_for_log(meta, **kw))
        lat = float(meta["pol"]["latency_frames"])
        t_new, new = _timed(lambda: closed_loop_check_for_log(meta, model=res.model, latency=lat,
                                                              **kw))
    print("\n4. end to end, default bench (70 000 frames; wall clock, shared machine)")
    print(f"{'step':<58}{'seconds':>9}{'ratio':>7}")
    print(f"{'tt ingest bench_seal.toml (fresh process)':<58}{t_ing:>9.1f}")
    print(f"{'tt replay, closed-loop check off':<58}{t_rep:>9.1f}")
    print(f"{'check as before (own latency scan + EOF training)':<58}{t_own:>9.1f}{1.0:>7.1f}")
    print(f"{'check with the replay filter and POL latency (now)':<58}{t_new:>9.1f}"
          f"{t_own / t_new:>7.1f}")
    print(f"{'tt replay with the check, now (replay + check)':<58}{t_rep + t_new:>9.1f}")
    worst = max(abs(getattr(new, k) / getattr(own, k) - 1) for k in (
        "eof_closed_loop_nm", "eof_replay_nm", "eof_closed_loop_true_nm"))
    same = all(getattr(new, k) == getattr(own, k) for k in (
        "integrator_closed_loop_nm", "integrator_replay_nm", "hold_replay_nm"))
    print(f"# log sha256 {h.hexdigest()}; EOF medians of the check differ by at most "
          f"{worst:.1e} relative (another filter: trained on the log's float32 POL 6 frames "
          f"earlier); integrator and hold numbers identical: {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()
