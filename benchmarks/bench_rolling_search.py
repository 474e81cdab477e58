"""Rolling EOF search cells: one retrain schedule shared by every blend against one per cell.

``RollingScorer`` (``tt grid --retrain-every K --blend B…``) runs the retraining schedule of each
``(l, n, alpha, K)`` once and applies the blend recursion for every ``b`` to its fresh filters;
the naive way runs ``RollingEOF(..., blend=b).residuals`` per cell, so every blend repeats every
solve. Both are timed in the same run on frozen flow, and their medians compared.
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np
from _timing import timed as _timed

from telemetry_tools.control.metrics import rms
from telemetry_tools.control.rolling import RollingEOF
from telemetry_tools.optics.atmosphere import FrozenFlow, Layer
from telemetry_tools.optics.pupil import circular_mask, mode_basis, remove_modes
from telemetry_tools.search.scorers import RollingScorer
from telemetry_tools.search.space import SearchSpace


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pix", type=int, default=12)
    ap.add_argument("--frames", type=int, default=12_000)
    ap.add_argument("--l", type=int, default=4000)
    ap.add_argument("--n", type=int, default=2)
    ap.add_argument("--every", type=int, default=1000)
    ap.add_argument("--blends", default="1,3,5")
    args = ap.parse_args()
    mask = circular_mask(args.pix)
    flow = FrozenFlow(Layer(r0=0.1, speed=10.0), diameter=1.0, n_pix=args.pix, rate=1000.0,
                      seed=3)
    X = flow.step(args.frames)[:, mask] * (500 / (2 * np.pi))
    X = remove_modes(X, mode_basis(mask))
    lag, n, l, K = 2, args.n, args.l, args.every  # noqa: E741
    alpha = 6332.57
    print(f"rolling EOF cells: m = {X.shape[1]}, n = {n}, l = {l}, K = {K}, "
          f"{args.frames} frames (times in s, measured under load on a shared machine)")
    hdr = f"{'blends':>6} {'retrains':>9} {'shared':>8} {'per cell':>9} {'speed-up':>9} " \
          f"{'max rel diff':>12}"
    print(hdr)
    print("-" * len(hdr))
    for B in (int(v) for v in args.blends.split(",")):
        blends = tuple(np.linspace(0.0, 0.9, B)) if B > 1 else (0.0,)
        space = SearchSpace((l,), (n,), (alpha,), (K,), blends)
        sc = RollingScorer(X, space, lag=lag, keep_series=True)
        start, E = sc.split.start, sc.split.eval
        t0 = start + l
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t_sh, got = _timed(lambda sc=sc, space=space: sc.evaluate(space.cells()), 1)
            t_nv, ref = _timed(lambda blends=blends, t0=t0, E=E: [
                rms(RollingEOF(n=n, alpha=alpha, lag=lag, l=l, every=K, blend=b).residuals(
                    X, t0, t0 + E)) for b in blends], 1)
        rel = max(float(np.abs(g.rms - r).max() / np.abs(r).max())
                  for g, r in zip(got, ref, strict=True))
        print(f"{B:>6} {-(-E // K):>9} {t_sh:>8.2f} {t_nv:>9.2f} {t_nv / t_sh:>8.2f}x "
              f"{rel:>12.1e}")
    print("shared: one schedule per (l, n, alpha, K); per cell: RollingEOF per blend")


if __name__ == "__main__":
    main()
