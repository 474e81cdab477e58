"""Benchmark the focal-plane metrics: long-exposure PSF + perfect coronagraph of many frames.

    python benchmarks/bench_focal.py [--frames 10000] [--pix 48] [--pad 4]

``FocalPlane.analyse`` (batched ``scipy.fft`` on all cores, the FFT pruned to the pupil's rows,
PSF and coronagraphic image from one FFT per frame) against the obvious loop: one
``np.fft.fft2`` of the zero-padded field per frame for the PSF and one more for the
coronagraph. The naive loop runs on a subset of the frames and is extrapolated linearly (marked);
both long exposures are compared on that subset.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from _timing import timed

from telemetry_tools.optics.focal import FocalPlane
from telemetry_tools.optics.pupil import circular_mask


def naive(mask: np.ndarray, opd: np.ndarray, lam: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame 2-D FFTs of the padded field; PSF and coronagraph each their own FFT."""
    a = mask.astype(np.float64)
    ny, nx = mask.shape
    ref = np.abs(np.fft.fft2(a, s=(n, n))) ** 2
    peak = ref.max()
    psf = np.zeros((n, n))
    coro = np.zeros((n, n))
    for row in opd:
        e = np.zeros((ny, nx), complex)
        e[mask] = np.exp(2j * np.pi * row.astype(np.float64) / lam)
        psf += np.abs(np.fft.fft2(e, s=(n, n))) ** 2
        ec = e - a * (e[mask].sum() / a.sum())
        coro += np.abs(np.fft.fft2(ec, s=(n, n))) ** 2
    k = len(opd)
    return np.fft.fftshift(psf) / (k * peak), np.fft.fftshift(coro) / (k * peak)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--pix", type=int, nargs="+", default=[24, 48])
    ap.add_argument("--pad", type=float, default=4.0)
    ap.add_argument("--naive-frames", type=int, default=500)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    lam = 1650.0
    print(f"Long-exposure PSF + perfect coronagraph + per-frame Strehl and dark zone, "
          f"{args.frames} frames, pad ×{args.pad:g}, complex128, {os.cpu_count()} cores "
          f"(times in s; load average {os.getloadavg()[0]:.1f} at the start: the machine is "
          "shared, so these are measured under load)")
    hdr = (f"{'pupil px':>8} {'m':>6} {'focal N':>8} {'ours':>8} {'frames/s':>10} "
           f"{'naive':>9} {'':15} {'ratio':>7} {'max rel diff':>12}")
    print(hdr)
    print("-" * len(hdr))
    for pix in args.pix:
        mask = circular_mask(pix)
        m = int(mask.sum())
        opd = (rng.standard_normal((args.frames, m)) * 30.0).astype(np.float32)
        fp = FocalPlane(mask, lam, pad=args.pad)
        t_ours, res = timed(lambda fp=fp, opd=opd: fp.analyse(opd, dark_zone=(3, 10)))
        k = min(args.naive_frames, args.frames)
        t0 = time.perf_counter()
        psf_n, coro_n = naive(mask, opd[:k], lam, fp.n)
        t_naive = (time.perf_counter() - t0) * args.frames / k
        sub = fp.analyse(opd[:k])
        diff = max(float(np.abs(sub.psf - psf_n).max() / psf_n.max()),
                   float(np.abs(sub.coronagraph - coro_n).max() / coro_n.max()))
        print(f"{pix:>8} {m:>6} {fp.n:>8} {t_ours:>8.2f} {args.frames / t_ours:>10,.0f} "
              f"{t_naive:>9.2f} {'(extrapolated)':15} {t_naive / t_ours:>6.1f}× {diff:>12.1e}")
        del res


if __name__ == "__main__":
    main()
