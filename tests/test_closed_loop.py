"""The closed loop (modal integrator = general path, fractional latency), the closed-loop check,
``tt replay`` on bench logs, and replay across dropped frames."""

from __future__ import annotations

import json

import numpy as np
import pytest

from telemetry_tools.cli import main
from telemetry_tools.control.latency import split_latency
from telemetry_tools.control.loop import ClosedLoop, IntegratorController, PredictiveController
from telemetry_tools.experiments.closed_loop import closed_loop_check
from telemetry_tools.scenarios.bench import default_bench_path, load_bench_scenario
from telemetry_tools.sim.bench import Bench


@pytest.fixture(scope="module")
def bench() -> Bench:
    return Bench(load_bench_scenario(default_bench_path()))


class _Generic(IntegratorController):
    """The same integrator, but not recognised by the loop's fast modal path."""


@pytest.mark.parametrize("latency", [2.0, 2.3, 1.0])
def test_modal_integrator_equals_the_per_frame_loop(bench, latency):
    rng = np.random.default_rng(1)
    x = rng.standard_normal((300, bench.m)).cumsum(axis=0)
    nz = rng.standard_normal((300, bench.n_slopes))
    fast = ClosedLoop(bench.interaction_matrix, bench.control_matrix, latency)
    slow = ClosedLoop(bench.interaction_matrix, bench.control_matrix, latency)
    assert fast.has_modes
    a = [fast.run_disturbance(x[i:j], nz[i:j], c := IntegratorController(0.2))
         for i, j in ((0, 100), (100, 300))]
    del c
    ctl = _Generic(0.2)
    b = slow.run_disturbance(x, nz, ctl)
    np.testing.assert_allclose(np.concatenate([p.commands for p in a]), b.commands,
                               rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(np.concatenate([p.slopes for p in a]), b.slopes,
                               rtol=1e-7, atol=1e-7)
    # the shape on the mirror is the fractional mix of the commands d and d + 1 frames old
    d, f = split_latency(latency)
    c = b.commands
    want = (1 - f) * c[10 - d] + f * c[10 - d - 1]
    np.testing.assert_allclose(b.applied[10], want, atol=1e-9)


def test_closed_loop_check_eof_beats_the_integrator_in_replay_and_loop():
    sc = load_bench_scenario(default_bench_path())
    bench = Bench(sc)
    # l = 20 000, n = 3 is the shortest training that beats the integrator here (n = 2 needs
    # l > 16 000: at l = 12 000 EOF is 2x worse); the full l = 60 000, n = 5 is in the report.
    chk = closed_loop_check(bench, bench.metric().rms_nm, l=20000, n=3, alpha=6333.0,
                            eval_frames=2000)
    assert chk.latency_frames == pytest.approx(2.0, abs=0.02)
    assert chk.eof_replay_nm < chk.integrator_replay_nm
    assert chk.eof_closed_loop_nm < chk.integrator_closed_loop_nm
    assert chk.eof_closed_loop_true_nm < chk.integrator_closed_loop_true_nm
    # the open-loop replay predicts the loop to within 30 %
    assert 0.7 < chk.eof_closed_loop_nm / chk.eof_replay_nm < 1.3
    # an integrator replayed on POL with perfect sensing is the recorded loop itself
    assert chk.integrator_replay_nm == pytest.approx(chk.integrator_closed_loop_nm, rel=0.02)


def _hand_replay(X, frames, n, lag, l, alpha, start, rms_fn, eval_frames=None):  # noqa: E741
    """Replay with the gap-spanning windows removed by hand: dense D, P and the ridge formula."""
    T = len(frames)
    ok = np.zeros(T, bool)
    for t in range(n - 1, T - lag):
        ok[t] = frames[t + lag] - frames[t - n + 1] == n - 1 + lag
    X = np.asarray(X, dtype=np.float64)

    def hist(t):
        return np.concatenate([X[t - j] for j in range(n)])

    train = [t for t in range(start, start + l) if ok[t]]
    E = T - (start + l + lag) if eval_frames is None else eval_frames
    ev = [t for t in range(start + l, start + l + E) if ok[t]]
    Dm = np.stack([hist(t) for t in train], axis=1)
    Pm = np.stack([X[t + lag] for t in train], axis=1)
    F = np.linalg.solve(Dm @ Dm.T + alpha * np.eye(Dm.shape[0]), Dm @ Pm.T).T
    resid = np.stack([X[t + lag] - F @ hist(t) for t in ev])
    hold = np.stack([X[t + lag] - X[t] for t in ev])
    return float(np.median(rms_fn(resid))), float(np.median(rms_fn(hold))), len(train), len(ev)


def test_replay_across_dropped_frames_equals_removing_the_windows_by_hand(tmp_path, capsys):
    """Open-loop phase log (pupil maps) with dropped frames."""
    from telemetry_tools.control import metrics
    from telemetry_tools.log.writer import write_log
    from telemetry_tools.optics.pupil import circular_mask

    rng = np.random.default_rng(3)
    mask = circular_mask(8)
    T = 1400
    base = rng.standard_normal((T + 40, 8, 8)).cumsum(axis=0) * 5
    keep = np.ones(T, bool)
    keep[[300, 301, 302, 700, 1100, 1250]] = False
    frames = np.flatnonzero(keep)
    maps = (base[:T] * mask)[keep].astype(np.float32)
    path = tmp_path / "gaps.mcap"
    with write_log(path) as w:
        w.add_metadata("telemetry_tools", {"rate_hz": "1000.0", "units": "nm", "lag_frames": "2"})
        w.add_image_channel("/wfs/phase", 8, 8)
        w.add_array_attachment("pupil_mask.npy", mask)
        w.write("/wfs/phase", frames, frames * 1_000_000, maps)
    assert main(["info", str(path), "-q"]) == 0
    assert "6 missing in 4 (300-302, 700, 1100, ...)" in capsys.readouterr().out
    l, n, alpha = 900, 2, 50.0  # noqa: E741
    assert main(["replay", str(path), "--l", str(l), "--n", str(n), "--alpha", str(alpha),
                 "--rrd", "", "--json", "-q"]) == 0
    out = json.loads(capsys.readouterr().out)
    # the score removes piston, and so does loading before the fit (docs/internals.md)
    X = maps[:, mask]
    X = (X - X.mean(axis=1, dtype=np.float64, keepdims=True)).astype(np.float32)
    eof, hold, n_train, n_eval = _hand_replay(X, frames, n, 2, l, alpha, n - 1, metrics.rms)
    assert n_train < l and n_eval < len(frames) - l - n - 1
    assert out["controllers"]["eof"]["frames"] == n_eval
    assert out["controllers"]["eof"]["median_rms_nm"] == pytest.approx(eof, rel=1e-6)
    assert out["controllers"]["no_prediction"]["median_rms_nm"] == pytest.approx(hold, rel=1e-9)
    assert out["eof"]["n_train"] == n_train
    assert any("gap" in w for w in out["warnings"])


@pytest.fixture(scope="module")
def bench_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("cl")
    toml = d / "b.toml"
    toml.write_text(default_bench_path().read_text().replace("frames = 70000", "frames = 24000")
                    .replace("drop_frames = []", "drop_frames = [[5000, 3], [9000, 1]]"))
    out = d / "b.mcap"
    assert main(["ingest", str(toml), "-o", str(out), "-q"]) == 0
    return out


def test_replay_of_a_bench_log_with_dropped_frames_equals_the_hand_result(bench_log, capsys):
    from telemetry_tools.log.reader import LogReader
    from telemetry_tools.optics.dm import DMMetric

    l, n, alpha = 6000, 1, 6333.0  # noqa: E741
    assert main(["replay", str(bench_log), "--l", str(l), "--n", str(n), "--alpha", str(alpha),
                 "--eval", "3000", "--rrd", "", "--closed-loop", "off", "--json", "-q"]) == 0
    out = json.loads(capsys.readouterr().out)
    with LogReader(bench_log) as r:
        blk = r.read("/pol/commands")
        met = DMMetric(r.array_attachment("influence_functions.npy"),
                       r.array_attachment("pupil_mask.npy"))
    eof, hold, n_train, n_eval = _hand_replay(blk.data, blk.frames, n, 2, l, alpha, 0,
                                              met.rms_nm, eval_frames=3000)
    assert out["space"] == "actuator"
    assert out["eof"]["n_train"] == n_train < l
    assert out["controllers"]["eof"]["frames"] == n_eval < 3000
    assert out["controllers"]["eof"]["median_rms_nm"] == pytest.approx(eof, rel=1e-6)
    assert out["controllers"]["no_prediction"]["median_rms_nm"] == pytest.approx(hold, rel=1e-9)


@pytest.mark.slow
def test_tt_replay_on_a_bench_log_reports_latency_and_the_closed_loop_check(bench_log, capsys):
    assert main(["replay", str(bench_log), "--l", "20000", "--n", "3", "--rrd", "",
                 "--closed-loop-eval", "2000", "-q"]) == 0
    text = capsys.readouterr().out
    assert "POL latency 2.000 frames" in text
    assert "scored in nm on the pupil through the influence functions" in text
    assert "closed-loop check" in text and "gain EOF vs integrator" in text
    assert main(["replay", str(bench_log), "--l", "20000", "--n", "3", "--rrd", "",
                 "--closed-loop-eval", "2000", "--json", "-q"]) == 0
    out = json.loads(capsys.readouterr().out)
    c = out["controllers"]
    assert c["eof"]["median_rms_nm"] < c["integrator"]["median_rms_nm"]
    cl = out["closed_loop"]
    assert cl["l"] == 20000 and cl["n"] == 3
    assert cl["eof_closed_loop_nm"] < cl["integrator_closed_loop_nm"]
    assert cl["eof_replay_nm"] < cl["integrator_replay_nm"]
    assert out["pol_latency_frames"] == pytest.approx(2.0, abs=0.02)


def test_modal_space_replay_equals_actuator_space_scores(bench_log, capsys):
    """Modal coefficients are an orthonormal change of basis: hold and integrator are equal."""
    runs = {}
    for space in ("actuator", "modal"):
        assert main(["replay", str(bench_log), "--l", "3000", "--n", "1", "--rrd", "",
                     "--eval", "2000", "--closed-loop", "off", "--json", "-q",
                     "--space", space]) == 0
        runs[space] = json.loads(capsys.readouterr().out)["controllers"]
    for name in ("no_prediction", "integrator"):
        assert runs["modal"][name]["median_rms_nm"] == pytest.approx(
            runs["actuator"][name]["median_rms_nm"], rel=1e-5)


def test_closed_loop_on_a_non_bench_log_is_one_line(tmp_path, capsys):
    from telemetry_tools.log.writer import write_log

    path = tmp_path / "v.mcap"
    with write_log(path) as w:
        w.add_metadata("telemetry_tools", {"rate_hz": "1000.0", "units": "nm"})
        w.add_vector_channel("/pol/commands", 4)
        fr = np.arange(100)
        w.write("/pol/commands", fr, fr * 1_000_000,
                np.random.default_rng(0).standard_normal((100, 4)).astype(np.float32))
    assert main(["replay", str(path), "--l", "50", "--n", "1", "--rrd", "",
                 "--closed-loop", "on", "-q"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("tt replay: error: --closed-loop on needs a bench log")
    assert err.count("\n") == 1


@pytest.fixture(scope="module")
def bench_log_no_drops(tmp_path_factory):
    d = tmp_path_factory.mktemp("cl_nodrop")
    toml = d / "b.toml"
    toml.write_text(default_bench_path().read_text().replace("frames = 70000", "frames = 21000"))
    out = d / "b.mcap"
    assert main(["ingest", str(toml), "-o", str(out), "-q"]) == 0
    return out


def test_replay_hands_its_filter_and_latency_to_the_closed_loop_check(bench_log_no_drops):
    """The check runs the filter the replay reported (no second training, no second latency
    scan); given that filter by hand it gives the same numbers, and it agrees with a check that
    trains its own on the emulator's POL (a window 6 frames later, float64 POL)."""
    import telemetry_tools as tt
    from telemetry_tools.errors import TTError
    from telemetry_tools.experiments.closed_loop import closed_loop_check_for_log

    kw = dict(l=20000, n=3, lag=2, eval_frames=500)
    res = tt.replay(bench_log_no_drops, l=20000, n=3, eval_frames=500, closed_loop_eval=500,
                    focal=False, rrd=None)
    chk = res.closed_loop
    assert chk.extra["filter"] == "handed over by the replay"
    assert chk.latency_frames == res.params["pol_latency_frames"]
    meta = tt.load(bench_log_no_drops, stop=10).metadata
    alpha = res.eof_info["alpha_abs"]
    assert chk.extra["emulator"] == "restored from the log's checkpoint at frame 16384"
    again = closed_loop_check_for_log(meta, alpha=alpha, model=res.model, path=bench_log_no_drops,
                                      latency=chk.latency_frames, **kw).as_dict()
    # the replay ran it on its own thread with one BLAS thread: equal to rounding
    for k, v in chk.as_dict().items():
        assert again[k] == (pytest.approx(v, rel=1e-12, abs=0) if isinstance(v, float) else v), k
    own = closed_loop_check_for_log(meta, alpha=alpha, **kw)
    assert own.extra["filter"] == "trained by the check"
    for name in ("eof_closed_loop_nm", "eof_replay_nm", "eof_closed_loop_true_nm"):
        assert getattr(chk, name) == pytest.approx(getattr(own, name), rel=0.03), name
    # the loop and the replay of the integrator do not depend on the filter
    assert chk.integrator_closed_loop_nm == pytest.approx(own.integrator_closed_loop_nm,
                                                          rel=1e-9)
    assert chk.eof_closed_loop_nm < chk.integrator_closed_loop_nm
    # a replay trained on frames the check compares (a later start; dropped frames can also
    # push the training window into them): never scored in-sample
    late = tt.replay(bench_log_no_drops, l=3000, n=1, start=1000, eval_frames=500, closed_loop_eval=1000,
                     focal=False, rrd=None)
    assert late.closed_loop.extra["filter"].startswith("trained by the check (the replay's")
    with pytest.raises(TTError, match="not a state filter of n=2"):
        closed_loop_check_for_log(meta, alpha=alpha, model=res.model, latency=2.0,
                                  **(kw | {"n": 2}))


def test_state_only_steps_leave_the_same_commands_in_flight(bench):
    """``run_disturbance(outputs=False)`` (the check's leading frames) advances the modal
    integrator to the very same bits as a full step, so every later block is identical."""
    from telemetry_tools.errors import TTError

    rng = np.random.default_rng(4)
    x = rng.standard_normal((900, bench.m)).cumsum(axis=0)
    nz = rng.standard_normal((900, bench.n_slopes))
    full = ClosedLoop(bench.interaction_matrix, bench.control_matrix, 2.3)
    lean = ClosedLoop(bench.interaction_matrix, bench.control_matrix, 2.3)
    ca, cb = IntegratorController(0.2), IntegratorController(0.2)
    for i, j in ((0, 300), (300, 600)):
        assert full.run_disturbance(x[i:j], nz[i:j], ca) is not None
        assert lean.run_disturbance(x[i:j], nz[i:j], cb, outputs=False) is None
        assert np.array_equal(full.hist_, lean.hist_)
    a = full.run_disturbance(x[600:], nz[600:], ca)
    b = lean.run_disturbance(x[600:], nz[600:], cb)
    assert np.array_equal(a.commands, b.commands) and np.array_equal(a.slopes, b.slopes)
    assert np.array_equal(a.applied, b.applied)
    with pytest.raises(TTError, match="outputs=False"):
        lean.run_disturbance(x[:10], nz[:10], PredictiveController(np.zeros((bench.m, bench.m)),
                                                                   1), outputs=False)


@pytest.mark.filterwarnings("ignore:EOF")  # a short, under-determined filter is fine here
@pytest.mark.parametrize("latency,handover", [(2.3, True), (2.0, False)])
def test_fast_closed_loop_check_equals_the_reference_path(latency, handover, monkeypatch):
    """The check's fast path (leading frames state-only, POL and the replayed integrator over
    the compared window only, the EOF branch on the integrator branch's draws and one BLAS
    thread) gives the numbers of the straightforward path to 1e-9 relative."""
    from telemetry_tools.control.eof import EOF
    from telemetry_tools.control.pol import reconstruct

    sc = load_bench_scenario(default_bench_path()).replace(latency=latency, block=256)
    bench = Bench(sc)
    fresh = [bench.copy(), bench.copy(), bench.copy()]
    metric = bench.metric()
    kw = dict(l=1500, n=1, alpha=6333.0, lag=2, eval_frames=300, gain=sc.gain, block=256)
    if handover:
        b = bench.step(1500)
        _, P = reconstruct(b.slopes.astype(np.float32), b.commands.astype(np.float32),
                           bench.control_matrix, latency, dtype=np.float64)
        kw |= dict(model=EOF(n=1, alpha=6333.0, lag=2).fit(P), latency=latency)
    lean_calls = []
    real = ClosedLoop.run_disturbance

    def spy(self, x, noise, controller, *, outputs=True):
        lean_calls.append(not outputs)
        return real(self, x, noise, controller, outputs=outputs)

    monkeypatch.setattr(ClosedLoop, "run_disturbance", spy)
    f32 = fresh[2]
    fast = closed_loop_check(fresh[0], metric.rms_nm, filter_dtype=np.float64, **kw).as_dict()
    n_lean = sum(lean_calls)
    ref = closed_loop_check(fresh[1], metric.rms_nm, reference=True, **kw).as_dict()
    assert sum(lean_calls) == n_lean                  # the reference forms every frame
    # with the latency and the filter given, nothing reads the training frames' slopes
    assert n_lean == (5 if handover else 0)
    assert fast.keys() == ref.keys()
    for k, v in ref.items():
        if isinstance(v, float):
            assert fast[k] == pytest.approx(v, rel=1e-9, abs=0), k
        else:
            assert fast[k] == v, k
    # The default fast path runs the EOF branch's filter product in float32: the compared
    # medians stay within 1e-4 relative of float64 (the loop does not amplify the rounding),
    # the numbers that do not involve that product are unchanged, and the output says so.
    low = closed_loop_check(f32, metric.rms_nm, **kw).as_dict()
    assert ref["loop_filter_dtype"] == "float64" and low["loop_filter_dtype"] == "float32"
    for k, v in ref.items():
        if isinstance(v, float):
            in_loop = k.startswith("eof_closed_loop") or k == "gain_closed_loop"
            assert low[k] == pytest.approx(v, rel=1e-4 if in_loop else 1e-9, abs=0), k
    assert low["eof_closed_loop_nm"] != ref["eof_closed_loop_nm"]  # float32 did run


@pytest.mark.parametrize("latency,ctl_latency,mix", [(2.0, None, 1.0), (2.3, None, 1.0),
                                                     (3.0, 2.0, 0.7), (1.0, None, 0.5),
                                                     (2.6, 3.4, 1.0)])
def test_predictive_block_path_equals_the_per_frame_loop(bench, latency, ctl_latency, mix):
    """``ClosedLoop.run_predictive`` (one filter product per ``d`` frames, the closed-loop
    check's EOF branch) runs the recursion of the per-frame :meth:`ClosedLoop.run`: the same
    commands and mirror shapes to rounding, from a cold start (the first ``n`` frames hold)
    and across blocks, and it leaves loop and controller where ``run`` does (``run``
    continues either)."""
    rng = np.random.default_rng(7)
    m, n, k = bench.m, 3, 230
    # A stable filter: a damped mix of the last frames (the loop stays bounded).
    F = np.hstack([0.5 * np.eye(m), 0.3 * np.eye(m), 0.1 * np.eye(m)])
    F += 1e-3 * rng.standard_normal(F.shape)
    y = rng.standard_normal((k, m)).cumsum(axis=0)
    loops = [ClosedLoop(bench.interaction_matrix, bench.control_matrix, latency)
             for _ in range(2)]
    ctls = [PredictiveController(F, n, latency=ctl_latency, mix=mix, gain=0.3) for _ in range(2)]
    slow = [loops[0].run(y[a:b], ctls[0]) for a, b in ((0, 1), (1, 100), (100, 200))]
    fast = [loops[1].run_predictive(y[a:b], ctls[1]) for a, b in ((0, 1), (1, 100), (100, 200))]
    for a, b in zip(slow, fast, strict=True):
        scale = np.abs(a.commands).max()
        np.testing.assert_allclose(b.commands, a.commands, rtol=0, atol=1e-12 * scale)
        np.testing.assert_allclose(b.applied, a.applied, rtol=0, atol=1e-12 * scale)
    # the loop and the controller continue the same way on the per-frame path
    np.testing.assert_allclose(loops[1].hist_, loops[0].hist_, rtol=0,
                               atol=1e-12 * np.abs(loops[0].hist_).max())
    a, b = loops[0].run(y[200:], ctls[0]), loops[1].run(y[200:], ctls[1])
    np.testing.assert_allclose(b.commands, a.commands, rtol=0,
                               atol=1e-12 * np.abs(a.commands).max())
    assert np.abs(a.commands).max() > 0.1  # the filter did act
    assert loops[1].run_predictive(y[:0], ctls[1]).commands.shape == (0, m)


def test_replay_runs_the_check_next_to_its_own_work(bench_log_no_drops, monkeypatch):
    """``tt.replay`` starts the closed-loop check on another thread once the filter is
    trained: the numbers are those of the check run after the replay (to rounding), its
    progress is reported after the replay's own bars with every frame counted, the process
    gets its BLAS threads back, and an error in the check reaches the caller as the error."""
    from threadpoolctl import threadpool_info

    import telemetry_tools as tt
    from telemetry_tools.errors import TTError
    from telemetry_tools.experiments import closed_loop as cl

    class Reporter:
        def __init__(self):
            self.events = []

        def start(self, total, label="", unit="frames"):
            self.events.append(["start", label, int(total), 0])

        def update(self, k):
            self.events[-1][3] += int(k)

        def close(self):
            self.events.append(["close"])

    threads = [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]
    rep = Reporter()
    kw = dict(l=20000, n=3, eval_frames=500, closed_loop_eval=500, focal=False, rrd=None)
    res = tt.replay(bench_log_no_drops, progress=rep, **kw)
    assert [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"] == threads
    starts = [e for e in rep.events if e[0] == "start"]
    assert starts[-1][1] == "closed-loop check" and starts[-1][3] == starts[-1][2] > 0
    assert "closed-loop check" not in [e[1] for e in starts[:-1]]
    after = tt.replay(bench_log_no_drops, closed_loop="off", **kw)
    meta = tt.load(bench_log_no_drops, stop=10).metadata
    ref = cl.closed_loop_check_for_log(
        meta, path=bench_log_no_drops, l=20000, n=3, lag=2, eval_frames=500,
        alpha=after.eof_info["alpha_abs"],
        model=after.model, latency=res.closed_loop.latency_frames,
        trained_on=after.frame_range(after.split.train_frames)).as_dict()
    for k, v in res.closed_loop.as_dict().items():
        assert ref[k] == (pytest.approx(v, rel=1e-12, abs=0) if isinstance(v, float) else v), k

    def broken(*a, **k):
        raise TTError("closed-loop check: broken on purpose")

    monkeypatch.setattr(cl, "closed_loop_check_for_log", broken)
    with pytest.raises(TTError, match="broken on purpose"):
        tt.replay(bench_log_no_drops, **kw)
    assert [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"] == threads


@pytest.mark.parametrize("latency", [2.0, 2.3])
def test_modal_blocks_keep_their_arrays_while_the_loop_reuses_its_work(bench, latency):
    # The modal integrator rewrites its work arrays block after block; what it returns (and a
    # block's lazy `applied`, read late) must be the bits of a loop that allocates afresh.
    rng = np.random.default_rng(7)
    sizes = (300, 300, 120, 300, 300)
    x = rng.standard_normal((sum(sizes), bench.m)).cumsum(axis=0)
    nz = rng.standard_normal((sum(sizes), bench.n_slopes))
    D, R = bench.interaction_matrix, bench.control_matrix
    reuse = ClosedLoop(D, R, latency)
    fresh = ClosedLoop(D, R, latency)
    ca, cb = IntegratorController(0.2), IntegratorController(0.2)
    kept, want, t = [], [], 0
    for i, k in enumerate(sizes):
        fresh._new_work()                         # nothing carried over: new arrays each block
        b = fresh.run_disturbance(x[t:t + k], nz[t:t + k], cb)
        want.append((b.commands.copy(), b.slopes.copy(), b.applied.copy()))
        a = reuse.run_disturbance(x[t:t + k], nz[t:t + k], ca)
        if i % 2:
            a.applied                             # noqa: B018  formed now, the others late
        kept.append(a)
        assert np.array_equal(reuse.hist_, fresh.hist_)
        t += k
    work = [*reuse._w.values(), *reuse._pool]
    for a, (c, s, ap) in zip(kept, want, strict=True):
        assert np.array_equal(a.commands, c) and np.array_equal(a.slopes, s)
        assert np.array_equal(a.applied, ap)
        for arr in (a.commands, a.slopes, a.applied):
            assert not any(np.shares_memory(arr, w) for w in work)
    # A dropped block hands its modal-command buffer back; the next block of that size takes it.
    reuse._new_work()
    blk = reuse.run_disturbance(x[:300], nz[:300], ca)
    assert reuse._pool == []
    del blk
    assert len(reuse._pool) == 1
    buf = reuse._pool[0]
    reuse.run_disturbance(x[:300], nz[:300], ca, outputs=False)
    assert len(reuse._pool) == 1 and reuse._pool[0] is buf
    # A copy has work arrays of its own.
    assert reuse.copy()._pool == []


def test_the_check_table_says_where_its_filter_latency_and_emulator_came_from():
    from telemetry_tools.experiments.closed_loop import ClosedLoopCheck
    from telemetry_tools.sinks.text import format_check

    nums = dict(eof_closed_loop_nm=2.0, eof_replay_nm=2.1, integrator_closed_loop_nm=20.0,
                integrator_replay_nm=21.0, eof_closed_loop_true_nm=1.9,
                integrator_closed_loop_true_nm=19.0, hold_replay_nm=25.0, latency_frames=2.0,
                l=60000, n=5, alpha=6333.0, lag=2, eval_frames=10000)
    handed = format_check(ClosedLoopCheck(**nums, extra={
        "filter": "handed over by the replay", "latency_source": "the log's POL latency",
        "emulator": "restored from the log's checkpoint at frame 57344",
        "first_compared_frame": 60010}))
    first = handed.splitlines()[0]
    assert "handed over by the replay" in first and "the log's POL latency" in first
    assert "checkpoint at frame 57344" in first and "estimated" not in first
    own = format_check(ClosedLoopCheck(**nums, extra={
        "filter": "trained by the check",
        "latency_source": "estimated from the check's integrator run",
        "emulator": "re-run from frame 0: the log has no emulator checkpoints"}))
    first = own.splitlines()[0]
    assert "trained by the check" in first and "estimated from the check's" in first
    assert "re-run from frame 0" in first


@pytest.mark.filterwarnings("ignore:EOF")  # a short, under-determined filter is fine here
def test_fast_check_memory_does_not_grow_with_the_compared_frames_beyond_the_pol():
    """With the filter and the latency handed over, the check forms the POL block by block
    and runs each compared block's EOF branch right after the integrator's: it keeps no
    slopes, commands or (x, R (D x + n)) of the compared frames (fresh memory costs this
    class of machine seconds per GB). Going from 300 to 1 300 compared frames, its traced
    peak grows by the POL and one EOF prediction of those frames (2 × ΔE × m float64), not
    by every series of them (the previous way grew by ~5 × that)."""
    import tracemalloc

    from telemetry_tools.control.eof import EOF
    from telemetry_tools.control.pol import reconstruct

    sc = load_bench_scenario(default_bench_path()).replace(block=256)
    bench = Bench(sc)
    metric = bench.metric()
    b = bench.copy().step(1000)
    _, P = reconstruct(b.slopes.astype(np.float32), b.commands.astype(np.float32),
                       bench.control_matrix, 2.0, dtype=np.float64)
    kw = dict(l=1000, n=1, alpha=6333.0, lag=2, gain=sc.gain, block=256,
              model=EOF(n=1, alpha=6333.0, lag=2).fit(P), latency=2.0)
    peaks = {}
    for E in (300, 1300):
        plant = bench.copy()
        tracemalloc.start()
        try:
            closed_loop_check(plant, metric.rms_nm, eval_frames=E, **kw)
            peaks[E] = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
    per_frame = bench.m * 8                       # one float64 row of actuators
    growth = (peaks[1300] - peaks[300]) / (1000 * per_frame)
    assert 1.0 < growth < 3.0, growth
