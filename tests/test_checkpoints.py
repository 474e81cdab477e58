"""Bench emulator checkpoints: exact state (plain arrays), stored by the bench ingest, used by
the closed-loop check of a replay (the same numbers as the run from frame 0, or a said fallback)."""

from __future__ import annotations

import numpy as np
import pytest

from telemetry_tools.cli import main
from telemetry_tools.errors import TTError
from telemetry_tools.log.checkpoints import (
    checkpoint_frame,
    checkpoint_name,
    decode_checkpoint,
    encode_checkpoint,
)
from telemetry_tools.optics.atmosphere import FrozenFlow
from telemetry_tools.optics.turbulence import Layer
from telemetry_tools.scenarios.bench import default_bench_path, load_bench_scenario
from telemetry_tools.sim.bench import Bench

SEVERAL = """
type = "bench"
name = "several"
seed = 7
frames = 3000
[atmosphere]
r0 = 0.12
[[atmosphere.layers]]
speed = 10.0
weight = 0.7
[[atmosphere.layers]]
speed = 23.0
direction = 35.0
weight = 0.3
L0 = 30.0
boil_time = 0.05
[control]
latency = 2.3
[record]
drop_rate = 0.1
block = 512
"""


def _default(frames: int = 3000) -> str:
    return default_bench_path().read_text().replace("frames = 70000", f"frames = {frames}")


def _same(a, b) -> None:
    for name in ("frames", "slopes", "commands", "truth", "recorded"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), name
    assert a.applied.tobytes() == b.applied.tobytes()


@pytest.mark.parametrize("toml, blocks", [(_default(), (1500, 1000, 300)),
                                          (SEVERAL, (512, 512, 700))])
def test_a_restored_bench_continues_byte_for_byte(toml, blocks):
    """Default bench, and one with two layers (one boiling, von Kármán, oblique), a fractional
    latency and random drops: restored at frame c it gives the same bytes as the bench that
    kept running (slopes, commands, truth, applied, drops), through an encode/decode."""
    sc = load_bench_scenario(toml)
    run = Bench(sc)
    run.step(blocks[0])
    state = run.state()
    assert all(a.dtype.kind in "iuf" for a in state.values())     # plain arrays, no objects
    size = sum(a.nbytes for a in state.values())
    held = sum(s.buf.nbytes + s.sbuf.nbytes for s in run._flow._screens)
    assert size < 0.5 * held, (size, held)     # the live screen rows only, not the buffers
    data = encode_checkpoint(state, scenario_sha256="x" * 64, version="v")
    assert encode_checkpoint(state, scenario_sha256="x" * 64, version="v") == data  # same bytes
    meta, back = decode_checkpoint(data)
    assert meta == {"scenario_sha256": "x" * 64, "version": "v"}
    new = Bench.from_state(sc, back)
    assert new.frame == run.frame == blocks[0]
    for k in blocks[1:]:
        _same(run.step(k), new.step(k))


def test_flow_state_of_bilinear_and_scheduled_layers_continues_exactly():
    """FrozenFlow.state / set_state for the motions and schedules the bench does not use."""
    for motion, ly in (("bilinear", Layer(r0=0.1, speed=7.0, direction=20.0)),
                       ("box", Layer(r0=0.1, speed_schedule=((0.0, 8.0), (1.0, 16.0)),
                                     r0_schedule=((0.0, 1.0), (1.0, 2.0))))):
        kw = dict(diameter=10.0, n_pix=16, rate=1000.0, seed=3, motion=motion)
        a = FrozenFlow([ly], **kw)
        a.step(333)
        b = FrozenFlow([ly], **kw)
        b.set_state(a.state())
        assert a.step(400).tobytes() == b.step(400).tobytes(), motion


def test_a_checkpoint_that_does_not_fit_is_refused_in_one_line():
    a = Bench(load_bench_scenario(_default()))
    a.step(100)
    other = Bench(load_bench_scenario(SEVERAL))
    with pytest.raises(TTError, match="does not match this flow's layers|does not fit"):
        other.copy().set_state(a.state())
    state = a.state()
    state["flow.screen0.rows"] = state["flow.screen0.rows"][1:]
    with pytest.raises(TTError, match="does not fit this layer"):
        Bench(a.scenario).set_state(state)
    with pytest.raises(TTError, match="not a bench checkpoint"):
        decode_checkpoint(b"PK\x03\x04 not a zip")
    with pytest.raises(TTError, match="plain arrays only"):
        encode_checkpoint({"x": np.array([object()])}, scenario_sha256="", version="")


@pytest.fixture(scope="module")
def ckpt_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    toml = d / "b.toml"
    toml.write_text(_default(9000))
    out = d / "b.mcap"
    assert main(["ingest", str(toml), "-o", str(out), "-q"]) == 0
    return out


def test_ingest_stores_a_checkpoint_at_every_block_boundary(ckpt_log, capsys):
    """Checkpoints at 4096 and 8192 (not 0, not the end), each the bench's exact state there:
    restored, the bench reproduces the log's recorded slopes and commands after it."""
    from telemetry_tools.log.reader import LogReader

    with LogReader(ckpt_log) as r:
        frames = sorted(f for f in map(checkpoint_frame, r.attachment_names) if f is not None)
        assert frames == [4096, 8192]
        meta, state = decode_checkpoint(r.attachment(checkpoint_name(4096)))
        slopes = r.read("/wfs/slopes", 4096, 5096)
        cmds = r.read("/dm/commands", 4096, 5096)
        toml = r.metadata["telemetry_tools"]["scenario_toml"]
        assert meta["scenario_sha256"] == r.metadata["telemetry_tools"]["source_sha256"]
    b = Bench.from_state(load_bench_scenario(toml), state).step(1000)
    assert np.array_equal(slopes.frames, b.frames)
    assert slopes.data.tobytes() == b.slopes.astype(np.float32).tobytes()
    assert cmds.data.tobytes() == b.commands.astype(np.float32).tobytes()
    assert main(["info", str(ckpt_log), "--no-verify"]) == 0
    out = capsys.readouterr().out
    assert "emulator checkpoints: 2 at frames 4,096 … 8,192" in out
    assert "bench_checkpoint_" not in out


def _check_kw(path):
    import telemetry_tools as tt

    res = tt.replay(path, l=6000, n=2, eval_frames=300, closed_loop="off", focal=False, rrd=None)
    meta = tt.load(path, stop=10).metadata
    return meta, dict(l=6000, n=2, lag=2, eval_frames=300, alpha=res.eof_info["alpha_abs"],
                      model=res.model, latency=float(meta["pol"]["latency_frames"]),
                      trained_on=res.frame_range(res.split.train_frames))


NUMBERS = ("eof_closed_loop_nm", "eof_replay_nm", "integrator_closed_loop_nm",
           "integrator_replay_nm", "eof_closed_loop_true_nm", "integrator_closed_loop_true_nm",
           "hold_replay_nm", "latency_frames", "gain_closed_loop", "gain_replay", "alpha",
           "first_compared_frame")


def test_check_from_the_checkpoint_equals_the_run_from_frame_0(ckpt_log, tmp_path,
                                                                 monkeypatch):
    """All the numbers bit-equal with and without the checkpoint; a damaged attachment, another
    scenario, another version or a log without checkpoints fall back to frame 0 and say why."""
    from telemetry_tools import _version
    from telemetry_tools.experiments.closed_loop import closed_loop_check_for_log
    from telemetry_tools.log.reader import LogReader

    meta, kw = _check_kw(ckpt_log)
    full = closed_loop_check_for_log(meta, **kw).as_dict()
    fast = closed_loop_check_for_log(meta, path=ckpt_log, **kw).as_dict()
    assert full["emulator"] == "re-run from frame 0: no log file given to read checkpoints from"
    assert fast["emulator"] == "restored from the log's checkpoint at frame 4096"
    for k in NUMBERS:
        assert fast[k] == full[k], k

    def fallback(path, metadata=meta):
        got = closed_loop_check_for_log(metadata, path=path, **kw).as_dict()
        for k in NUMBERS:
            assert got[k] == full[k], k
        return got["emulator"]

    # a flipped byte inside the checkpoint's arrays: its CRC fails
    raw = bytearray(ckpt_log.read_bytes())
    with LogReader(ckpt_log) as r:
        ai = next(a for a in r.attachment_indexes if a.name == checkpoint_name(4096))
    raw[ai.offset + ai.length - 5000] ^= 0x40
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(raw))
    del raw
    why = fallback(bad)
    assert why.startswith("re-run from frame 0: the log's checkpoint at frame 4096 is unreadable")
    assert "CRC" in why
    # the same scenario in other words: another hash, so its checkpoints are not trusted
    other = {**meta, "telemetry_tools": {**meta["telemetry_tools"], "scenario_toml":
                                         meta["telemetry_tools"]["scenario_toml"] + "\n# x\n"}}
    assert "is of another scenario" in fallback(ckpt_log, other)
    monkeypatch.setattr(_version, "__version__", "0.0.0-other")
    assert "written by telemetry_tools" in fallback(ckpt_log)
    monkeypatch.undo()
    # a log without checkpoints (as one written before they existed)
    from telemetry_tools.log.checkpoints import log_checkpoints
    from telemetry_tools.log.writer import write_log

    plain = tmp_path / "plain.mcap"
    with write_log(plain) as w:
        w.add_vector_channel("/pol/commands", 4)
        fr = np.arange(10)
        w.write("/pol/commands", fr, fr * 1_000_000, np.zeros((10, 4), np.float32))
    frame, why = log_checkpoints(plain, "")(6000, 4096)
    assert frame is None and why.startswith("the log has no emulator checkpoints")


def test_replay_starts_its_check_from_the_checkpoint(ckpt_log):
    import telemetry_tools as tt

    res = tt.replay(ckpt_log, l=6000, n=2, eval_frames=300, closed_loop_eval=300, focal=False,
                    rrd=None)
    assert res.closed_loop.extra["emulator"] == "restored from the log's checkpoint at frame 4096"
