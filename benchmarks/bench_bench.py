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
5. EOF inside the loop (the closed-loop check's EOF branch, one BLAS thread): ms a frame of
   ``ClosedLoop.run_predictive`` (one d-column product per history block of the filter)
   against the per-frame ``ClosedLoop.run`` (one mat-vec a frame), float32 and float64.
4. ``--end-to-end [--baseline-rev REV]``: ``tt ingest sample_data/bench_seal.toml`` (70 000
   frames; wall time and peak RSS of the fresh process and the SHA-256 of the log) and ``tt replay`` of it
   without the check, with it, and with the focal metrics, each a fresh process; with
   ``--baseline-rev`` the same commands run on the code of that git revision in the same run
   (old/new ratios, and whether the old code wrote the same log bytes). Then, in process, the
   closed-loop check alone on the replay's filter and POL latency: the straightforward way
   (``reference=True``: every frame formed, the EOF branch re-simulated on the default BLAS
   threads) against the fast one, with the largest relative difference of their numbers; and
   the fast one started from the log's emulator checkpoint (the ingest stores one per block)
   against the fast one run from frame 0 (their numbers must be bit-equal), with the bytes the
   checkpoints add to the log.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _timing import file_sha256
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
    ap.add_argument("--baseline-rev", default=None, metavar="REV",
                    help="with --end-to-end: also run the code of git revision REV (e.g. cc79ea2) "
                         "in the same run: times, ratios and whether the logs are identical")
    args = ap.parse_args()
    if args.end_to_end:
        end_to_end(args.baseline_rev)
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

    predictive_table(sc, args.naive_frames)


def predictive_table(sc, frames: int = 2000, n: int = 5) -> None:
    """Table 5: EOF inside the loop (the closed-loop check's EOF branch), one BLAS thread:
    ``ClosedLoop.run_predictive`` (the d predictions of a step as one d-column product per
    (m, m) history block, the filter read once per d frames) against the per-frame loop
    ``ClosedLoop.run`` (one mat-vec with the whole (m, m·n) filter a frame), the same filter
    and disturbance, in float32 and float64."""
    from threadpoolctl import threadpool_limits

    from telemetry_tools.control.loop import ClosedLoop, PredictiveController

    b = Bench(sc)
    m = b.m
    rng = np.random.default_rng(3)
    # a stable filter (a damped mix of the last frames, weights summing to 0.9) of the
    # paper's shape
    w = 0.5 ** np.arange(n)
    F = np.hstack([v * np.eye(m) for v in 0.9 * w / w.sum()])
    F += 1e-3 * rng.standard_normal(F.shape)
    y = rng.standard_normal((frames, m)).cumsum(axis=0)
    print(f"\n5. EOF in the loop, m = {m}, n = {n} (filter {m} x {m * n}), latency "
          f"{sc.latency:g}, {frames} frames, one BLAS thread")
    print(f"{'implementation':<42}{'ms/frame':>10}{'ratio':>8}{'max rel diff':>14}")
    with threadpool_limits(limits=1, user_api="blas"):
        for dt in (np.float32, np.float64):
            out = {}
            for how in ("run", "run_predictive"):
                def go(how=how, dt=dt):
                    loop = ClosedLoop(b.interaction_matrix, b.control_matrix, sc.latency)
                    ctl = PredictiveController(F, n, dtype=dt)
                    return getattr(loop, how)(y, ctl).commands
                out[how] = _timed(go, 3)
            (t_run, c_run), (t_fast, c_fast) = out["run"], out["run_predictive"]
            diff = float(np.abs(c_fast - c_run).max() / np.abs(c_run).max())
            name = np.dtype(dt).name
            print(f"{'run_predictive (block products), ' + name:<42}"
                  f"{1e3 * t_fast / frames:>10.4f}{1.0:>8.2f}{diff:>14.1e}")
            print(f"{'run (one mat-vec a frame), ' + name:<42}"
                  f"{1e3 * t_run / frames:>10.4f}{t_run / t_fast:>8.2f}")


def _old_tree(rev: str, tmp: str) -> str | None:
    """``telemetry_tools`` of git revision ``rev`` extracted under ``tmp`` (for PYTHONPATH), or
    None when git cannot give it (not a checkout, unknown revision)."""
    import io
    import subprocess
    import tarfile
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    try:
        tar = subprocess.run(["git", "-C", str(root), "archive", rev, "telemetry_tools",
                              "schemas"], check=True, capture_output=True).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        print(f"# --baseline-rev {rev}: git archive failed ({exc}); old code not run")
        return None
    dest = Path(tmp) / f"old-{rev}"
    with tarfile.open(fileobj=io.BytesIO(tar)) as tf:
        tf.extractall(dest, filter="data")
    return str(dest)


def end_to_end(baseline_rev: str | None = None) -> None:
    """Table 4: bench ingest and ``tt replay`` with the closed-loop check, old way / new way."""
    import hashlib
    import os
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    import telemetry_tools as tt
    from telemetry_tools.experiments.closed_loop import closed_loop_check_for_log
    from telemetry_tools.log.checkpoints import checkpoint_frame
    from telemetry_tools.log.reader import LogReader

    def channels_sha(path: Path) -> str:
        # the channels' frames, times and values (not the attachments: the checkpoints)
        h = hashlib.sha256()
        with LogReader(path) as r:
            for topic in sorted(r.channels):
                h.update(topic.encode())
                for blk in r.iter_blocks(topic):
                    h.update(blk.frames.tobytes())
                    h.update(blk.times_ns.tobytes())
                    h.update(np.ascontiguousarray(blk.data).tobytes())
        return h.hexdigest()

    with tempfile.TemporaryDirectory() as tmp:
        here = str(Path(__file__).resolve().parent.parent)
        trees = {"new": here}
        if baseline_rev:
            old = _old_tree(baseline_rev, tmp)
            if old:
                trees["old"] = old

        rss: dict[str, float] = {}

        def tt_cli(tree: str, *argv: str, rss_key: str | None = None) -> float:
            env = dict(os.environ, RERUN_ANALYTICS="off", PYTHONPATH=tree)
            t = time.perf_counter()
            proc = subprocess.Popen([sys.executable, "-m", "telemetry_tools", *argv], env=env,
                                    cwd=tmp, stdout=subprocess.DEVNULL)
            # wait4: this child's own peak RSS (getrusage(RUSAGE_CHILDREN) is the largest of
            # all children so far)
            _, status, usage = os.wait4(proc.pid, 0)
            proc.returncode = os.waitstatus_to_exitcode(status)
            if proc.returncode:
                raise subprocess.CalledProcessError(proc.returncode, argv)
            if rss_key:
                rss[rss_key] = usage.ru_maxrss / 1024.0          # KiB -> MiB on Linux
            return time.perf_counter() - t

        src = str(default_bench_path())
        logs, t_ing = {}, {}
        for who, tree in trees.items():     # the same SOURCE string: the same metadata
            logs[who] = Path(tmp) / f"bench-{who}.mcap"
            t_ing[who] = tt_cli(tree, "ingest", src, "-o", str(logs[who]), "-q", rss_key=who)
        shas = {who: file_sha256(p) for who, p in logs.items()}
        log = logs["new"]
        replays = {}
        for label, extra in (("--no-focal --closed-loop off", ["--no-focal", "--closed-loop",
                                                               "off"]),
                             ("--no-focal (with the check)", ["--no-focal"]),
                             ("(focal metrics and the check)", [])):
            replays[label] = {who: tt_cli(tree, "replay", str(log), "-q", "--rrd", "", *extra)
                              for who, tree in trees.items()}

        # In process, the check alone on the replay's filter and POL latency: the old way
        # (reference=True) against the new, in the same run.
        res = tt.replay(log, closed_loop="off", rrd=None, focal=False)
        meta = tt.load(log, stop=1).metadata
        kw = dict(l=60000, n=5, alpha=res.eof_info["alpha_abs"], lag=2, eval_frames=10000,
                  model=res.model, latency=float(meta["pol"]["latency_frames"]),
                  trained_on=res.frame_range(res.split.train_frames))
        t_ref, ref = _timed(lambda: closed_loop_check_for_log(meta, reference=True, **kw))
        t_new, new = _timed(lambda: closed_loop_check_for_log(meta, **kw))
        t_ck, ck = _timed(lambda: closed_loop_check_for_log(meta, path=log, **kw))
        chan = {who: channels_sha(p) for who, p in logs.items()}
        with LogReader(log) as r:
            ck_bytes = sum(a.data_size for a in r.attachment_indexes
                           if checkpoint_frame(a.name) is not None)
            ck_count = sum(checkpoint_frame(a.name) is not None for a in r.attachment_indexes)
        sizes = {who: p.stat().st_size for who, p in logs.items()}
        size = sizes["new"]

    print("\n4. end to end, default bench (70 000 frames; wall clock of fresh processes on a "
          "shared machine)")
    old_col = "old" in trees
    print(f"{'step':<52}{'new s':>8}" + (f"{'old s':>8}{'old/new':>8}" if old_col else ""))

    def row(label: str, t: dict[str, float]) -> None:
        line = f"{label:<52}{t['new']:>8.1f}"
        if old_col:
            line += f"{t['old']:>8.1f}{t['old'] / t['new']:>8.2f}"
        print(line)

    row("tt ingest bench_seal.toml", t_ing)
    row("tt ingest bench_seal.toml: peak RSS (MiB, not s)", rss)
    for label, t in replays.items():
        row("tt replay " + label, t)
    print(f"{'closed-loop check alone (replay filter), in process':<52}{t_new:>8.1f}"
          f"{t_ref:>8.1f}{t_ref / t_new:>8.2f}   (old = reference=True, same run)")
    print(f"{'closed-loop check alone, from the log checkpoint':<52}{t_ck:>8.1f}"
          f"{t_new:>8.1f}{t_new / t_ck:>8.2f}   (old = the same fast check from frame 0)")
    cd = ck.as_dict()
    print(f"# checkpoint: {cd['emulator']}; {ck_count} checkpoints, {ck_bytes:,} B "
          f"({100 * ck_bytes / size:.1f} % of the {size:,} B log); numbers bit-equal to the "
          f"run from frame 0: " + ("yes" if all(cd[k] == v for k, v in new.as_dict().items()
                                               if k != "emulator") else "NO"))
    rd, nd = ref.as_dict(), new.as_dict()
    nums = [k for k, v in rd.items() if isinstance(v, float)]

    def apart(keys: list[str]) -> float:
        return max((abs(nd[k] / rd[k] - 1) if rd[k] else abs(nd[k]) for k in keys), default=0.0)

    # The fast check's EOF branch runs its filter product in float32 (tested bound 1e-4).
    in_loop = [k for k in nums if k.startswith("eof_closed_loop") or k == "gain_closed_loop"]
    worst = apart([k for k in nums if k not in in_loop])
    same = {who: "yes" if shas[who] == shas["new"] else "NO" for who in shas}
    print(f"# log sha256 {shas['new']}" + (f"; old code's log identical: {same['old']}"
                                             if old_col else ""))
    if old_col:
        print("# the channels (frames, times, values) of the old code's log identical: "
              + ("yes" if chan["old"] == chan["new"] else "NO")
              + f"; the log is {size - sizes['old']:+,} B")
    print(f"# the check's numbers, new against old: at most {worst:.1e} relative apart "
          f"({len(nums) - len(in_loop)} values); EOF in the loop ({nd.get('loop_filter_dtype')} "
          f"filter product): {apart(in_loop):.1e} ({len(in_loop)} values, bound 1e-4)")


if __name__ == "__main__":
    main()
