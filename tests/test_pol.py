"""POL reconstruction from the emulator's closed-loop streams, latency estimation, DM metric."""

from __future__ import annotations

import numpy as np
import pytest

from telemetry_tools.control.latency import estimate_latency
from telemetry_tools.control.pol import POLReconstructor, reconstruct
from telemetry_tools.errors import TTError
from telemetry_tools.scenarios.bench import default_bench_path, load_bench_scenario
from telemetry_tools.sim.bench import Bench


def _run(latency: float, frames: int, noise: float = 1.0, seed: int = 2):
    sc = load_bench_scenario(default_bench_path()).replace(latency=latency, noise_nm=noise,
                                                               seed=seed)
    b = Bench(sc)
    return b, b.step(frames)


@pytest.fixture(scope="module")
def run2():
    return _run(2.0, 6000)


def test_pol_matches_the_true_turbulence_on_the_dm_within_the_noise(run2):
    b, blk = run2
    R, D = b.control_matrix, b.interaction_matrix
    met = b.metric()
    noise = blk.slopes - (blk.truth - blk.applied) @ D.T
    pf, P = reconstruct(blk.slopes, blk.commands, R, 2.0, dtype=np.float64)
    assert pf[0] == 2 and pf[-1] == 5999              # needs c(t − 2): starts at frame d
    x = blk.truth[pf]
    Rn = noise[pf] @ R.T
    err = np.median(met.rms_nm(P - x))
    noise_nm = np.median(met.rms_nm(Rn))
    truth_nm = np.median(met.rms_nm(x))
    # Measured (seed 2): median POL error 1.66 nm on the pupil for 1.27 nm of propagated noise,
    # on ~250 nm of turbulence; the excess is the loop residual in the modes the regularised R
    # barely senses ((R D − I)(x − c_a)).
    assert truth_nm > 100
    assert err < 1.4 * noise_nm
    # The "slopes" form R (s + D ĉ_a) is the turbulence seen through R D plus the noise, exactly.
    pf2, P2 = reconstruct(blk.slopes, blk.commands, R, 2.0, interaction_matrix=D,
                              dtype=np.float64)
    np.testing.assert_allclose(P2 - x @ (R @ D).T, Rn, atol=1e-8)


def test_pol_with_a_fractional_latency_interpolates_the_commands():
    b, blk = _run(2.3, 3000, noise=0.0)
    R, D = b.control_matrix, b.interaction_matrix
    pf, P = reconstruct(blk.slopes, blk.commands, R, 2.3, interaction_matrix=D,
                            dtype=np.float64)
    assert pf[0] == 3                                  # needs c(t − 3)
    np.testing.assert_allclose(P, blk.truth[pf] @ (R @ D).T, atol=1e-8)
    # the wrong (whole) latency leaves a copy of the command increments
    pw, Pw = reconstruct(blk.slopes, blk.commands, R, 2.0, interaction_matrix=D,
                             dtype=np.float64)
    assert pw[0] == 2
    # c_a = 0.7 c(t − 2) + 0.3 c(t − 3); taking c(t − 2) leaves 0.3 R D (c(t − 2) − c(t − 3))
    truth = blk.truth[pf] @ (R @ D).T
    err = Pw[1:] - truth
    c = blk.commands
    np.testing.assert_allclose(err, 0.3 * (c[pf - 2] - c[pf - 3]) @ (R @ D).T, atol=1e-8)
    # and that copy is not a rounding-level effect: a few thousandths of the signal's RMS
    assert np.sqrt(np.mean(err**2)) > 1e-3 * np.sqrt(np.mean(truth**2))


def test_streaming_equals_whole_and_gaps_cost_d_more_frames(run2):
    b, blk = run2
    R = b.control_matrix
    keep = np.ones(6000, bool)
    keep[1000:1004] = False
    fr = np.flatnonzero(keep)
    s, c = blk.slopes[keep], blk.commands[keep]
    pf, P = reconstruct(s, c, R, 2.3, frames=fr)
    rec = POLReconstructor(R, 2.3)
    parts = [rec.step(fr[a:e], s[a:e], c[a:e]) for a, e in ((0, 700), (700, 701), (701, 5996))]
    np.testing.assert_array_equal(np.concatenate([p[0] for p in parts]), pf)
    np.testing.assert_allclose(np.concatenate([p[1] for p in parts]), P, rtol=1e-6, atol=1e-5)
    missing = sorted(set(range(3, 6000)) - set(pf.tolist()))
    assert missing == list(range(1000, 1004 + 3))      # gap + d + 1 frames (fractional)
    with pytest.raises(TTError, match="control matrix has shape"):
        reconstruct(s, c, R.T, 2.0)
    with pytest.raises(TTError, match="latency"):
        reconstruct(s, c, R, 0.5)


# Tolerances measured on box-motion turbulence (8 000 frames, seeds 4-7, with D): the error is
# +0.060 ... +0.093 frame at 1.5 (a bias toward longer latencies: the smooth turbulence's slow
# part survives the second difference), -0.009 ... -0.022 at 2.3, -0.004 ... +0.008 at 3.7; on
# the legacy bilinear motion (piecewise linear in time) all were within 0.022.
@pytest.mark.parametrize("latency, tol", [(2.0, 0.03), (2.3, 0.03), (1.5, 0.1), (3.7, 0.03)])
def test_estimated_latency_equals_the_simulated_one(latency, tol):
    b, blk = _run(latency, 8000, seed=4)
    est = estimate_latency(blk.slopes, blk.commands, b.control_matrix,
                               interaction_matrix=b.interaction_matrix)
    assert est.latency == pytest.approx(latency, abs=tol)
    assert est.contrast() > 5                          # a sharp minimum
    # the scan curve (0.05-frame grid) has its minimum there too
    assert abs(est.taus[np.argmin(est.costs)] - est.latency) <= 0.05 + 1e-9
    # without the interaction matrix (pseudo-inverse of R) it lands within 0.1 frame
    est2 = estimate_latency(blk.slopes, blk.commands, b.control_matrix)
    assert est2.latency == pytest.approx(latency, abs=0.1)


def test_latency_scan_skips_dropped_frames():
    b, blk = _run(2.3, 8000, seed=6)
    keep = np.ones(8000, bool)
    keep[[500, 501, 2500, 4000]] = False
    keep[6000:6100] = False
    fr = np.flatnonzero(keep)
    est = estimate_latency(blk.slopes[keep], blk.commands[keep], b.control_matrix,
                               frames=fr, interaction_matrix=b.interaction_matrix)
    assert est.latency == pytest.approx(2.3, abs=0.02)
    assert est.frames_used < 8000 - 5 * 14


def test_gap_free_stretches_and_valid_windows():
    from telemetry_tools.playback.split import contiguous_runs, drop_gap_windows

    fr = np.array([0, 1, 2, 3, 5, 6, 7, 8, 9, 20])
    assert [(fr[a], fr[b - 1] + 1) for a, b in contiguous_runs(fr)] == [(0, 4), (5, 10),
                                                                          (20, 21)]
    ok = drop_gap_windows(fr, n=2, lag=1)
    # rows whose frames t-1, t, t+1 are consecutive
    np.testing.assert_array_equal(ok, [False, True, True, False, False, True, True, True,
                                       False, False])


def test_dm_metric_is_the_pupil_rms_of_the_surface(run2):
    b, blk = run2
    met = b.metric()
    IF = b.influence_functions()
    mk = b.dm.pupil_mask_
    c = blk.truth[:5]
    surf = np.einsum("km,myx->kyx", c, IF)[:, mk]
    surf -= surf.mean(axis=1, keepdims=True)
    direct = np.sqrt((surf ** 2).mean(axis=1))
    np.testing.assert_allclose(met.rms_nm(c), direct, rtol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(met.to_modes(c), axis=1), direct, rtol=1e-9)


def _grid_scan_cost(s, c, D, frames, dmax=6, lags=8, block=8192):
    """The scan's sums formed the straightforward way (frame-indexed float64 grids of Δs,
    Δ(Dc) and Δ²s, the same blocks of dot products); its smallest cost over the whole-frame and
    closed-form fractional latencies, as estimate_latency's minimum."""
    span = int(frames[-1] - frames[0] + 1)
    idx = frames - frames[0]
    sg = np.zeros((span, s.shape[1]))
    cg = np.zeros((span, s.shape[1]))
    sg[idx] = s
    for a in range(0, frames.size, block):
        cg[idx[a:a + block]] = np.asarray(c[a:a + block], dtype=np.float64) @ D.T
    ds, dcs, u = np.zeros_like(sg), np.zeros_like(sg), np.zeros_like(sg)
    ds[1:] = sg[1:] - sg[:-1]
    dcs[1:] = cg[1:] - cg[:-1]
    u[1:] = ds[1:] - ds[:-1]
    back = max(dmax + 2, lags + 3)
    present = np.zeros(span, bool)
    present[idx] = True
    run = np.convolve(present.astype(int), np.ones(back + 1, int), "full")[:span]
    ok = np.flatnonzero(run == back + 1)
    ok = ok[ok >= back]
    ks = range(2, lags + 2)
    S, C = np.zeros(lags), np.zeros((dmax + 2, lags))
    for a in range(0, ok.size, block):
        t = ok[a:a + block]
        if t[-1] - t[0] == t.size - 1:               # views (gathers cost fresh memory)
            t = slice(int(t[0]), int(t[-1]) + 1)

        def rows(arr, q, t=t):
            return arr[t.start - q:t.stop - q] if isinstance(t, slice) else arr[t - q]
        U = [rows(u, k) for k in ks]
        A = [rows(ds, 0)] + [rows(dcs, j) for j in range(1, dmax + 2)]
        for i, Uk in enumerate(U):
            S[i] += np.vdot(A[0], Uk)
            for j in range(1, dmax + 2):
                C[j, i] += np.vdot(A[j], Uk)
    S, C = S / ok.size, C / ok.size
    best, lat, quads = np.inf, None, []
    for d in range(1, dmax + 1):
        av, bv = S + C[d], C[d + 1] - C[d]
        aa, ab, bb = float(av @ av), float(av @ bv), float(bv @ bv)
        quads.append((aa, ab, bb))
        fopt = min(max(-ab / bb, 0.0), 1.0 if d < dmax else 0.0)
        for f in (0.0, fopt, 1.0 if d < dmax else 0.0):
            v = aa + 2 * f * ab + f * f * bb
            if v < best:
                best, lat = v, d + f
    return best, ok.size, lat, quads


def _scan_equals_the_grid_form(s32, c32, R, D, fr):
    """``estimate_latency`` against the grid form: more than one block of sums, the cost and
    the latency to 1e-12 relative. Returns the estimate, the grid form's latency and quads."""
    est = estimate_latency(s32, c32, R, frames=fr, interaction_matrix=D)
    cost, used, lat, quads = _grid_scan_cost(s32, c32, D, fr)
    assert est.frames_used == used > 8192
    assert est.cost == pytest.approx(cost, rel=1e-12, abs=0)
    assert est.latency == pytest.approx(lat, rel=1e-12, abs=0)
    return est, lat, quads


def _random_streams(seed: int, T: int, ns: int = 632, m: int = 448):
    """Float32 slopes and commands (as the ingest holds them) and float64 R, D: random."""
    rng = np.random.default_rng(seed)
    return (rng.standard_normal((T, ns), dtype=np.float32),
            rng.standard_normal((T, m), dtype=np.float32),
            rng.standard_normal((m, ns)), rng.standard_normal((ns, m)))


@pytest.mark.parametrize("gaps", [False, True])
def test_latency_scan_cost_equals_the_frame_grid_sums_to_1e_12(gaps):
    # The scan works on rows and per-block buffers, and sums gap-free blocks as chunked matrix
    # products (the grid form: one dot product per pair); its cost (written in a bench log's
    # metadata) must equal the whole-length grid form's to 1e-12 relative (only the order of
    # the additions differs), over more than one block of sums, with and without dropped
    # frames (a block with gaps is still summed pair by pair: the same bits there), on float32
    # input as the ingest gives (the arithmetic, not the physics, is under test: random
    # streams).
    T = 9000
    s32, c32, R, D = _random_streams(5, T)
    keep = np.ones(T, bool)
    if gaps:
        keep[[300, 4000, 4001]] = False
        keep[8300:8320] = False                      # inside the second block of sums
    fr = np.flatnonzero(keep)
    _scan_equals_the_grid_form(s32[keep], c32[keep], R, D, fr)


@pytest.mark.parametrize("latency", [2.0, 2.3])
def test_latency_scan_on_the_bench_equals_the_grid_sums_to_1e_12(latency):
    """On the bench's own streams (float32, as the ingest holds them; the cost's minimum is a
    near-cancellation of correlations, where a change of summation order shows most): the
    latency, its cost, the scan curve and the POL commands from that latency equal the grid
    form's to 1e-12 relative."""
    b, blk = _run(latency, 9000, seed=3)
    s32, c32 = blk.slopes.astype(np.float32), blk.commands.astype(np.float32)
    R = b.control_matrix.astype(np.float32).astype(np.float64)
    D = b.interaction_matrix.astype(np.float32).astype(np.float64)
    fr = np.arange(s32.shape[0])
    est, lat, quads = _scan_equals_the_grid_form(s32, c32, R, D, fr)
    assert abs(est.latency - latency) < 0.1
    ref = np.empty_like(est.costs)
    for i, tau in enumerate(est.taus):
        d = min(int(np.floor(tau + 1e-9)), 6)
        aa, ab, bb = quads[d - 1]
        ref[i] = aa + 2 * (tau - d) * ab + (tau - d) ** 2 * bb
    np.testing.assert_allclose(est.costs, ref, rtol=1e-12, atol=0)
    _, P = POLReconstructor(R, est.latency).step(fr, s32, c32)
    _, Pref = POLReconstructor(R, lat).step(fr, s32, c32)
    np.testing.assert_allclose(P, Pref, rtol=1e-12, atol=1e-12 * np.abs(Pref).max())


def test_latency_scan_holds_block_buffers_not_a_copy_of_its_input():
    # The ingest estimates on 20 000 frames x 632 slopes: five float64 frame grids (s, Dc
    # and three differences) were 0.5 GB of fresh memory, then one whole float64 Dc (101 MB,
    # 1.7 s of first touch on the project's VM). Now only reused buffers (D c and
    # float64 commands for 4 096 rows, Δs and Δ²s for 1 024): 53 MB, about half of one copy.
    import tracemalloc

    T, ns = 20_000, 632
    s, c, R, D = _random_streams(0, T, ns)
    copy64 = T * ns * 8
    tracemalloc.start()
    try:
        estimate_latency(s, c, R, interaction_matrix=D)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 0.6 * copy64, f"peak {peak / 1e6:.0f} MB, one float64 copy {copy64 / 1e6:.0f} MB"


@pytest.mark.parametrize("latency, with_d, f64", [(2.0, False, False), (2.3, False, True),
                                                  (2.3, True, False)])
def test_streaming_pol_reuses_work_arrays_without_changing_a_bit(run2, latency, with_d, f64):
    # Blocks of changing size (and a dropped frame) through one reconstructor, whose float64 work
    # arrays are rewritten, give the bits of one that allocates afresh for every block, and the
    # POL handed out earlier is never touched by later blocks.
    b, blk = run2
    R = b.control_matrix.astype(np.float32)
    D = b.interaction_matrix if with_d else None
    keep = np.ones(6000, bool)
    keep[2500:2503] = False
    fr = np.flatnonzero(keep)
    dt = np.float64 if f64 else np.float32
    s, c = blk.slopes[keep].astype(dt), blk.commands[keep].astype(dt)
    reuse = POLReconstructor(R, latency, D)
    fresh = POLReconstructor(R, latency, D)
    cuts = (0, 1500, 1700, 3900, 4000, fr.size)
    out, want = [], []
    for a, e in zip(cuts[:-1], cuts[1:], strict=True):
        out.append(reuse.step(fr[a:e], s[a:e], c[a:e]))
        if fresh._ready:
            fresh._w = {}                         # nothing carried over
        pf, P = fresh.step(fr[a:e], s[a:e], c[a:e])
        want.append((pf, P.copy()))
    work = list(reuse._w.values())
    assert work
    for (pf, P), (wf, wP) in zip(out, want, strict=True):
        np.testing.assert_array_equal(pf, wf)
        assert P.dtype == np.float32 and np.array_equal(P, wP)
        assert not any(np.shares_memory(P, w) for w in work)
