"""Benchmark AOT FITS ingest (``tt ingest file.fits``) and export (``tt export``) against aotpy itself.

    python benchmarks/bench_aot.py [--frames 10000,60000] [--slopes 640] [--actuators 448]

For each size, an AOT file of one SCAO loop (``slopes`` float32 measurements, ``actuators``
float32 commands, frame numbers and Unix time stamps, 1 kHz, control and interaction matrices)
is written by aotpy from arrays made with a fixed seed (slowly varying AR(1) streams plus noise,
like closed-loop telemetry). Then, best of ``--repeat``:

- ``aotpy read`` - ``AOSystem.read_from_file`` plus one pass over the measurement and command
  data (aotpy maps the FITS data lazily, so without touching it the read would time nothing):
  the floor an AOT importer cannot beat;
- ``tt ingest`` - the whole command (``main(["ingest", ...])``: SHA-256 of the file, aotpy read,
  checks, slopes + commands + pseudo-open-loop ``/pol/commands`` (latency scan on 20 000 frames,
  ``R s + c`` on every frame) written to an MCAP log renamed into place), zstd and uncompressed,
  and zstd on the same file without a control matrix (so no POL channel);
- ``aotpy write`` - ``AOSystem.write_to_file`` of the same arrays from memory: the export floor;
- ``tt export`` - the whole command (log read, AOSystem built, file written atomically).

Ratios are against the floor of the same direction, measured in the same run. frames/s counts
loop frames (one slope vector + one command vector); MB/s is FITS data bytes per second.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def _timed(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def streams(T: int, n_s: int, m: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(T, n_s) slopes and (T, m) commands, float32: AR(1) with pole 0.995 plus white noise."""
    rng = np.random.default_rng(seed)
    out = []
    for width in (n_s, m):
        x = np.empty((T, width), np.float32)
        state = rng.standard_normal(width)
        for i in range(0, T, 4096):
            k = min(4096, T - i)
            noise = rng.standard_normal((k, width))
            for j in range(k):
                state = 0.995 * state + 0.1 * noise[j]
                x[i + j] = state
        x += 0.05 * rng.standard_normal((T, width)).astype(np.float32)
        out.append(x)
    return out[0], out[1]


def build_system(slopes: np.ndarray, commands: np.ndarray, seed: int, matrices: bool = True):
    import aotpy

    T, n_s = slopes.shape
    m = commands.shape[1]
    sv = n_s // 2
    rng = np.random.default_rng(seed + 1)
    frames = np.arange(T) + 1_000_000
    t = aotpy.Time("loop time", frame_numbers=frames.tolist(),
                   timestamps=(1.765e9 + frames / 1000.0).tolist())
    system = aotpy.AOSystem(ao_mode="SCAO", name="bench_aot")
    system.main_telescope = aotpy.MainTelescope("telescope", enclosing_diameter=10.0)
    dm = aotpy.DeformableMirror("DM", telescope=system.main_telescope, n_valid_actuators=m)
    ngs = aotpy.NaturalGuideStar("NGS")
    wfs = aotpy.ShackHartmann("SH", source=ngs, n_valid_subapertures=sv,
                              measurements=aotpy.Image("SLOPES", slopes.reshape(T, 2, sv),
                                                       unit="nm"))
    loop = aotpy.ControlLoop(
        "HO loop", input_sensor=wfs, commanded_corrector=dm, time=t, framerate=1000.0,
        delay=2.0, commands=aotpy.Image("COMMANDS", commands, unit="nm"))
    if matrices:
        loop.control_matrix = aotpy.Image(
            "CM", (rng.standard_normal((m, 2, sv)) / np.sqrt(2 * sv)).astype(np.float32))
        loop.interaction_matrix = aotpy.Image(
            "IM", rng.standard_normal((sv, 2, m)).astype(np.float32))
    system.sources, system.wavefront_sensors = [ngs], [wfs]
    system.wavefront_correctors, system.loops = [dm], [loop]
    return system


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", default="10000,60000", help="comma-separated frame counts")
    ap.add_argument("--slopes", type=int, default=640)
    ap.add_argument("--actuators", type=int, default=448)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--dir", default=None, help="scratch folder (default: a temporary one)")
    args = ap.parse_args()
    import aotpy

    from telemetry_tools.cli import main as tt

    sizes = [int(x) for x in args.frames.split(",")]
    n_s, m = args.slopes, args.actuators
    print(f"AOT FITS ingest / export: {n_s} slopes + {m} commands per frame (float32), 1 kHz, "
          f"frame numbers + Unix time stamps, CM and IM; best of {args.repeat}; "
          f"{os.cpu_count()} CPUs")
    hdr = (f"{'frames':>7} {'FITS MB':>8}  {'step':<22} {'s':>7} {'frames/s':>10} {'MB/s':>7} "
           f"{'x floor':>8} {'out MB':>7}")
    print(hdr)
    print("-" * len(hdr))
    with tempfile.TemporaryDirectory(dir=args.dir) as tmpdir:
        d = Path(tmpdir)
        for T in sizes:
            slopes, commands = streams(T, n_s, m, seed=T)
            system = build_system(slopes, commands, seed=T)
            src = d / f"aot_{T}.fits"
            system.write_to_file(src, overwrite=True)
            bare = d / f"aot_{T}_no_cm.fits"      # no control matrix: no /pol/commands
            build_system(slopes, commands, seed=T, matrices=False).write_to_file(bare)
            data_mb = (slopes.nbytes + commands.nbytes) / 1e6

            def aotpy_read(src=src):
                s = aotpy.AOSystem.read_from_file(src)
                lp = s.loops[0]
                # one pass over the data: byte-swap copies, as any consumer of FITS data does
                a = np.asarray(lp.input_sensor.measurements.data, dtype="<f4")
                b = np.asarray(lp.commands.data, dtype="<f4")
                return float(a[-1].sum() + b[-1].sum())

            def aotpy_write(system=system, out=d / "w.fits"):
                system.write_to_file(out, overwrite=True)

            logs = {c: d / f"aot_{T}_{c}.mcap" for c in ("zstd", "none", "bare")}

            def ingest(c, src=src, logs=logs, bare=bare):
                if c == "bare":
                    src, c = bare, "zstd"
                    out = logs["bare"]
                else:
                    out = logs[c]
                with contextlib.redirect_stdout(io.StringIO()):   # its one-line summary
                    code = tt(["ingest", str(src), "-o", str(out), "--force", "-q",
                               "--compression", c])
                assert code == 0

            def export(src_log=logs["zstd"], out=d / f"back_{T}.fits"):
                with contextlib.redirect_stdout(io.StringIO()):
                    code = tt(["export", str(src_log), "-o", str(out), "--force", "-q"])
                assert code == 0

            floor_r = _timed(aotpy_read, args.repeat)
            t_zstd = _timed(lambda: ingest("zstd"), args.repeat)
            t_none = _timed(lambda: ingest("none"), args.repeat)
            t_bare = _timed(lambda: ingest("bare"), args.repeat)
            floor_w = _timed(aotpy_write, args.repeat)
            t_exp = _timed(export, args.repeat)
            # the exported file must hold the very same commands
            back = aotpy.AOSystem.read_from_file(d / f"back_{T}.fits").loops[0]
            assert np.array_equal(np.asarray(back.commands.data, "<f4"), commands)
            rows = [
                ("aotpy read (floor)", floor_r, floor_r, None),
                ("tt ingest (zstd)", t_zstd, floor_r, logs["zstd"]),
                ("tt ingest (none)", t_none, floor_r, logs["none"]),
                ("tt ingest (zstd, no CM)", t_bare, floor_r, logs["bare"]),
                ("aotpy write (floor)", floor_w, floor_w, d / "w.fits"),
                ("tt export", t_exp, floor_w, d / f"back_{T}.fits"),
            ]
            fits_mb = src.stat().st_size / 1e6
            for label, t, floor, out in rows:
                size = f"{out.stat().st_size / 1e6:7.1f}" if out is not None else f"{'-':>7}"
                print(f"{T:>7} {fits_mb:>8.1f}  {label:<22} {t:>7.2f} {T / t:>10,.0f} "
                      f"{data_mb / t:>7.0f} {t / floor:>8.2f} {size}")
            for p in list(logs.values()) + [d / "w.fits", d / f"back_{T}.fits", src, bare]:
                p.unlink(missing_ok=True)


if __name__ == "__main__":
    main()
