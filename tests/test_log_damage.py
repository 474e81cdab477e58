"""Damaged logs: a cut file and a flipped byte each give one clear error, and recovery returns
every complete chunk bit-exact (property tests over cut points and byte positions)."""

from __future__ import annotations

import io
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from telemetry_tools.log.errors import DamagedLog
from telemetry_tools.log.reader import LogReader
from telemetry_tools.log.recover import recover
from telemetry_tools.log.writer import write_log

N = 600
RATE = 1000.0


class _Good(dict):
    def __repr__(self) -> str:  # keep hypothesis reports short
        return f"<good log {self.get('path')}>"


_CACHE = _Good()


def _data():
    rng = np.random.default_rng(11)
    return (rng.standard_normal((N, 10, 12)).astype(np.float32),
            rng.standard_normal((N, 20)).astype(np.float32))


def _make(path):
    maps, vec = _data()
    with write_log(path, force=True, chunk_size=8192) as w:
        w.add_metadata("telemetry_tools", {"rate_hz": "1000.0", "units": "nm", "seed": "11"})
        w.add_array_attachment("pupil_mask.npy", np.ones((10, 12), bool))
        w.add_image_channel("/wfs/phase", 10, 12, frames_expected=N)
        w.add_vector_channel("/dm/commands", 20, units="nm", frames_expected=N)
        for s in range(0, N, 50):
            fr = np.arange(s, s + 50)
            t = np.round(fr * 1e9 / RATE).astype(np.int64)
            w.write("/wfs/phase", fr, t, maps[s:s + 50])
            w.write("/dm/commands", fr, t, vec[s:s + 50])


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    if "path" not in _CACHE:
        path = tmp_path_factory.mktemp("damage") / "telemetry.mcap"
        _make(path)
        with LogReader(path) as r:
            table = {t: e["chunks"] for t, e in r._frame_table.items()}
            chunks = [(ci.chunk_start_offset, ci.chunk_length) for ci in r.chunk_indexes]
        _CACHE.update(path=path, raw=path.read_bytes(), table=table, chunks=chunks)
    return _CACHE


def _frames_in_chunks(good, keep) -> dict[str, set[int]]:
    out = {}
    for topic, entries in good["table"].items():
        out[topic] = {f for off, f0, f1, _ in entries if keep(off) for f in range(f0, f1 + 1)}
    return out


def _check_recovered(path, good, expected: dict[str, set[int]]) -> None:
    maps, vec = _data()
    ref = {"/wfs/phase": maps.reshape(N, -1), "/dm/commands": vec}
    with LogReader(path, validate_crcs=True) as r:
        r.verify()
        for topic, want in expected.items():
            if not want:
                assert r.channels.get(topic) is None or r.channels[topic].count == 0
                continue
            b = r.read(topic)
            assert set(b.frames.tolist()) == want
            # bit-exact, frame by frame
            assert np.array_equal(b.data.view(np.uint32), ref[topic][b.frames].view(np.uint32))


def _write(tmp_path, name, data: bytes):
    p = tmp_path / name
    p.write_bytes(data)
    return p


def test_cut_in_half_names_the_damage_and_recovers_every_complete_chunk(good, tmp_path):
    raw = good["raw"]
    cut = len(raw) // 2
    bad = _write(tmp_path, "telemetry.mcap", raw[:cut])
    with pytest.raises(DamagedLog) as e:
        LogReader(bad)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(f"telemetry.mcap is damaged: truncated at byte {cut} (summary missing)")
    assert "tt recover" in msg
    out = io.BytesIO()
    rep = recover(bad, out)
    fixed = _write(tmp_path, "fixed.mcap", out.getvalue())
    expected = _frames_in_chunks(good, lambda off: off + dict(good["chunks"])[off] <= cut)
    assert sum(map(len, expected.values())) > 0.4 * 2 * N
    _check_recovered(fixed, good, expected)
    assert rep.truncated_at == cut and not rep.summary_intact
    lost = N - len(expected["/wfs/phase"])
    # frames_expected lets the report name the lost tail exactly
    assert rep.topics["/wfs/phase"].missing == [(N - lost, lost)]
    assert rep.topics["/wfs/phase"].recovered == N - lost
    with LogReader(fixed) as r:
        assert r.metadata["telemetry_tools"]["seed"] == "11"
        assert np.array_equal(r.array_attachment("pupil_mask.npy"), np.ones((10, 12), bool))
        assert r.metadata["telemetry_tools.recovery"]["chunks_recovered"] == \
            str(rep.chunks_recovered)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frac=st.floats(0.0, 1.0, exclude_max=True))
def test_any_cut_is_an_error_and_recovery_keeps_the_chunks_before_it(good, tmp_path, frac):
    raw = good["raw"]
    cut = 8 + int(frac * (len(raw) - 8))
    bad = _write(tmp_path, "cut.mcap", raw[:cut])
    with pytest.raises(DamagedLog, match=r"cut\.mcap is damaged: truncated at byte"):
        LogReader(bad)
    out = io.BytesIO()
    recover(bad, out)
    fixed = _write(tmp_path, "cut_fixed.mcap", out.getvalue())
    chunk_len = dict(good["chunks"])
    _check_recovered(fixed, good, _frames_in_chunks(good, lambda o: o + chunk_len[o] <= cut))


def _flip(raw: bytes, pos: int) -> bytes:
    b = bytearray(raw)
    b[pos] ^= 0x5A
    return bytes(b)


def _open_and_verify(path) -> None:
    with LogReader(path) as r:
        r.verify()
        for topic in r.channels:
            r.read(topic)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_any_flipped_byte_is_detected_and_recovery_keeps_every_other_chunk(good, tmp_path, data):
    raw = good["raw"]
    pos = data.draw(st.integers(0, len(raw) - 1), label="pos")
    bad = _write(tmp_path, "flip.mcap", _flip(raw, pos))
    with pytest.raises(DamagedLog) as e:
        _open_and_verify(bad)
    assert "\n" not in str(e.value) and "flip.mcap is damaged: " in str(e.value)
    if pos < 8:
        return  # a damaged magic: recovery still works but there is nothing chunk-specific
    out = io.BytesIO()
    rep = recover(bad, out)
    fixed = _write(tmp_path, "flip_fixed.mcap", out.getvalue())
    # Bytes 9-24 of a chunk record are its message time range: a flip there leaves every message
    # and its CRC intact, so recovery rightly keeps them (and rewrites the range).
    hit = [off for off, n in good["chunks"] if off <= pos < off + n
           and not off + 9 <= pos < off + 25]
    _check_recovered(fixed, good, _frames_in_chunks(good, lambda o: o not in hit))
    assert rep.damaged or not hit


def test_flipped_byte_in_a_chunk_names_the_chunk_and_its_frames(good, tmp_path):
    raw = good["raw"]
    off, n = good["chunks"][5]
    bad = _write(tmp_path, "telemetry.mcap", _flip(raw, off + n // 2))
    with pytest.raises(DamagedLog) as e:
        LogReader(bad).read("/wfs/phase")
    spans = {t: (f0, f1) for t, ent in good["table"].items() for o, f0, f1, _ in ent if o == off}
    msg = str(e.value)
    assert f"chunk 5 at byte {off}" in msg
    for topic, (f0, f1) in spans.items():
        assert f"frames {f0}-{f1} of {topic}" in msg
    out = io.BytesIO()
    rep = recover(bad, out)
    assert [c.offset for c in rep.chunks_lost] == [off]
    assert rep.chunks_lost[0].frames == spans
    for topic, (f0, f1) in spans.items():
        assert rep.topics[topic].missing == [(f0, f1 - f0 + 1)]
    # uncompressed chunks are caught by their CRC when asked (zstd's checksum otherwise)
    assert rep.topics["/wfs/phase"].recovered == N - (spans["/wfs/phase"][1] -
                                                      spans["/wfs/phase"][0] + 1)


def test_uncompressed_flip_is_caught_without_asking(tmp_path):
    """Issue 8: a flipped float in a ``--compression none`` log used to be read silently."""
    maps = np.random.default_rng(2).standard_normal((200, 8, 8)).astype(np.float32)
    path = tmp_path / "none.mcap"
    with write_log(path, compression="none", chunk_size=4096) as w:
        w.add_image_channel("/wfs/phase", 8, 8)
        w.write("/wfs/phase", np.arange(200), np.arange(200) * 1_000_000, maps)
    with LogReader(path) as r:
        ci = r.chunk_indexes[3]
    raw = path.read_bytes()
    # flip a data byte well inside the chunk's payload (not a header byte)
    bad = _write(tmp_path, "none_bad.mcap", _flip(raw, ci.chunk_start_offset + ci.chunk_length - 9))
    for reader in (LogReader(bad), LogReader(bad, validate_crcs=True)):
        with reader, pytest.raises(DamagedLog, match="fails its CRC check") as e:
            reader.read("/wfs/phase")
        assert "\n" not in str(e.value) and "tt recover" in str(e.value)
        with LogReader(bad) as r, pytest.raises(DamagedLog, match="fails its CRC check"):
            list(r.iter_blocks("/wfs/phase", 30, 60, block=7))


def test_cli_reports_damage_in_one_line_and_recovers(good, tmp_path):
    raw = good["raw"]
    bad = _write(tmp_path, "telemetry.mcap", raw[: len(raw) // 2])
    run = [sys.executable, "-m", "telemetry_tools"]
    p = subprocess.run([*run, "info", str(bad)], capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 1
    assert p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "truncated at byte" in lines[0] and "tt recover" in lines[0]
    p = subprocess.run([*run, "recover", str(bad), "-o", str(tmp_path / "good.mcap"), "-q"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "/wfs/phase: recovered" in p.stdout and "missing" in p.stdout
    p = subprocess.run([*run, "info", str(tmp_path / "good.mcap"), "-q", "--json"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    import json

    d = json.loads(p.stdout)
    assert d["verified"] is True and 0 < d["channels"]["/wfs/phase"]["frames"] < N
    # the output exists now: a second recovery needs --force
    p = subprocess.run([*run, "recover", str(bad), "-o", str(tmp_path / "good.mcap"), "-q"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 1 and "already exists" in p.stderr


def test_not_an_mcap_file(tmp_path):
    from telemetry_tools.errors import TTError

    p = _write(tmp_path, "x.mcap", b"PK\x03\x04 not a log at all" * 10)
    with pytest.raises(TTError, match="is not an MCAP log") as e:
        LogReader(p)
    assert not isinstance(e.value, DamagedLog)
    with pytest.raises(TTError, match="nothing to recover"):
        recover(p, io.BytesIO())
    with pytest.raises(TTError, match="cannot open"):
        LogReader(tmp_path / "missing.mcap")


def test_flips_in_the_records_before_the_first_chunk_lose_no_frames(good, tmp_path):
    """Header, schema and channel records precede the chunks; the summary repeats them, so a
    flipped byte there (e.g. a channel id) must cost no frame and must not define a topic twice."""
    first_chunk = min(off for off, _ in good["chunks"])
    everything = _frames_in_chunks(good, lambda o: True)
    for pos in range(8, first_chunk, 5):
        bad = _write(tmp_path, "flip.mcap", _flip(good["raw"], pos))
        out = io.BytesIO()
        recover(bad, out)
        fixed = _write(tmp_path, "flip_fixed.mcap", out.getvalue())
        _check_recovered(fixed, good, everything)
