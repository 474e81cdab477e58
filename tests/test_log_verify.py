"""Everything a command reads from a log is verified (issue 8): a flipped bit anywhere in an
uncompressed, zstd or lz4 log gives the identical result or one line and exit 1, never a
different number; foreign MCAP files are read for what they are; frames missing at the end of a
run are reported."""

from __future__ import annotations

import contextlib
import io
import json
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from telemetry_tools.cli import main
from telemetry_tools.errors import TTError
from telemetry_tools.log.errors import DamagedLog, LogError
from telemetry_tools.log.reader import LogReader
from telemetry_tools.log.recover import recover
from telemetry_tools.log.writer import write_log
from telemetry_tools.scenarios.frozen_flow import default_scenario_path

COMPRESSIONS = ("none", "zstd", "lz4")


def _run(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return rc, out.getvalue(), err.getvalue()


def _flip(raw: bytes, bit: int) -> bytes:
    b = bytearray(raw)
    b[bit // 8] ^= 1 << (bit % 8)
    return bytes(b)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """A small simulated log (900 frames of 8 x 8) per compression, as ``tt ingest`` writes it."""
    folder = tmp_path_factory.mktemp("verify")
    text = default_scenario_path().read_text()
    text = re.sub(r"(?m)^frames = .*$", "frames = 900", text)
    text = re.sub(r"(?m)^n_pix = .*$", "n_pix = 8", text)
    toml = folder / "small.toml"
    toml.write_text(text)
    out = {}
    for comp in COMPRESSIONS:
        path = folder / comp / "t.mcap"
        path.parent.mkdir()
        assert _run(["ingest", str(toml), "-o", str(path), "--compression", comp, "-q"])[0] == 0
        out[comp] = path
    return out


# The commands that read frames, each as small as it runs, with machine-readable output.
def _commands(log: str, out: str) -> dict[str, list[str]]:
    return {
        "info": ["info", log, "-q", "--json"],
        "replay": ["replay", log, "--l", "300", "--n", "2", "--rrd", "", "--closed-loop", "off",
                   "--baseline", "integrator", "-q", "--json"],
        "grid": ["grid", log, "--l", "300", "--n", "1,2", "-o", out + "/g", "-q", "--json",
                 "--force"],
        "anneal": ["anneal", log, "--l", "200,300", "--n", "1,2", "--steps", "3", "-o",
                   out + "/a", "-q", "--json", "--force"],
    }


def _result(stdout: str, log: str, out: str) -> object:
    """The JSON a command printed, with the log's and the outputs' paths blanked and wall-clock
    timings dropped (the only things allowed to differ)."""
    d = json.loads(stdout.replace(log, "LOG").replace(out, "OUT"))

    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if "seconds" not in k and "timings" not in k}
        if isinstance(x, list):
            return [strip(v) for v in x]
        return x

    return strip(d)


@pytest.fixture(scope="module")
def reference(logs, tmp_path_factory):
    ref = {}
    for comp, path in logs.items():
        out = tmp_path_factory.mktemp(f"ref_{comp}")
        for name, argv in _commands(str(path), str(out)).items():
            rc, so, se = _run(argv)
            assert rc == 0, se
            ref[comp, name] = _result(so, str(path), str(out))
    return ref


@pytest.mark.parametrize("comp", COMPRESSIONS)
@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_a_flipped_bit_never_changes_a_number(logs, reference, tmp_path, comp, data):
    raw = logs[comp].read_bytes()
    bit = data.draw(st.integers(0, 8 * len(raw) - 1), label="bit")
    bad = tmp_path / "bad" / "t.mcap"
    bad.parent.mkdir(exist_ok=True)
    bad.write_bytes(_flip(raw, bit))
    for name, argv in _commands(str(bad), str(tmp_path)).items():
        rc, so, se = _run(argv)
        if rc == 0:
            assert _result(so, str(bad), str(tmp_path)) == reference[comp, name], name
        else:
            assert rc == 1 and so == "", (name, se)
            lines = se.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith(f"tt {name}: error: "), se


def _good_read(path) -> dict:
    with LogReader(path) as r:
        return {"meta": r.metadata, "gaps": {t: r.gaps(t, ends=True) for t in r.channels},
                "data": {t: r.read(t) for t in r.channels}}


@pytest.mark.parametrize("comp", COMPRESSIONS)
@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_every_read_of_a_flipped_log_is_exact_or_refused(logs, tmp_path, comp, data):
    """The library level, with many more positions: what the reader hands out (frames, times,
    data, metadata, gaps) is bit-identical or a one-line TTError."""
    raw = logs[comp].read_bytes()
    if comp not in _REF:
        _REF[comp] = _good_read(logs[comp])
    ref = _REF[comp]
    bit = data.draw(st.integers(0, 8 * len(raw) - 1), label="bit")
    bad = tmp_path / "t.mcap"
    bad.write_bytes(_flip(raw, bit))
    try:
        got = _good_read(bad)
        with LogReader(bad) as r:
            blocks = list(r.iter_blocks("/wfs/phase", 100, 700, block=97))
    except TTError as exc:
        assert "\n" not in str(exc)
        return
    assert got["meta"] == ref["meta"] and got["gaps"] == ref["gaps"]
    for t, b in ref["data"].items():
        g = got["data"][t]
        assert np.array_equal(g.frames, b.frames) and np.array_equal(g.times_ns, b.times_ns)
        assert np.array_equal(g.data.view(np.uint32), b.data.view(np.uint32))
    joined = np.concatenate([b.data for b in blocks])
    assert np.array_equal(joined.view(np.uint32), ref["data"]["/wfs/phase"].data[100:700]
                          .view(np.uint32))


_REF: dict[str, dict] = {}


# ------------------------------------------------------------------------------- regressions

def _small_log(path, compression="none", nan_at=None, n=200, stop=None):
    rng = np.random.default_rng(4)
    maps = rng.standard_normal((n, 6, 6)).astype(np.float32)
    vec = rng.standard_normal((n, 5)).astype(np.float32)
    if nan_at is not None:
        maps[nan_at, 2, 3] = np.nan
    with write_log(path, force=True, compression=compression, chunk_size=4096) as w:
        w.add_metadata("telemetry_tools", {"rate_hz": "1000.0", "units": "nm"})
        w.add_image_channel("/wfs/phase", 6, 6, frames_expected=n)
        w.add_vector_channel("/dm/commands", 5, frames_expected=n)
        fr = np.arange(n)
        w.write("/wfs/phase", fr, fr * 1_000_000, maps)
        k = n if stop is None else stop
        w.write("/dm/commands", fr[:k], fr[:k] * 1_000_000, vec[:k])
    return maps


@pytest.mark.parametrize("comp", COMPRESSIONS)
def test_a_non_finite_frame_is_an_error_naming_it(tmp_path, comp):
    path = tmp_path / "nan.mcap"
    _small_log(path, comp, nan_at=137)
    with LogReader(path) as r, pytest.raises(LogError) as e:
        r.read("/wfs/phase")
    msg = str(e.value)
    assert "frame 137 of /wfs/phase holds non-finite values" in msg and "\n" not in msg
    with LogReader(path) as r:
        r.read("/wfs/phase", 0, 137)  # the frames before it read as written
        with pytest.raises(LogError, match="frame 137 of /wfs/phase"):
            list(r.iter_blocks("/wfs/phase", block=10))
    rc, _, err = _run(["info", str(path), "-q"])
    assert rc == 1 and "frame 137 of /wfs/phase" in err and len(err.strip().splitlines()) == 1


def test_a_flipped_metadata_byte_is_caught(tmp_path):
    """The frame rate lives in a metadata record, which MCAP does not checksum by itself."""
    path = tmp_path / "m.mcap"
    _small_log(path)
    raw = path.read_bytes()
    pos = raw.index(b"1000.0")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(raw[:pos] + b"1008.0" + raw[pos + 6:])
    with pytest.raises(DamagedLog, match="metadata record 'telemetry_tools' at byte [0-9]+ "
                       r"\(frame rate, .*\) fails its CRC check") as e:
        LogReader(bad)
    assert "tt recover" in str(e.value)
    fixed = io.BytesIO()
    rep = recover(bad, fixed)
    # recovery drops the damaged record (its fresh CRC must not vouch for 1008 Hz) and says so
    assert any("metadata record 'telemetry_tools'" in x for x in rep.lost_records)
    (tmp_path / "fixed.mcap").write_bytes(fixed.getvalue())
    with LogReader(tmp_path / "fixed.mcap") as r:
        assert r.metadata_checked and r.rate_hz is None
        assert r.read("/wfs/phase").data.shape == (200, 36)
    fixed = io.BytesIO()
    recover(path, fixed)  # an intact source keeps every record
    (tmp_path / "fixed2.mcap").write_bytes(fixed.getvalue())
    with LogReader(tmp_path / "fixed2.mcap") as r:
        assert r.rate_hz == 1000.0 and r.metadata["telemetry_tools"]["units"] == "nm"


def test_frames_missing_at_the_end_of_a_run_are_reported(tmp_path):
    path = tmp_path / "end.mcap"
    _small_log(path, stop=150)
    with LogReader(path) as r:
        assert r.gaps("/dm/commands") == []  # between its first and last frame: none
        assert r.gaps("/dm/commands", ends=True) == [(150, 50)]
        assert r.gaps("/wfs/phase", ends=True) == []
        assert r.run_range() == (0, 199)
    rc, out, _ = _run(["info", str(path), "-q", "--json"])
    assert rc == 0
    c = json.loads(out)["channels"]["/dm/commands"]
    assert c["missing_at_end"] == 50 and c["missing_frames"] == 50 and c["gaps"] == [[150, 50]]
    rc, out, _ = _run(["info", str(path), "-q"])
    assert "50 missing in 1 (150-199)" in out


def test_the_expected_frame_count_marks_the_end_of_a_run(tmp_path):
    """Every channel cut short (a recording that stopped early): the channel metadata says how
    many frames the source had."""
    path = tmp_path / "cut.mcap"
    with write_log(path, compression="none") as w:
        w.add_vector_channel("/dm/commands", 3, frames_expected=100)
        w.write("/dm/commands", np.arange(80), np.arange(80) * 1000, np.ones((80, 3)))
    with LogReader(path) as r:
        assert r.gaps("/dm/commands", ends=True) == [(80, 20)]


# ------------------------------------------------------------------------------- foreign files

def _foreign(path, n=100, compression="zstd", crcs=True, sequence=lambda i: 0):
    from mcap.writer import CompressionType, Writer

    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE}[compression]
    payloads = [f"message {i}: {np.sin(i):.6f}".encode() for i in range(n)]
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=300, compression=comp, enable_crcs=crcs)
        w.start(profile="", library="another tool")
        sid = w.register_schema("Text", "jsonschema", b"{}")
        cid = w.register_channel("/text", "json", sid)
        for i, p in enumerate(payloads):
            w.add_message(cid, log_time=1000 * i, data=p, publish_time=1000 * i,
                          sequence=sequence(i))
        w.finish()
    return payloads


@pytest.mark.parametrize("comp", COMPRESSIONS)
def test_recover_keeps_every_message_of_a_log_whose_sequences_are_all_zero(tmp_path, comp):
    from mcap.reader import make_reader

    src = tmp_path / "foreign.mcap"
    payloads = _foreign(src, compression=comp)
    out = io.BytesIO()
    rep = recover(src, out)
    fixed = tmp_path / "fixed.mcap"
    fixed.write_bytes(out.getvalue())
    assert rep.topics["/text"].recovered == 100 and not rep.damaged
    assert "/text: recovered 100 of 100 messages" in "\n".join(rep.lines())
    with open(fixed, "rb") as f:
        msgs = [(m.log_time, m.sequence, m.data) for _, _, m in
                make_reader(f, validate_crcs=True).iter_messages(log_time_order=False)]
    assert msgs == [(1000 * i, 0, p) for i, p in enumerate(payloads)]
    # a damaged foreign file: the chunks before the damage come back in order
    raw = src.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw[: len(raw) // 2])
    out = io.BytesIO()
    rep = recover(cut, out)
    (tmp_path / "cut_fixed.mcap").write_bytes(out.getvalue())
    with open(tmp_path / "cut_fixed.mcap", "rb") as f:
        got = [m.data for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert 0 < len(got) < 100 and got == payloads[: len(got)]


def test_a_foreign_log_is_described_not_misread(tmp_path):
    src = tmp_path / "foreign.mcap"
    _foreign(src, compression="none", crcs=False)
    with LogReader(src) as r:
        c = r.channels["/text"]
        assert c.kind == "other" and c.count == 100
        with pytest.raises(LogError, match="not a frame channel written by telemetry_tools"):
            r.read("/text")
        r.verify()
        assert r.unchecked_chunks and not r.metadata_checked
    rc, out, _ = _run(["info", str(src), "-q", "--json"])
    d = json.loads(out)
    # said, not assumed: nothing vouches for these chunks' bytes
    assert rc == 0 and d["chunks_without_crc"] == len(d and LogReader(src).chunk_indexes)
    assert d["metadata_checked"] is False
    rc, _, err = _run(["replay", str(src), "--channel", "/text", "--rrd", "", "-q"])
    assert rc == 1 and len(err.strip().splitlines()) == 1
