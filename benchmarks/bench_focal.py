"""Benchmark the focal-plane metrics: long-exposure PSF + perfect coronagraph of many frames.

    python benchmarks/bench_focal.py [--frames 10000] [--pix 24 48] [--pad 4] [--log LOG.mcap]

Table 1, ``FocalPlane.analyse`` (long-exposure PSF and coronagraphic image, per-frame Strehl and
dark-zone mean) three ways, in the same run:

* ours: intensities on the autocorrelation grid (M ≥ 2w − 1: 96² for a 48-sample pupil where
  the focal grid is 192²), the coronagraph as a rank-1 update there, blocks of frames on every
  core; with ``--basis`` rows are DM commands and the OPD is formed block by block (as a DM log's
  replay does);
* previous: the path this replaced (one pruned FFT per frame on the N grid, the coronagraph
  from the PSF by cross terms), kept here as the baseline;
* naive: one ``np.fft.fft2`` of the zero-padded field per frame for the PSF and one more for
  the coronagraph, on a subset of the frames and extrapolated linearly (marked).

Under each row, ours with ``precision="float32"`` (complex64 intensity-grid FFTs, what
``tt replay`` runs): its time, the ratio to ours in float64, and its largest relative difference
from float64 in the per-frame dark-zone means and the contrast.

The last columns compare ours and previous with the naive FFTs on that subset: the largest
difference of the coronagraphic image relative to its maximum, and of the per-frame dark-zone
means. Times are wall seconds and, since the machine is shared, also the process's CPU seconds.

Table 2 (``--log``): the focal metrics of ``tt replay LOG`` stage by stage (the replay's own
residuals), with the PSD against scipy.signal.welch in the same run.
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

import numpy as np

from telemetry_tools.optics.focal import FocalPlane
from telemetry_tools.optics.pupil import circular_mask


def naive(mask: np.ndarray, opd: np.ndarray, lam: float, n: int, dz: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame 2-D FFTs of the padded field; PSF and coronagraph each their own FFT."""
    a = mask.astype(np.float64)
    ny, nx = mask.shape
    peak = a.sum() ** 2
    psf = np.zeros((n, n))
    coro = np.zeros((n, n))
    dzm = []
    for row in opd:
        e = np.zeros((ny, nx), complex)
        e[mask] = np.exp(2j * np.pi * row.astype(np.float64) / lam)
        psf += np.abs(np.fft.fft2(e, s=(n, n))) ** 2
        ec = e - a * (e[mask].sum() / a.sum())
        ic = np.fft.fftshift(np.abs(np.fft.fft2(ec, s=(n, n))) ** 2)
        coro += ic
        dzm.append(ic[dz].mean() / peak)
    k = len(opd)
    return np.fft.fftshift(psf) / (k * peak), coro / (k * peak), np.array(dzm)


def previous(fp: FocalPlane, opd: np.ndarray, dark_zone: tuple[float, float]) -> Any:
    """The path ``analyse`` replaced: a pruned N-grid FFT per frame, PSF intensities, and the
    coronagraph from ``|F|² − 2 Re(conj(c) F conj(F_A)) + |c|² |F_A|²``."""
    from threadpoolctl import threadpool_limits

    from telemetry_tools.optics.focal import FocalFrames

    with threadpool_limits(limits=1, user_api="blas"):
        x = np.asarray(opd)
        k, P = x.shape[0], fp.n * fp.n
        fa = fp._fa.ravel()
        fa2 = np.abs(fa) ** 2
        psf, cross, c2 = np.zeros(P), np.zeros(P, dtype=np.complex128), 0.0
        strehl, dz = np.empty(k), np.empty(k)
        sel = fp.dark_zone_mask(dark_zone, shifted=False).ravel()
        w_dz = sel / (sel.sum() * fp.peak)
        v_dz = w_dz * fa.conj()
        a_dz = float(fa2 @ w_dz)
        step = min(fp.batch_rows(), k)
        buf = np.empty((step, fp.n, fp.n), dtype=np.complex128)
        inten = np.empty((step, P))
        ones = np.ones(step)
        for s in range(0, k, step):
            e = fp.pupil_fields(x[s:s + step])
            b = e.shape[0]
            f = fp._fft(e, buf).reshape(b, P)
            c = (e @ fp.a) / fp._aa
            i_psf = inten[:b]
            np.abs(f, out=i_psf)
            np.square(i_psf, out=i_psf)
            psf += ones[:b] @ i_psf
            strehl[s:s + step] = i_psf[:, 0] / fp.peak
            cross += c.conj() @ f
            cc = np.abs(c) ** 2
            c2 += float(cc.sum())
            dz[s:s + step] = i_psf @ w_dz - 2 * (c.conj() * (f @ v_dz)).real + cc * a_dz
        coro = np.maximum(psf - 2 * (cross * fa.conj()).real + c2 * fa2, 0.0)
        scale = 1.0 / (k * fp.peak)
        shape = (fp.n, fp.n)
        return FocalFrames(np.fft.fftshift(psf.reshape(shape)) * scale,
                           np.fft.fftshift(coro.reshape(shape)) * scale, strehl, dz, k)


def clock(fn: Any, *args: Any, **kw: Any) -> tuple[float, float, Any]:
    """Wall and CPU seconds of one call ``fn(*args, **kw)`` and its result."""
    w, c = time.perf_counter(), time.process_time()
    out = fn(*args, **kw)
    return time.perf_counter() - w, time.process_time() - c, out


def table_analyse(args: argparse.Namespace) -> None:
    rng = np.random.default_rng(0)
    lam, zone = 1650.0, (3.0, 10.0)
    print(f"1. FocalPlane.analyse: long-exposure PSF + perfect coronagraph + per-frame Strehl and "
          f"dark zone {zone[0]:g}–{zone[1]:g} λ/D, {args.frames} frames, pad ×{args.pad:g}, "
          f"complex128, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at the "
          "start (a shared machine: measured under load; wall s / CPU s)")
    hdr = (f"{'case':<22}{'m':>6}{'N':>5}{'M':>4}{'ours':>13}{'previous':>13}{'ratio':>7}"
           f"{'naive (extrap.)':>17}{'ratio':>8}{'coro Δ ours':>13}{'prev':>9}{'dz Δ ours':>11}"
           f"{'prev':>9}")
    print(hdr)
    print("-" * len(hdr))
    for pix in args.pix:
        mask = circular_mask(pix)
        m = int(mask.sum())
        fp = FocalPlane(mask, lam, pad=args.pad)
        dz_mask = fp.dark_zone_mask(zone)
        cases = [(f"{pix} px pupil maps", None)]
        if args.basis:
            # A DM's worth of smooth influence functions (Gaussians on a square grid).
            n_act = max(4, pix // 2)
            yy, xx = np.nonzero(mask)
            cy = np.linspace(0, pix - 1, n_act)
            gy, gx = np.meshgrid(cy, cy, indexing="ij")
            width = (pix - 1) / (n_act - 1)
            basis = np.exp(-((yy[None, :] - gy.ravel()[:, None]) ** 2
                             + (xx[None, :] - gx.ravel()[:, None]) ** 2) / (0.8 * width) ** 2)
            basis[basis < 1e-12] = 0.0  # no subnormal numbers (they slow every GEMM down)
            cases.append((f"{pix} px, {basis.shape[0]} act. basis", basis))
        for label, basis in cases:
            if basis is None:
                rows = (rng.standard_normal((args.frames, m)) * 3.0).astype(np.float32)
                opd = rows
            else:
                rows = rng.standard_normal((args.frames, basis.shape[0])) * 3.0
                opd = rows @ basis
            t_ours, c_ours, ours = clock(fp.analyse, rows, zone, basis=basis)
            fp32 = FocalPlane(mask, lam, pad=args.pad, precision="float32")
            t_32, c_32, o32 = clock(fp32.analyse, rows, zone, basis=basis)
            t_prev, c_prev, prev = clock(previous, fp, opd, zone)
            k = min(args.naive_frames, args.frames)
            t_n, _, (psf_n, coro_n, dz_n) = clock(naive, mask, opd[:k], lam, fp.n, dz_mask)
            t_naive = t_n * args.frames / k
            sub_o = fp.analyse(rows[:k], zone, basis=basis)
            sub_p = previous(fp, opd[:k], zone)
            d = [float(np.abs(s.coronagraph - coro_n).max() / coro_n.max()) for s in (sub_o, sub_p)]
            z = [float(np.abs(s.dark_zone / dz_n - 1).max()) for s in (sub_o, sub_p)]
            print(f"{label:<22}{m:>6}{fp.n:>5}{fp._my:>4}{t_ours:>7.2f}/{c_ours:<5.2f}"
                  f"{t_prev:>7.2f}/{c_prev:<5.2f}{t_prev / t_ours:>6.1f}×{t_naive:>11.1f} (e)"
                  f"{t_naive / t_ours:>7.0f}×{d[0]:>13.1e}{d[1]:>9.1e}{z[0]:>11.1e}{z[1]:>9.1e}")
            agree = max(float(np.abs(ours.strehl / prev.strehl - 1).max()),
                        float(np.abs(ours.dark_zone / prev.dark_zone - 1).max()),
                        abs(ours.dark_zone.mean() / prev.dark_zone.mean() - 1))
            print(f"{'':<22}ours vs previous on all frames: per-frame Strehl and dark zone, and "
                  f"the contrast, within {agree:.1e} relative")
            d32 = float(np.abs(o32.dark_zone / ours.dark_zone - 1).max())
            c32 = abs(o32.dark_zone.mean() / ours.dark_zone.mean() - 1)
            print(f"{'':<22}ours float32 FFTs: {t_32:.2f}/{c_32:.2f} s, {t_ours / t_32:.2f}× "
                  f"(CPU {c_ours / c_32:.2f}×) float64; per-frame dark zone within {d32:.1e}, "
                  f"contrast {c32:.1e} relative, Strehl bit-equal: "
                  f"{bool(np.array_equal(o32.strehl, ours.strehl))}")


def table_log(path: str) -> None:
    """Stage by stage: the focal metrics of one replay of ``path``."""
    from scipy.signal import welch

    import telemetry_tools as tt
    import telemetry_tools.playback.focal as pf
    from telemetry_tools.control.temporal import mean_psd

    captured: dict[str, Any] = {}
    inner = pf.focal_metrics

    def capture(tel, resid, truth, config, short_index=None, progress=None):  # noqa: ANN001
        captured.update(tel=tel, resid=resid, truth=truth, config=config, idx=short_index)
        return inner(tel, resid, truth, config, short_index=short_index, progress=progress)

    pf.focal_metrics = capture
    try:
        res = tt.replay(path, closed_loop="off", rrd=None)
    finally:
        pf.focal_metrics = inner
    tel, resid = captured["tel"], captured["resid"]
    geo = pf.pupil_geometry(tel)
    fp = FocalPlane(geo.amplitude, captured["config"].wavelength_nm, captured["config"].pad)
    zone, _ = pf.resolve_dark_zone(captured["config"], geo, fp.extent)
    print(f"\n2. focal metrics of tt replay {path} ({len(resid)} controllers × "
          f"{len(next(iter(resid.values())))} frames, focal grid {fp.n}², intensity grid "
          f"{fp._my}²; load average {os.getloadavg()[0]:.1f}; wall s / CPU s)")
    print(f"{'stage':<52}{'wall':>8}{'CPU':>8}")
    rows = []
    for prec in ("float64", "float32"):
        f = FocalPlane(geo.amplitude, captured["config"].wavelength_nm, captured["config"].pad,
                       precision=prec)
        for name, r in resid.items():
            if geo.basis is not None:
                t, c, _ = clock(f.analyse, r, zone, basis=geo.basis)
            else:
                t, c, _ = clock(lambda x, f=f: f.analyse(geo.to_opd(x), zone), r)
            rows.append((f"analyse {name} ({prec} FFTs)", t, c))
    # The whole focal stage both ways, alternately (old: float64 FFTs and the per-controller
    # modal copies of to_modes; new: what tt replay runs), the same inputs.
    import dataclasses

    cfg = captured["config"]
    old_geo = dataclasses.replace(geo, modes=None)
    for _ in range(2):
        for label, g, prec in (("old", old_geo, "float64"), ("new", geo, "float32")):
            pf_geo = pf.pupil_geometry
            pf.pupil_geometry = lambda _tel, g=g: g
            try:
                t, c, _ = clock(pf.focal_metrics, tel, resid, captured["truth"],
                                dataclasses.replace(cfg, precision=prec),
                                short_index=captured["idx"])
            finally:
                pf.pupil_geometry = pf_geo
            rows.append((f"focal_metrics, {label} way", t, c))
    modal = [geo.to_modes(r) if geo.to_modes is not None else r for r in resid.values()]
    t, c, _ = clock(lambda: [mean_psd(x, tel.rate, nperseg=1024) for x in modal])
    t_w, c_w, _ = clock(lambda: [welch(x, fs=tel.rate, nperseg=1024, axis=0) for x in modal])
    rows += [("residual PSDs, mean_psd", t, c), ("  the same with scipy.signal.welch", t_w, c_w)]
    for label, t, c in rows:
        print(f"{label:<52}{t:>8.2f}{c:>8.2f}")
    print(f"{'focal metrics inside the replay (FocalResult.seconds)':<52}"
          f"{res.focal.seconds:>8.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--pix", type=int, nargs="+", default=[24, 48])
    ap.add_argument("--pad", type=float, default=4.0)
    ap.add_argument("--naive-frames", type=int, default=300)
    ap.add_argument("--no-basis", dest="basis", action="store_false",
                    help="skip the DM-basis rows")
    ap.add_argument("--log", help="also table 2: the focal metrics of tt replay LOG by stage")
    args = ap.parse_args()
    table_analyse(args)
    if args.log:
        table_log(args.log)


if __name__ == "__main__":
    main()
