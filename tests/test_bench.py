"""The bench emulator: DM / Shack-Hartmann physics, matrices, loop streaming, tt ingest round trip."""

from __future__ import annotations

import numpy as np
import pytest

from telemetry_tools.cli import main
from telemetry_tools.errors import TTError
from telemetry_tools.optics.dm import DeformableMirror
from telemetry_tools.optics.wfs import ShackHartmann, poke_interaction_matrix
from telemetry_tools.scenarios import bench as scenarios_bench
from telemetry_tools.sim.bench import Bench

SHORT = """
type = "bench"
name = "short"
seed = 5
frames = {frames}
[[atmosphere.layers]]
speed = 10.0
[control]
latency = {latency}
[record]
drop_frames = {drops}
"""


@pytest.fixture(scope="module")
def bench() -> Bench:
    return Bench(scenarios_bench.load_bench_scenario(scenarios_bench.default_bench_path()))


def test_default_scenario_geometry(bench):
    assert bench.m == 448                         # 24 across, circular pupil
    assert 600 <= bench.n_slopes <= 680           # ~640 slopes (20 across)
    assert bench.interaction_matrix.shape == (bench.n_slopes, bench.m)
    assert bench.control_matrix.shape == (bench.m, bench.n_slopes)
    assert bench.loop.has_modes


def test_influence_function_coupling_at_the_neighbour():
    # One pixel per actuator: pixel centres sit on the actuators.
    dm = DeformableMirror(actuators=8, coupling=0.25, pupil_pixels=8, diameter=8.0)
    IF = dm.influence_functions()
    j = int(np.flatnonzero(np.all(np.isclose(dm.positions_, [0.5, 0.5]), axis=1))[0])
    iy, ix = 4, 4                                 # pixel at (0.5, 0.5)
    assert IF[j, iy, ix] == pytest.approx(1.0)
    assert IF[j, iy, ix + 1] == pytest.approx(0.25)
    assert IF[j, iy + 1, ix] == pytest.approx(0.25)
    assert IF[j, iy + 1, ix + 1] == pytest.approx(0.25 ** 2)   # separable Gaussian
    assert IF[j, iy, ix + 2] == pytest.approx(0.25 ** 4)


def test_shack_hartmann_slopes_equal_the_integrated_gradient():
    """Slope = (1/s) ∫ [W(x1, y) − W(x0, y)] dy, checked by quadrature on the Gaussian."""
    dm = DeformableMirror(actuators=12, coupling=0.2, pupil_pixels=24, diameter=10.0)
    sh = ShackHartmann(subapertures=10, diameter=10.0)
    G = sh.response(dm)
    sig = dm.sigma_
    rng = np.random.default_rng(0)
    for _ in range(20):
        j = int(rng.integers(dm.n_actuators))
        i = int(rng.integers(sh.n_valid))
        a, b = dm.positions_[j]
        y = np.linspace(sh.y0_[i], sh.y1_[i], 4001)
        x = np.linspace(sh.x0_[i], sh.x1_[i], 4001)

        def W(xx, yy, a=a, b=b):
            return np.exp(-((xx - a) ** 2 + (yy - b) ** 2) / (2 * sig ** 2))

        sx = np.trapezoid(W(sh.x1_[i], y) - W(sh.x0_[i], y), y) / sh.size_
        sy = np.trapezoid(W(x, sh.y1_[i]) - W(x, sh.y0_[i]), x) / sh.size_
        assert G[i, j] == pytest.approx(sx, rel=1e-6, abs=1e-9)
        assert G[sh.n_valid + i, j] == pytest.approx(sy, rel=1e-6, abs=1e-9)


def test_slopes_of_a_tilt():
    """A wide Gaussian is locally a known gradient: slope = dW/dx · s at the sub-aperture."""
    dm = DeformableMirror(actuators=4, coupling=0.999, pupil_pixels=8, diameter=10.0)
    sh = ShackHartmann(subapertures=10, diameter=10.0)
    G = sh.response(dm)
    a, b = dm.positions_[0]
    sig = dm.sigma_
    xc = (sh.x0_ + sh.x1_) / 2
    yc = (sh.y0_ + sh.y1_) / 2
    W = np.exp(-((xc - a) ** 2 + (yc - b) ** 2) / (2 * sig ** 2))
    gx = -(xc - a) / sig ** 2 * W
    gy = -(yc - b) / sig ** 2 * W
    np.testing.assert_allclose(G[:sh.n_valid, 0], gx * sh.size_, rtol=1e-3, atol=1e-9)
    np.testing.assert_allclose(G[sh.n_valid:, 0], gy * sh.size_, rtol=1e-3, atol=1e-9)


def test_push_pull_poking_recovers_the_jacobian_of_a_nonlinear_sensor():
    """s(c) = A c + B (c∘c) + K (c∘c∘c): push-pull cancels the quadratic term exactly and
    leaves a² K from the cubic one; a one-sided poke, a transposed or unscaled result fail."""
    rng = np.random.default_rng(11)
    n_s, m, a = 14, 6, 2.0
    A, B, K = (rng.standard_normal((n_s, m)) for _ in range(3))
    B *= 0.3
    K *= 1e-3

    def sensor(c):
        return c @ A.T + (c * c) @ B.T + (c * c * c) @ K.T

    G = poke_interaction_matrix(sensor, amplitude=a, m=m)
    assert G.shape == (n_s, m)
    np.testing.assert_allclose(G, A + a * a * K, rtol=1e-12, atol=1e-12)
    # the quadratic term is large: a one-sided difference would be off by a·B
    assert np.abs(a * B).max() > 0.1 * np.abs(A).max()
    # small pokes converge to the Jacobian at zero
    np.testing.assert_allclose(poke_interaction_matrix(sensor, amplitude=1e-3, m=m), A,
                               atol=1e-8)
    # a linear sensor given as its matrix is its own interaction matrix
    np.testing.assert_allclose(poke_interaction_matrix(A), A, rtol=1e-14)
    with pytest.raises(TTError, match="needs m"):
        poke_interaction_matrix(sensor)


def test_interaction_matrix_by_poking_the_bench_equals_the_model(bench):
    # Poke three actuators on the emulated bench (open loop: gain 0, no noise) and read slopes.
    from telemetry_tools.control.loop import ClosedLoop, IntegratorController

    loop = ClosedLoop(bench.interaction_matrix, bench.control_matrix, 2.0)
    x = np.zeros((3, bench.m))
    for k, j in enumerate((0, 200, 447)):
        x[k, j] = 50.0
    blk = loop.run_disturbance(x, np.zeros((3, bench.n_slopes)), IntegratorController(0.0))
    for k, j in enumerate((0, 200, 447)):
        np.testing.assert_allclose(blk.slopes[k] / 50.0, bench.interaction_matrix[:, j],
                                   atol=1e-12)


def test_control_matrix_inverts_the_controllable_modes(bench):
    D, R = bench.interaction_matrix, bench.control_matrix
    w, V = np.linalg.eigh(D.T @ D)
    lam = bench.scenario.regularisation * w.max()
    good = w > 100 * lam
    assert good.sum() > 0.6 * bench.m
    RDV = (R @ D) @ V[:, good]
    np.testing.assert_allclose(RDV, V[:, good], atol=0.011)     # μ = σ²/(σ²+λ) > 0.99
    # and exactly the Tikhonov spectrum on every mode
    mu = np.einsum("ij,ij->j", V, (R @ D) @ V)
    np.testing.assert_allclose(mu, w / (w + lam), atol=1e-9)


def test_bench_streams_do_not_depend_on_the_block_size():
    sc = scenarios_bench.load_bench_scenario(SHORT.format(frames=100, latency=2.3, drops="[]"))
    a = Bench(sc)
    b = a.copy()
    one = a.step(600)
    parts = [b.step(k) for k in (250, 1, 349)]
    np.testing.assert_allclose(np.concatenate([p.slopes for p in parts]), one.slopes,
                               rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.concatenate([p.commands for p in parts]), one.commands,
                               rtol=1e-9, atol=1e-9)


def test_disturbance_blocks_are_never_reused_and_copies_step_alone():
    """The phase frames go through a buffer reused from sub-block to sub-block and block to
    block: a later block never writes into an earlier one, a smaller block after a larger one
    reads only its part, and a copy of the bench steps with its own buffers, to the same
    bytes (the same block sizes give the same bytes; other blockings agree to rounding, as the
    mode removal's products are blocked differently)."""
    sc = scenarios_bench.load_bench_scenario(SHORT.format(frames=100, latency=2.0, drops="[]"))
    a = Bench(sc)
    b = a.copy()
    x1, n1 = a.disturbance(300)
    keep = x1.copy(), n1.copy()
    x2, n2 = a.disturbance(200)
    assert x1.tobytes() == keep[0].tobytes() and n1.tobytes() == keep[1].tobytes()
    c = b.copy()
    assert c._scr is None
    y1, m1 = b.disturbance(300)
    assert b._scr is not a._scr
    y2, m2 = b.disturbance(200)
    assert (y1.tobytes(), y2.tobytes(), m1.tobytes(), m2.tobytes()) == \
        (x1.tobytes(), x2.tobytes(), n1.tobytes(), n2.tobytes())
    parts = [c.disturbance(k) for k in (1, 299, 150, 50)]
    np.testing.assert_allclose(np.concatenate([p[0] for p in parts]), np.concatenate([x1, x2]),
                               rtol=0, atol=1e-12 * np.abs(x1).max())
    assert np.concatenate([p[1] for p in parts]).tobytes() == np.concatenate([n1, n2]).tobytes()


def test_loop_corrects_and_turbulence_is_in_the_dm_range(bench):
    b = bench.copy()
    blk = b.step(3000)
    met = b.metric()
    truth = np.median(met.rms_nm(blk.truth))
    resid = np.median(met.rms_nm(blk.truth[1000:] - blk.applied[1000:]))
    assert 100 < truth < 500                      # tens of nm per actuator: the linear range
    assert resid < truth / 10                     # the integrator closes the loop


def test_bad_scenarios_are_one_line_errors():
    with pytest.raises(TTError, match="unknown key 'gian'"):
        scenarios_bench.load_bench_scenario('type = "bench"\n[control]\ngian = 0.2\n')
    with pytest.raises(TTError, match="latency"):
        scenarios_bench.load_bench_scenario('type = "bench"\n[control]\nlatency = 0.5\n')
    with pytest.raises(TTError, match="coupling"):
        scenarios_bench.load_bench_scenario('type = "bench"\n[dm]\ncoupling = 1.5\n')
    with pytest.raises(TTError, match="drop_frames"):
        scenarios_bench.load_bench_scenario('type = "bench"\n[record]\ndrop_frames = [[3]]\n')


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("bench")
    toml = d / "short.toml"
    toml.write_text(SHORT.format(frames=3000, latency=2.3, drops="[[1000, 5], [2000, 1]]"))
    out = d / "bench.mcap"
    assert main(["ingest", str(toml), "-o", str(out), "-q"]) == 0
    return toml, out


def test_ingest_writes_streams_truth_and_matrices(short_log):
    from telemetry_tools.log.reader import LogReader

    toml, out = short_log
    sc = scenarios_bench.load_bench_scenario(toml)
    with LogReader(out) as r:
        ch = r.channels
        assert {"/wfs/slopes", "/dm/commands", "/truth/dm_projection", "/pol/commands"} <= set(ch)
        assert "/truth/phase" not in ch               # off by default (record.truth_phase)
        assert ch["/wfs/slopes"].shape == (632,) and ch["/dm/commands"].shape == (448,)
        assert ch["/wfs/slopes"].count == 3000 - 6
        assert r.gaps("/wfs/slopes") == [(1000, 5), (2000, 1)]
        att = r.attachments
        for name in ("interaction_matrix.npy", "control_matrix.npy", "influence_functions.npy",
                     "pupil_mask.npy", "actuator_mask.npy", "subaperture_mask.npy"):
            assert name in att
        bench = Bench(sc)
        np.testing.assert_array_equal(r.array_attachment("interaction_matrix.npy"),
                                      bench.interaction_matrix.astype(np.float32))
        np.testing.assert_array_equal(r.array_attachment("control_matrix.npy"),
                                      bench.control_matrix.astype(np.float32))
        assert r.array_attachment("influence_functions.npy").shape == (448, 48, 48)
        meta = r.metadata
        tt, bm, pm = meta["telemetry_tools"], meta["bench"], meta["pol"]
        assert tt["source"] == "bench" and tt["loop"] == "closed" and tt["lag_frames"] == "2"
        assert float(tt["rate_hz"]) == 1000.0
        assert bm["n_actuators"] == "448" and bm["n_slopes"] == "632"
        assert float(bm["gain"]) == 0.2 and float(bm["latency_frames"]) == 2.3
        # estimated from the streams: -0.040 here; on 3 000 frames of box-motion turbulence the
        # estimator's error at 2.3 was -0.008 ... -0.038 over seeds 4-7 (measured)
        assert abs(float(pm["latency_frames"]) - 2.3) < 0.05
        # Round trip: the recorded streams are the emulator's, frame for frame.
        blk = bench.step(3000)
        keep = np.ones(3000, bool)
        keep[1000:1005] = False
        keep[2000] = False
        s = r.read("/wfs/slopes")
        np.testing.assert_array_equal(s.frames, np.flatnonzero(keep))
        np.testing.assert_allclose(s.data, blk.slopes[keep].astype(np.float32), rtol=1e-6,
                                   atol=1e-4)
        c = r.read("/dm/commands")
        np.testing.assert_allclose(c.data, blk.commands[keep].astype(np.float32), rtol=1e-6,
                                   atol=1e-4)
        t = r.read("/truth/dm_projection")
        np.testing.assert_allclose(t.data, blk.truth[keep].astype(np.float32), rtol=1e-6,
                                   atol=1e-3)


def test_info_lists_the_gaps(short_log, capsys):
    _, out = short_log
    assert main(["info", str(out), "-q"]) == 0
    text = capsys.readouterr().out
    assert "6 missing in 2 (1000-1004, 2000)" in text


def test_bench_dm_vectors_are_scored_on_the_recorded_pupil(short_log, capsys):
    """With a pupil mask (the bench records its 48 px circle) the mask is the pupil, not the
    wider support of the Gaussian influence functions; tt info and the replay say so."""
    import json

    from telemetry_tools.log.reader import LogReader
    from telemetry_tools.playback.telemetry import load

    _, out = short_log
    with LogReader(out) as reader:
        tel = load(reader, "/pol/commands", stop=100)
        pm = reader.array_attachment("pupil_mask.npy")
    assert tel.pupil == {"source": "pupil_mask.npy", "points": int(pm.sum()), "grid_points": 2304}
    assert int(pm.sum()) == 1804
    assert main(["info", str(out), "-q", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["pupil"]["points"] == 1804


def test_ingest_refuses_to_overwrite(short_log, capsys):
    toml, out = short_log
    before = out.stat().st_mtime_ns
    assert main(["ingest", str(toml), "-o", str(out), "-q"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("tt ingest: error:") and err.count("\n") == 1
    assert out.stat().st_mtime_ns == before



def test_random_drops_come_from_the_seed():
    text = SHORT.format(frames=100, latency=2.0, drops="[[10, 3]]") + "drop_rate = 0.02\n"
    sc = scenarios_bench.load_bench_scenario(text)
    a, b = Bench(sc).step(4000).recorded, Bench(sc).step(4000).recorded
    np.testing.assert_array_equal(a, b)
    assert not a[10:13].any()
    assert 40 < (~a).sum() < 130                       # 3 + ~2 % of 4 000
    other = Bench(sc.replace(seed=6)).step(4000).recorded
    assert not np.array_equal(a, other)


def test_unknown_bench_key_names_the_key_and_the_nearest_known_one():

    from telemetry_tools.scenarios.bench import default_bench_path, load_bench_scenario

    text = default_bench_path().read_text().replace("actuators = 24", "actuator = 24")
    with pytest.raises(TTError, match=r"unknown key 'actuator' in \[dm\] \(did you mean "
                                      r"'actuators'\?\)") as e:
        load_bench_scenario(text)
    assert "\n" not in str(e.value)


def test_truth_phase_maps_are_the_dm_projection_through_the_influence_functions(tmp_path):
    from telemetry_tools.log.reader import LogReader
    from telemetry_tools.scenarios.bench import default_bench_path

    text = default_bench_path().read_text()
    text = text.replace("frames = 70000", "frames = 200").replace("truth_phase = false",
                                                                 "truth_phase = true")
    assert "truth_phase = true" in text and "frames = 200" in text
    (tmp_path / "b.toml").write_text(text)
    assert main(["ingest", str(tmp_path / "b.toml"), "-o", str(tmp_path / "b.mcap"),
                 "--quiet"]) == 0
    with LogReader(tmp_path / "b.mcap") as r:
        IF = r.array_attachment("influence_functions.npy")
        pm = r.array_attachment("pupil_mask.npy").ravel()
        maps, x = r.read("/truth/phase").data, r.read("/truth/dm_projection").data
    want = (x.astype(np.float64) @ IF.reshape(len(IF), -1).astype(np.float64)) * pm
    np.testing.assert_allclose(maps, want, atol=1e-6 * np.abs(want).max())
    assert np.all(maps[:, ~pm] == 0)


def test_ingest_pol_and_latency_are_those_of_the_whole_recorded_streams(tmp_path):
    # The ingest holds the leading frames in one float32 buffer, estimates the latency on them
    # and reconstructs POL block by block; the log must carry exactly (bit for bit) what the
    # whole-stream functions give on the recorded float32 streams: the latency and its cost
    # in the metadata, and the /pol/commands frames and values. Blocks of 300, a drop inside
    # the held frames, the estimate on the first four blocks (held past estimate_frames).
    from telemetry_tools.control.latency import estimate_latency
    from telemetry_tools.control.pol import reconstruct
    from telemetry_tools.importers.bench import ingest_bench
    from telemetry_tools.log.reader import LogReader
    from telemetry_tools.log.writer import LogWriter

    text = ('type = "bench"\nseed = 3\nframes = 2500\n[dm]\nactuators = 8\nn_pix = 16\n'
            '[wfs]\nsubapertures = 6\n[control]\nlatency = 2.3\n'
            '[record]\nblock = 300\ndrop_frames = [[700, 4]]\n')
    out = tmp_path / "b.mcap"
    with open(out, "wb") as fh, LogWriter(fh) as w:
        ingest_bench(text, w, estimate_frames=1000)
    sc = scenarios_bench.load_bench_scenario(text)
    b = Bench(sc)
    blk = b.step(2500)
    keep = blk.recorded
    fr = blk.frames[keep]
    s32 = blk.slopes[keep].astype(np.float32)
    c32 = blk.commands[keep].astype(np.float32)
    R32 = b.control_matrix.astype(np.float32).astype(np.float64)
    D32 = b.interaction_matrix.astype(np.float32).astype(np.float64)
    held = int(np.searchsorted(fr, 1200))             # the recorded frames of blocks 1-4
    est = estimate_latency(s32[:held], c32[:held], R32, frames=fr[:held],
                           interaction_matrix=D32)
    pf, P = reconstruct(s32, c32, R32, est.latency, frames=fr)
    with LogReader(out) as r:
        pm = r.metadata["pol"]
        assert pm["latency_frames"] == repr(est.latency)
        assert pm["latency_cost"] == repr(est.cost)
        assert pm["latency_frames_used"] == str(est.frames_used)
        np.testing.assert_array_equal(r.read("/wfs/slopes").data, s32)
        pol = r.read("/pol/commands")
        np.testing.assert_array_equal(pol.frames, pf)
        np.testing.assert_array_equal(pol.data, P)
