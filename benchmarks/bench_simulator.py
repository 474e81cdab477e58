"""Frozen-flow simulator speed: our extruded screen against HCIPy's InfiniteAtmosphericLayer.

Same geometry for every row: 10 m pupil, r0 = 10 cm at 500 nm, one 10 m/s layer, 1 kHz, sampled
at 24 and 48 px across. Rows:

- ``tt simulate``: ``sim.frozen_flow.simulate`` as ``tt ingest`` runs it (frozen flow with
  sub-pixel "box" motion: a fine screen moved by whole fine rows and averaged over each pixel,
  circular mask, piston / tip / tilt removed, float32 OPD in nm);
- ``FrozenFlow.step``: the raw phase screens alone (no mask, no mode removal), box motion and
  the legacy ``motion="bilinear"`` (bilinear interpolation, HCIPy's method);
- ``hcipy``: ``InfiniteAtmosphericLayer`` stepped frame by frame as its documentation shows
  (``layer.t = t; layer.phase_for(500e-9)``), with its default sub-pixel interpolation (the
  physics of our legacy bilinear mode; box motion does more work per frame); raw phase only, so
  the comparison favours HCIPy. HCIPy's kriging matrices do
  not exist for an infinite outer scale, so it runs with L0 = 1 km (near Kolmogorov);
- ``hcipy, no interpolation``: the same layer with ``use_interpolation=False``: whole-pixel
  jumps (the screen stands still for ~20-40 frames, then moves a pixel), shown for reference only.

Times are the best of ``--repeat`` runs after one warm-up block; ``build`` is the set-up time
(covariance / kriging matrices). The ratio is frames/s over HCIPy's (interpolating) frames/s.

    python benchmarks/bench_simulator.py
    python benchmarks/bench_simulator.py --quick
"""

from __future__ import annotations

import argparse
import platform
import time
import warnings

import numpy as np
from _timing import best

DIAMETER = 10.0
R0 = 0.10
SPEED = 10.0
RATE = 1000.0


def scenario(n_pix: int, frames: int):
    from telemetry_tools.optics.turbulence import Layer
    from telemetry_tools.scenarios.frozen_flow import Scenario

    return Scenario(layers=(Layer(r0=R0, speed=SPEED),), diameter=DIAMETER, n_pix=n_pix,
                    rate=RATE, frames=frames, seed=1)


def bench_ours(n_pix: int, frames: int, repeat: int) -> list[tuple[str, float, int, float]]:
    from telemetry_tools.optics import screens
    from telemetry_tools.sim.frozen_flow import make_flow, simulate

    screens._MATRICES.clear()       # the first build pays for the kriging matrices
    t = time.perf_counter()
    flow = make_flow(scenario(n_pix, frames))
    build = time.perf_counter() - t
    flow.step(1000)
    rows = []

    out = np.empty((1000, n_pix, n_pix))

    def step() -> None:
        # 1000-frame blocks into one buffer (one giant array would measure page faults)
        for _ in range(frames // 1000):
            flow.step(1000, out=out)

    rows.append(("FrozenFlow.step (raw phase)", build, frames, best(step, repeat)))

    legacy = make_flow(scenario(n_pix, frames).replace(motion="bilinear"))
    legacy.step(1000)

    def step_legacy() -> None:
        for _ in range(frames // 1000):
            legacy.step(1000, out=out)

    rows.append(('FrozenFlow.step, motion="bilinear" (legacy)', 0.0, frames,
                 best(step_legacy, repeat)))

    def sim() -> None:
        # a fresh simulator each time, as in `tt ingest` (matrices cached from the build above)
        gen = simulate(scenario(n_pix, frames + 1000), block=1000)
        next(gen)  # warm-up block
        for _ in gen:
            pass

    rows.insert(0, ("tt simulate (mask, PTT removed, nm f32)", build, frames, best(sim, repeat)))
    return rows


def bench_hcipy(n_pix: int, frames: int, repeat: int, interpolate: bool
                ) -> tuple[str, float, int, float]:
    import hcipy

    grid = hcipy.make_pupil_grid(n_pix, DIAMETER)
    cn2 = hcipy.Cn_squared_from_fried_parameter(R0, 500e-9)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = time.perf_counter()
        layer = hcipy.InfiniteAtmosphericLayer(grid, cn2, L0=1000.0, velocity=SPEED, seed=1,
                                               use_interpolation=interpolate)
        build = time.perf_counter() - t
        state = {"i": 0}

        def run(k: int) -> None:
            i0 = state["i"]
            for i in range(i0 + 1, i0 + k + 1):
                layer.t = i / RATE
                layer.phase_for(500e-9)
            state["i"] = i0 + k

        run(100)
        dt = best(lambda: run(frames), repeat)
    label = "hcipy InfiniteAtmosphericLayer" + ("" if interpolate else ", no interpolation")
    return label, build, frames, dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames, one repeat")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    repeat = 1 if args.quick else args.repeat
    ours_frames = 5000 if args.quick else 30000
    hcipy_frames = 300 if args.quick else 2000

    import hcipy
    import scipy

    from telemetry_tools import __version__

    print(f"# simulator frames/s: D = {DIAMETER:g} m, r0 = {R0:g} m, one {SPEED:g} m/s layer, "
          f"{RATE:g} Hz; best of {repeat}")
    print(f"# telemetry_tools {__version__}, hcipy {hcipy.__version__}, numpy {np.__version__}, "
          f"scipy {scipy.__version__}, {platform.processor() or platform.machine()}")
    header = f"{'px':>3}  {'implementation':<48} {'build s':>8} {'frames':>7} {'s':>7} " \
             f"{'frames/s':>10} {'vs hcipy':>9}"
    print(header)
    print("-" * len(header))
    summary = []
    for n_pix in (24, 48):
        rows = bench_ours(n_pix, ours_frames, repeat)
        ref = bench_hcipy(n_pix, hcipy_frames, repeat, interpolate=True)
        raw = bench_hcipy(n_pix, hcipy_frames * 5, repeat, interpolate=False)
        ref_fps = ref[2] / ref[3]
        for label, build, frames, dt in [*rows, ref, raw]:
            fps = frames / dt
            print(f"{n_pix:>3}  {label:<48} {build:>8.3f} {frames:>7} {dt:>7.3f} "
                  f"{fps:>10,.0f} {fps / ref_fps:>8.1f}x")
        summary.append((n_pix, rows[0][2] / rows[0][3] / ref_fps))
    print()
    for n_pix, ratio in summary:
        verdict = "meets" if ratio >= 3.0 else "BELOW"
        print(f"# {n_pix} px: tt simulate is {ratio:.1f}x HCIPy's frames/s ({verdict} the 3x "
              "target)")


if __name__ == "__main__":
    main()
