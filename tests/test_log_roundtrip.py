"""MCAP log: bit-exact round trips, metadata, attachments, seeks, gaps, and readability by the
``mcap`` library and the protobuf runtime (real files, no mocks)."""

from __future__ import annotations

import io

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from telemetry_tools.errors import TTError
from telemetry_tools.log import schemas as sch
from telemetry_tools.log.errors import LogError
from telemetry_tools.log.reader import LogReader
from telemetry_tools.log.records import copy_rows
from telemetry_tools.log.writer import LogWriter, write_log

RATE = 1000.0


def times(frames: np.ndarray, rate: float = RATE) -> np.ndarray:
    return np.round(frames * (1e9 / rate)).astype(np.int64)


def write_simple(path, streams: dict, compression="zstd", chunk_size=1 << 16, block=97,
                 frames: dict | None = None):
    """streams: topic -> array (k, ny, nx) or (k, m); written in interleaved blocks."""
    with write_log(path, force=True, compression=compression, chunk_size=chunk_size) as w:
        w.add_metadata("telemetry_tools", {"rate_hz": repr(RATE), "units": "nm"})
        for topic, a in streams.items():
            if a.ndim == 3:
                w.add_image_channel(topic, a.shape[1], a.shape[2])
            else:
                w.add_vector_channel(topic, a.shape[1], units="nm")
        n = max(a.shape[0] for a in streams.values())
        for s in range(0, n, block):
            for topic, a in streams.items():
                fr = (frames or {}).get(topic, np.arange(a.shape[0]))[s:s + block]
                if fr.size:
                    w.write(topic, fr, times(fr), a[s:s + block])


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32).view(np.uint32)


float32_bits = hnp.arrays(np.uint32, st.tuples(st.integers(1, 40), st.integers(1, 9),
                                               st.integers(1, 7)),
                          elements=st.integers(0, 2**32 - 1))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(raw=float32_bits, comp=st.sampled_from(["zstd", "lz4", "none"]),
       chunk=st.sampled_from([1024, 5000, 1 << 20]))
def test_image_round_trip_is_bit_exact(tmp_path, raw, comp, chunk):
    # every finite float32 bit pattern (-0.0, subnormals, the largest) comes back unchanged;
    # a NaN or inf (any payload) is refused on reading, naming its first frame
    maps = raw.view(np.float32)
    vec = raw.reshape(raw.shape[0], -1)[:, ::-1].copy().view(np.float32)
    path = tmp_path / f"rt_{comp}_{chunk}.mcap"
    write_simple(path, {"/wfs/phase": maps, "/pol/commands": vec}, comp, chunk, block=13)
    finite = np.isfinite(maps.reshape(maps.shape[0], -1)).all(axis=1)
    if not finite.all():
        with LogReader(path) as r, pytest.raises(LogError) as e:
            r.read("/wfs/phase")
        assert f"frame {int(np.argmin(finite))} of /wfs/phase holds non-finite" in str(e.value)
        assert "\n" not in str(e.value)
        return
    with LogReader(path, validate_crcs=True) as r:
        b = r.read("/wfs/phase")
        assert b.data.dtype == np.float32 and b.data.shape == (maps.shape[0], maps[0].size)
        assert np.array_equal(b.data.view(np.uint32), raw.reshape(raw.shape[0], -1))
        assert np.array_equal(b.frames, np.arange(maps.shape[0]))
        assert np.array_equal(b.times_ns, times(b.frames))
        v = r.read("/pol/commands")
        assert np.array_equal(v.data.view(np.uint32), bits(vec))
        info = r.channels["/wfs/phase"]
        assert (info.kind, info.shape, info.count) == ("image", maps.shape[1:], maps.shape[0])
        assert r.channels["/pol/commands"].kind == "vector"
        r.verify()


@pytest.mark.parametrize("dtype", [np.float64, np.float16, np.int16, np.int32, np.uint16,
                                   np.uint8, np.int64])
def test_every_dtype_is_stored_as_its_float32_cast(tmp_path, dtype):
    rng = np.random.default_rng(7)
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        a = rng.integers(max(info.min, -2**40), min(info.max, 2**40), size=(50, 6, 5),
                         dtype=dtype, endpoint=True)
    else:
        a = (rng.standard_normal((50, 6, 5)) * 1e3).astype(dtype)
    path = tmp_path / "dtype.mcap"
    write_simple(path, {"/wfs/phase": a, "/wfs/slopes": a.reshape(50, -1)})
    with LogReader(path) as r:
        assert np.array_equal(bits(r.read("/wfs/phase").data), bits(a.reshape(50, -1)))
        assert np.array_equal(bits(r.read("/wfs/slopes").data), bits(a.reshape(50, -1)))


def test_metadata_and_attachments_come_back(tmp_path):
    mask = np.zeros((24, 24), bool)
    mask[4:20, 4:20] = True
    imat = np.random.default_rng(1).standard_normal((640, 448)).astype(np.float32)
    path = tmp_path / "meta.mcap"
    meta = {"rate_hz": "1000.0", "units": "nm", "scenario_toml": 'name = "x"\n[[layers]]\nr0 = 0.1\n',
            "seed": "42", "source_sha256": "ab" * 32, "unicode": "D/r₀ = 100 µm"}
    with write_log(path) as w:
        w.add_metadata("telemetry_tools", meta)
        w.add_metadata("bench", {"gain": "0.2"})
        w.add_array_attachment("pupil_mask.npy", mask)
        w.add_array_attachment("interaction_matrix.npy", imat)
        w.add_attachment("notes.txt", b"hello\x00world", "text/plain")
        w.add_image_channel("/wfs/phase", 24, 24)
        w.write("/wfs/phase", np.arange(3), times(np.arange(3)), np.ones((3, 24, 24)))
    with LogReader(path) as r:
        assert r.metadata["telemetry_tools"] == meta
        assert r.metadata["bench"] == {"gain": "0.2"}
        assert r.rate_hz == 1000.0
        m = r.array_attachment("pupil_mask.npy")
        assert m.dtype == bool and np.array_equal(m, mask)
        assert np.array_equal(r.array_attachment("interaction_matrix.npy"), imat)
        assert r.attachments["notes.txt"] == b"hello\x00world"
        assert {a.name: a.media_type for a in r.attachment_indexes}["pupil_mask.npy"] == \
            "application/x-npy"
        with pytest.raises(LogError, match="no attachment 'control_matrix.npy'"):
            r.array_attachment("control_matrix.npy")
        with pytest.raises(LogError, match="no channel /dm/commands"):
            r.read("/dm/commands")


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(start=st.integers(-5, 1300), length=st.integers(0, 400), block=st.integers(1, 300))
def test_seek_returns_exactly_the_frame_range(tmp_path_factory, start, length, block):
    path = _seek_log(tmp_path_factory)
    data = _seek_data()
    stop = start + length
    with LogReader(path) as r:
        b = r.read("/wfs/phase", start, stop)
        lo, hi = max(start, 0), min(max(stop, 0), 1200)
        want = np.arange(lo, max(hi, lo))
        assert np.array_equal(b.frames, want)
        assert np.array_equal(b.data, data[want].reshape(want.size, 64))
        got = list(r.iter_blocks("/wfs/phase", start, stop, block=block))
        assert all(len(g) == block for g in got[:-1]) and all(0 < len(g) <= block for g in got)
        if got:
            assert np.array_equal(np.concatenate([g.frames for g in got]), want)
            assert np.array_equal(np.concatenate([g.data for g in got]), b.data)
        else:
            assert want.size == 0


_SEEK: dict = {}


def _seek_data() -> np.ndarray:
    if "data" not in _SEEK:
        _SEEK["data"] = np.random.default_rng(3).standard_normal((1200, 8, 8)).astype(np.float32)
    return _SEEK["data"]


def _seek_log(factory):
    if "path" not in _SEEK:
        path = factory.mktemp("seek") / "seek.mcap"
        write_simple(path, {"/wfs/phase": _seek_data(),
                            "/wfs/slopes": _seek_data()[:, 0, :].copy()}, chunk_size=4096,
                     block=50)
        _SEEK["path"] = path
    return _SEEK["path"]


def test_seek_reads_only_the_chunks_it_needs(tmp_path):
    data = np.random.default_rng(4).standard_normal((5000, 16, 16)).astype(np.float32)
    path = tmp_path / "big.mcap"
    write_simple(path, {"/wfs/phase": data}, chunk_size=1 << 16, block=1000)
    with LogReader(path) as r:
        n_chunks = len(r.chunk_indexes)
        read = []
        orig = r._read_chunk
        r._read_chunk = lambda ci, validate=None: (read.append(ci), orig(ci, validate))[1]
        b = r.read("/wfs/phase", 2500, 2600)
        assert np.array_equal(b.data, data[2500:2600].reshape(100, -1))
        # 100 frames of 1 KiB in 64 KiB (~60-frame) chunks: at most 3 of the ~80 chunks
        assert n_chunks > 50 and 2 <= len(read) <= 3
        spans = [(f0, f1) for off, f0, f1, _ in r._frame_table["/wfs/phase"]["chunks"]
                 if off in {ci.chunk_start_offset for ci in read}]
        assert min(s[0] for s in spans) <= 2500 and max(s[1] for s in spans) >= 2599


def test_gaps_and_frames_that_do_not_start_at_zero(tmp_path):
    frames = np.r_[5:100, 103:200, 250:251, 260:300]
    data = np.arange(frames.size * 6, dtype=np.float32).reshape(-1, 6)
    path = tmp_path / "gaps.mcap"
    write_simple(path, {"/wfs/slopes": data}, frames={"/wfs/slopes": frames}, block=17,
                 chunk_size=1024)
    with LogReader(path) as r:
        assert r.gaps("/wfs/slopes") == [(100, 3), (200, 50), (251, 9)]
        info = r.channels["/wfs/slopes"]
        assert (info.first_frame, info.last_frame, info.count) == (5, 299, frames.size)
        b = r.read("/wfs/slopes", 98, 252)
        want = frames[(frames >= 98) & (frames < 252)]
        assert np.array_equal(b.frames, want)
        assert np.array_equal(b.data, data[np.searchsorted(frames, want)])
        # without the frame table the reader scans the chunks and agrees
        r._frame_table = {}
        assert r.gaps("/wfs/slopes") == [(100, 3), (200, 50), (251, 9)]
        assert np.array_equal(r.read("/wfs/slopes", 98, 252).frames, want)


def test_mcap_library_and_protobuf_read_our_files(tmp_path):
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import NonSeekingReader, make_reader

    rng = np.random.default_rng(5)
    maps = rng.standard_normal((700, 12, 10)).astype(np.float32)
    vec = rng.standard_normal((700, 33)).astype(np.float32)
    path = tmp_path / "std.mcap"
    write_simple(path, {"/wfs/phase": maps, "/dm/commands": vec}, chunk_size=20000)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 1400
        classes = {}
        for s in summary.schemas.values():
            fds = descriptor_pb2.FileDescriptorSet.FromString(s.data)
            pool = descriptor_pool.DescriptorPool()
            for fd in fds.file:
                pool.Add(fd)
            classes[s.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(s.name))
        seen = {"/wfs/phase": 0, "/dm/commands": 0}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            obj = classes[schema.id].FromString(msg.data)
            i = msg.sequence
            assert msg.log_time == times(np.array([i]))[0]
            if channel.topic == "/wfs/phase":
                assert schema.name == "foxglove.RawImage"
                assert (obj.width, obj.height, obj.encoding, obj.step) == (10, 12, "32FC1", 40)
                assert obj.frame == i
                assert obj.timestamp.seconds * 10**9 + obj.timestamp.nanos == msg.log_time
                assert np.frombuffer(obj.data, "<f4").tobytes() == maps[i].tobytes()
            else:
                assert schema.name == "tt.FrameVector"
                assert (obj.frame, obj.length) == (i, 33)
                assert np.array_equal(np.array(obj.data, np.float32), vec[i])
            seen[channel.topic] += 1
        assert seen == {"/wfs/phase": 700, "/dm/commands": 700}
        assert [m.name for m in reader.iter_metadata()][0] == "telemetry_tools"
    with open(path, "rb") as f:  # streaming read with the data-section CRC checked
        n = sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages(
            log_time_order=False))
    assert n == 1400


def test_writer_streams_in_bounded_memory(tmp_path):
    # 40 MB through a writer with 64 KiB chunks: the writer never holds more than a few chunks
    w = LogWriter(open(tmp_path / "s.mcap", "wb"), chunk_size=1 << 16, threads=1)
    w.add_image_channel("/wfs/phase", 32, 32)
    block = np.zeros((1000, 32, 32), np.float32)
    peak = 0
    for s in range(0, 10_000, 1000):
        fr = np.arange(s, s + 1000)
        w.write("/wfs/phase", fr, times(fr), block + s)
        pending = len(w._buf) + sum(len(q[2][1]) for q in w._queue if q[0] == "chunk")
        peak = max(peak, pending)
    w.finish()
    w._out.close()
    assert peak < 6 * (1 << 16)
    with LogReader(tmp_path / "s.mcap") as r:
        assert r.channels["/wfs/phase"].count == 10_000
        assert r.read("/wfs/phase", 9999, 10_000).data[0, 0] == 9000.0


def test_writer_rejects_misuse(tmp_path):
    w = LogWriter(io.BytesIO())
    w.add_vector_channel("/wfs/slopes", 4)
    with pytest.raises(ValueError, match="already registered"):
        w.add_vector_channel("/wfs/slopes", 4)
    with pytest.raises(ValueError, match="not registered"):
        w.write("/dm/commands", np.arange(2), np.arange(2), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="does not match"):
        w.write("/wfs/slopes", np.arange(2), np.arange(2), np.zeros((2, 5)))
    w.write("/wfs/slopes", np.arange(2), np.arange(2), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="not after the last frame"):
        w.write("/wfs/slopes", np.array([1]), np.array([5]), np.zeros((1, 4)))
    with pytest.raises(ValueError, match="increase"):
        w.write("/wfs/slopes", np.array([5, 4]), np.array([5, 6]), np.zeros((2, 4)))
    with pytest.raises(ValueError, match="outside 0..2"):
        w.write("/wfs/slopes", np.array([2**32]), np.array([9]), np.zeros((1, 4)))
    with pytest.raises(TTError, match="unknown compression 'gzip'"):
        LogWriter(io.BytesIO(), compression="gzip")


def test_failed_write_leaves_no_file_and_keeps_the_old_one(tmp_path):
    path = tmp_path / "t.mcap"
    path.write_bytes(b"previous")
    with pytest.raises(TTError, match="already exists"):
        with write_log(path) as w:
            pass
    with pytest.raises(RuntimeError, match="boom"):
        with write_log(path, force=True) as w:
            w.add_image_channel("/wfs/phase", 4, 4)
            w.write("/wfs/phase", np.arange(10), np.arange(10), np.zeros((10, 4, 4)))
            raise RuntimeError("boom")
    assert path.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.mcap"]


def test_copy_rows_handles_uneven_spacing():
    rng = np.random.default_rng(0)
    nbytes = 12
    gaps = rng.integers(nbytes, nbytes + 3, size=200)
    starts = np.concatenate([[5], 5 + np.cumsum(gaps)[:-1]])
    buf = rng.integers(0, 256, size=int(starts[-1]) + nbytes + 5, dtype=np.uint8).tobytes()
    out = np.empty((200, nbytes), np.uint8)
    copy_rows(buf, starts, nbytes, out)
    arr = np.frombuffer(buf, np.uint8)
    assert all(np.array_equal(out[i], arr[s:s + nbytes]) for i, s in enumerate(starts))


def test_timestamps_encode_like_protobuf():
    from google.protobuf import timestamp_pb2

    codec = sch.VectorCodec(1)
    for t in (0, 1, 999_999_999, 1_000_000_000, 3_600_000_000_123, 2**62):
        msg = codec.encode(7, t, b"\0\0\0\0")
        fields = sch.parse_fields(msg)
        ts = timestamp_pb2.Timestamp.FromString(fields[2])
        assert ts.seconds * 10**9 + ts.nanos == t
        ref = timestamp_pb2.Timestamp(seconds=t // 10**9, nanos=t % 10**9).SerializeToString()
        assert fields[2] == ref  # the same bytes as the protobuf runtime writes


# varint length steps of the nanos and seconds fields, zeros (omitted by proto3), large times
EDGE_TIMES = [0, 1, 127, 128, 16383, 16384, 2**21 - 1, 2**21, 2**28 - 1, 2**28, 999_999_999,
              10**9, 10**9 + 1, 128 * 10**9, 2**40 + 12345, 2**62 + 7]


@pytest.mark.parametrize("codec", [sch.ImageCodec(3, 4), sch.VectorCodec(7)],
                         ids=["image", "vector"])
def test_block_headers_equal_the_per_message_encoding(codec):
    fr = np.arange(len(EDGE_TIMES), dtype=np.int64) * 1_000_003 + 5
    t = np.array(EDGE_TIMES, dtype=np.int64)
    mat, lens = sch.concat_fields(codec.header_fields(fr, t), len(fr))
    for i in range(len(fr)):
        assert bytes(mat[i, :lens[i]]) == codec.header(int(fr[i]), int(t[i])), EDGE_TIMES[i]


def test_log_bytes_do_not_depend_on_how_frames_are_split_into_writes():
    """The block encoder writes the same file whether frames come one at a time or in blocks
    (chunks close after the same message), and mcap decodes every message to our codec's."""
    from mcap.reader import make_reader

    rng = np.random.default_rng(4)
    fr = np.cumsum(rng.integers(1, 3, 900)).astype(np.int64)
    t = np.sort(rng.choice(np.array(EDGE_TIMES[:13] + list(range(2 * 10**9, 3 * 10**9, 10**6))),
                           900, replace=False))
    X = rng.standard_normal((900, 4, 5)).astype(np.float32)
    files = []
    for cuts in ([900], [1] * 900, [7, 300, 1, 592]):
        b = io.BytesIO()
        w = LogWriter(b, compression="none", chunk_size=1 << 12, threads=1)
        w.add_image_channel("/wfs/phase", 4, 5)
        a = 0
        for c in cuts:
            w.write("/wfs/phase", fr[a:a + c], t[a:a + c], X[a:a + c])
            a += c
        w.finish()
        files.append(b.getvalue())
    assert files[0] == files[1] == files[2]
    codec = sch.ImageCodec(4, 5)
    msgs = list(make_reader(io.BytesIO(files[0])).iter_messages())
    assert len(msgs) == 900
    for i, (_, _, msg) in enumerate(msgs):
        assert msg.sequence == fr[i] and msg.log_time == t[i]
        assert msg.data == codec.encode(int(fr[i]), int(t[i]), X[i].tobytes())
