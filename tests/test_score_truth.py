"""Scoring against the truth (issue 11, item 3): ``score="truth"`` trains every controller on the
measurement and scores its prediction against what was there (``/truth/phase``).

The expected figure with white noise. Measured ``y_t = x_t + w_t`` (``x`` the truth, ``w``
Gaussian, independent between frames, PTT projected out, ``E‖w_t‖²/m = σ²``). A filter ``F``
trained on the measurement predicts ``p_t = F h_t(y) = F h_t(x) + F h_t(w)``; so

    truth residual     x_{t+lag} − p_t = [x_{t+lag} − F h_t(x)] − F h_t(w)
    measured residual  y_{t+lag} − p_t = truth residual + w_{t+lag}.

``w_{t+lag}`` is independent of everything in the truth residual (the history ends at ``t``, and
``F`` was trained on other frames), and has no piston, so per frame

    E rms²_measured = E rms²_truth + σ²,

whatever ``F`` is: the noise propagated through the filter, ``E rms²(F h(w))``, is in both (it
is the price of predicting from noisy histories, and a test below sees it), the measurement's
own noise at ``t + lag`` only in the measured score. The hold (``F = [I]``) obeys the same law.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import telemetry_tools as tt
from telemetry_tools.cli import main
from telemetry_tools.control.baselines import Integrator
from telemetry_tools.control.eof import EOF
from telemetry_tools.errors import TTError
from telemetry_tools.optics import pupil

SIGMA = 4.0   # nm, white
N_PIX = 10
L, N, LAG = 5000, 2, 2


def scenario(noise: bool = True, frames: int = 7200) -> str:
    text = f"""
name = "noisy-test"  # D/r0 = 10, 0.1 px per frame: EOF predicts well at l = 5000
type = "simulate"
diameter = 1.0
n_pix = {N_PIX}
rate = 1000.0
frames = {frames}
lag = {LAG}
seed = 11
remove_modes = ["piston", "tip", "tilt"]

[[layers]]
r0 = 0.10
speed = 10.0
"""
    if noise:
        text += f'\n[noise]\nrms = {SIGMA}\nspectrum = "white"\ntruth = true\n'
    return text


@pytest.fixture(scope="module")
def noisy_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("truth")
    src = d / "noisy.toml"
    src.write_text(scenario())
    out = d / "noisy.mcap"
    tt.ingest(src, out)
    return out


def read_maps(path, topic):
    """(frames, ny·nx) float32 of one image channel, read with the mcap library (not ours)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    rows: dict[int, np.ndarray] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        cls = {}
        for s in reader.get_summary().schemas.values():
            pool = descriptor_pool.DescriptorPool()
            for fd in descriptor_pb2.FileDescriptorSet.FromString(s.data).file:
                pool.Add(fd)
            cls[s.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(s.name))
        for schema, _channel, msg in reader.iter_messages(topics=[topic]):
            obj = cls[schema.id].FromString(msg.data)
            rows[obj.frame] = np.frombuffer(obj.data, "<f4")
    return np.stack([rows[k] for k in sorted(rows)])


def by_hand(path):
    """Measured and truth rows on the pupil, piston removed, from the file itself."""
    mask = pupil.circular_mask(N_PIX).ravel()
    y = read_maps(path, "/wfs/phase")[:, mask].astype(np.float64)
    x = read_maps(path, "/truth/phase")[:, mask].astype(np.float64)
    y -= y.mean(axis=1, keepdims=True)
    x -= x.mean(axis=1, keepdims=True)
    return y, x


def rms(r):
    r = r - r.mean(axis=1, keepdims=True)
    return np.sqrt(np.mean(r * r, axis=1))


def test_score_truth_equals_a_residual_by_hand_against_the_truth_channel(noisy_log):
    y, x = by_hand(noisy_log)
    res = tt.replay(noisy_log, l=L, n=N, score="truth", focal=False, closed_loop="off")
    meas = tt.replay(noisy_log, l=L, n=N, focal=False, closed_loop="off")
    ea, eb = res.split.eval_t
    # EOF trained on the measurement, as recorded (the file's float32 values)
    model = EOF(n=N, alpha=res.params["alpha"], lag=LAG).fit(
        y[res.split.train_frames[0]:res.split.train_frames[1]].astype(np.float32))
    pred = model.predict(y[ea - N + 1:eb + LAG].astype(np.float32))[: eb - ea]
    want = {"eof": rms(x[ea + LAG:eb + LAG] - pred),
            "no_prediction": rms(x[ea + LAG:eb + LAG] - y[ea:eb])}
    integ = Integrator(gain=0.2, lag=LAG)
    c = integ.commands(y, ea, eb)          # the loop runs on the measurement
    settled = integ.settled(len(y), ea, eb)
    want["integrator"] = rms(x[ea + LAG:eb + LAG] - c)[settled]
    for name, w in want.items():
        np.testing.assert_allclose(res.controllers[name].rms_nm, w, rtol=2e-5, atol=1e-5)
        # ... and differs from the measured score by more than rounding
        assert abs(np.mean(meas.controllers[name].rms_nm ** 2) - np.mean(w ** 2)) > 1.0
    assert res.params["score"] == "truth" and res.params["truth_channel"] == "/truth/phase"
    assert meas.params["score"] == "measured" and "truth_channel" not in meas.params


def test_white_noise_score_gap_is_the_noise_of_the_target_frame(noisy_log):
    """E rms²_measured − E rms²_truth = σ² for every controller (module docstring), and the
    noise propagated through the filter is what separates the truth score from a noise-free
    prediction."""
    res = tt.replay(noisy_log, l=L, n=N, score="truth", focal=False, closed_loop="off")
    meas = tt.replay(noisy_log, l=L, n=N, focal=False, closed_loop="off")
    E = res.split.eval
    m = int(pupil.circular_mask(N_PIX).sum())
    for name in ("eof", "no_prediction", "integrator"):
        gap = np.mean(meas.controllers[name].rms_nm ** 2) - np.mean(
            res.controllers[name].rms_nm ** 2)
        # statistical error: the cross term 2<r, w>/m and the spread of ‖w‖²/m over E frames
        r2 = np.mean(res.controllers[name].rms_nm ** 2)
        tol = 4 * (2 * np.sqrt(r2) * SIGMA + SIGMA ** 2 * np.sqrt(2)) / np.sqrt(m * E)
        assert gap == pytest.approx(SIGMA ** 2, abs=tol), name
    # the headline medians follow: median_measured ≈ sqrt(median_truth² + σ²)
    t_med = res.controllers["eof"].summary["median_rms_nm"]
    m_med = meas.controllers["eof"].summary["median_rms_nm"]
    assert t_med < m_med
    assert m_med == pytest.approx(np.hypot(t_med, SIGMA), rel=0.05)

    # propagated noise: F applied to the noisy history vs to the noise-free one
    y, x = by_hand(noisy_log)
    ea, eb = res.split.eval_t
    model = EOF(n=N, alpha=res.params["alpha"], lag=LAG).fit(
        y[res.split.train_frames[0]:res.split.train_frames[1]].astype(np.float32))
    clean = rms(x[ea + LAG:eb + LAG] - model.predict(x[ea - N + 1:eb + LAG])[: eb - ea])
    F = model.filter_                       # (m, m·n)
    B = pupil.mode_basis(pupil.circular_mask(N_PIX), pupil.PTT)
    Q = np.eye(m) - B @ B.T                 # the noise's covariance is s² Q, tr(s² Q)/m = σ²
    P = np.eye(m) - 1.0 / m                 # the score removes piston
    s2 = SIGMA ** 2 * m / (m - B.shape[1])
    prop = s2 * sum(np.sum((P @ F[:, j * m:(j + 1) * m] @ Q) ** 2) for j in range(N)) / m
    assert prop > 0.5  # nm²: not negligible here
    expect = np.mean(clean ** 2) + prop
    got = np.mean(res.controllers["eof"].rms_nm ** 2)
    assert got == pytest.approx(expect, rel=0.05)


def test_grid_and_anneal_score_truth_match_replay(noisy_log, tmp_path):
    g = tt.grid(noisy_log, l=[3000, L], n=[1, N], score="truth")
    assert g.params["score"] == "truth"
    row = g.frame[(g.frame["l"] == L) & (g.frame["n"] == N)].iloc[0]
    ref = tt.replay(noisy_log, l=L, n=N, start=N - 1, eval_frames=int(row["eval"]),
                    score="truth", focal=False, closed_loop="off")
    assert row["median_nm"] == pytest.approx(
        ref.controllers["eof"].summary["median_rms_nm"], rel=1e-6)
    assert row["hold_nm"] == pytest.approx(
        ref.controllers["no_prediction"].summary["median_rms_nm"], rel=1e-6)
    gm = tt.grid(noisy_log, l=[3000, L], n=[1, N])
    assert gm.params["score"] == "measured"
    assert (gm.frame["median_nm"].to_numpy() > g.frame["median_nm"].to_numpy()).all()
    a = tt.anneal(noisy_log, l=[3000, L], n=[1, N], steps=6, seed=0, score="truth")
    assert a.params["score"] == "truth"
    best = a.summary()["best"]
    cell = g.frame[(g.frame["l"] == best["l"]) & (g.frame["n"] == best["n"])].iloc[0]
    assert best["median_nm"] == pytest.approx(cell["median_nm"], rel=1e-9)
    # the CLI: JSON and CSV parameters say which
    out = tmp_path / "g"
    assert main([ "grid", str(noisy_log), "--l", f"3000,{L}", "--n", f"1,{N}", "--score",
                  "truth", "-o", str(out), "-q", "--rrd", "", "--png", ""]) == 0
    first = (tmp_path / "g.csv").read_text().splitlines()[0]
    assert json.loads(first.split(":", 1)[1])["score"] == "truth"
    # a grid scored against the measurement cannot be annealed as if against the truth
    with pytest.raises(TTError, match="scored against the measured"):
        tt.anneal(gm, steps=3, score="truth")


def test_from_array_truth_equals_the_log(noisy_log):
    y, x = by_hand(noisy_log)
    mask = pupil.circular_mask(N_PIX)
    full = np.zeros((len(y), N_PIX * N_PIX), np.float32)
    tmeas, ttruth = full.copy(), full.copy()
    tmeas[:, mask.ravel()], ttruth[:, mask.ravel()] = y, x
    tel = tt.Telemetry.from_array(tmeas.reshape(-1, N_PIX, N_PIX), mask=mask, rate=1000.0,
                                  truth=ttruth.reshape(-1, N_PIX, N_PIX))
    a = tt.replay(tel, l=L, n=N, score="truth", focal=False, baselines=("no_prediction",))
    b = tt.replay(noisy_log, l=L, n=N, score="truth", focal=False, closed_loop="off",
                  baselines=("no_prediction",))
    for k in ("eof", "no_prediction"):
        np.testing.assert_allclose(a.controllers[k].rms_nm, b.controllers[k].rms_nm, rtol=1e-5)
    with pytest.raises(TTError, match="without a truth channel"):
        tt.replay(tt.Telemetry.from_array(tmeas.reshape(-1, N_PIX, N_PIX), mask=mask),
                  l=L, n=N, score="truth", focal=False)


def test_score_truth_on_a_log_without_truth_is_one_line(tmp_path, capsys):
    src = tmp_path / "clean.toml"
    src.write_text(scenario(noise=False, frames=400))
    log = tmp_path / "clean.mcap"
    tt.ingest(src, log)
    for cmd in (["replay", str(log), "--l", "200", "--n", "1", "--rrd", ""],
                ["grid", str(log), "--l", "100,200", "--n", "1", "-o", str(tmp_path / "g")],
                ["anneal", str(log), "--l", "100,200", "--n", "1", "--steps", "2",
                 "-o", str(tmp_path / "a")]):
        assert main([*cmd, "--score", "truth", "-q"]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, err
        assert "has no truth channel for /wfs/phase (/truth/phase is missing)" in err[0]
        assert "--score measured" in err[0]
    assert not list(tmp_path.glob("g*")) and not list(tmp_path.glob("a*"))
    with pytest.raises(TTError, match="score must be measured or truth"):
        tt.replay(log, l=200, n=1, score="thruth", focal=False)


BENCH = """
type = "bench"
name = "short-truth"
seed = 5
frames = 2600
[[atmosphere.layers]]
speed = 10.0
[control]
latency = 2.0
"""


def test_bench_log_scores_pol_against_the_dm_projection(tmp_path):
    """On a bench log ``/pol/commands`` is scored against ``/truth/dm_projection`` (the
    turbulence on the DM), through the influence functions; in modal space the same numbers."""
    from telemetry_tools.log.reader import LogReader
    from telemetry_tools.optics.dm import DMMetric

    src = tmp_path / "bench.toml"
    src.write_text(BENCH)
    log = tmp_path / "bench.mcap"
    tt.ingest(src, log)
    kw = dict(l=1500, n=1, focal=False, closed_loop="off", baselines=("no_prediction",))
    res = tt.replay(log, score="truth", **kw)
    assert res.params["truth_channel"] == "/truth/dm_projection"
    with LogReader(log) as r:
        pol = r.read("/pol/commands")
        truth = r.read("/truth/dm_projection")
        IF = r.array_attachment("influence_functions.npy")
        pm = r.array_attachment("pupil_mask.npy").astype(bool)
    x = truth.data[np.searchsorted(truth.frames, pol.frames)].astype(np.float64)
    y = pol.data.astype(np.float64)
    ea, eb = res.split.eval_t
    want = DMMetric(IF, pm).rms_nm(x[ea + LAG:eb + LAG] - y[ea:eb])
    np.testing.assert_allclose(res.controllers["no_prediction"].rms_nm, want, rtol=1e-6)
    modal = tt.replay(log, score="truth", space="modal", **kw)
    np.testing.assert_allclose(modal.controllers["no_prediction"].rms_nm, want, rtol=1e-4)
    meas = tt.replay(log, **kw)
    assert not np.allclose(meas.controllers["no_prediction"].rms_nm, want, rtol=1e-3)
