"""A streaming MCAP writer for frame telemetry (pupil maps and vectors), vectorised over blocks.

The file is standard MCAP (readable by ``mcap``, ``rerun mcap convert`` and Foxglove): a header,
schema and channel records, compressed chunks each followed by its message indexes, metadata and
attachment records, a data-end record with the data-section CRC, and a summary (schemas,
channels, statistics, chunk / attachment / metadata indexes, summary offsets) behind a footer.
Records other than messages are serialised with ``mcap.records``; message records are assembled
here from precomputed bytes because ``mcap.writer.Writer.add_message`` costs ~5 us a message.

Beyond the MCAP standard:
- chunks are compressed with an embedded checksum (zstd / lz4 frame checksums) as well as the
  chunk CRC, so a flipped byte in compressed data is caught even without CRC validation;
- compression runs in a worker thread while the caller produces the next block;
- at ``finish`` a metadata record ``telemetry_tools.frames`` stores, per topic, the frame range of
  every chunk and the gaps, so readers seek frame ranges exactly through the chunk index.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import struct
from collections import deque
from collections.abc import Iterator, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, BinaryIO

import numpy as np
from isal.isal_zlib import crc32  # zlib's CRC-32, ~8x faster (over every byte written)

from telemetry_tools._version import __version__
from telemetry_tools.errors import TTError
from telemetry_tools.log import schemas as sch
from telemetry_tools.log.records import OPCODES

MAGIC = b"\x89MCAP0\r\n"
COMPRESSIONS = ("zstd", "lz4", "none")
DEFAULT_CHUNK_SIZE = 1 << 20
FRAMES_RECORD = "telemetry_tools.frames"
# The last metadata record: the CRC32 of each metadata record before it (whole record, as in the
# file), in file order. MCAP gives metadata no CRC of its own (only the data-section CRC, which
# costs a read of the whole file), and the frame rate, units and frame table live there.
CHECK_RECORD = "telemetry_tools.check"
MAX_SEQUENCE = (1 << 32) - 1  # MCAP message sequence is uint32

_OP_MESSAGE, _OP_CHUNK, _OP_MESSAGE_INDEX = (OPCODES[k] for k in ("message", "chunk",
                                                                 "message_index"))
_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, crc
_MSG_INDEX_HEAD = struct.Struct("<BQHI")


_MSG_DTYPE = np.dtype([("op", "u1"), ("length", "<u8"), ("channel", "<u2"),
                       ("sequence", "<u4"), ("log_time", "<u8"), ("publish_time", "<u8")])
assert _MSG_DTYPE.itemsize == _MSG_HEAD.size  # packed, as the struct


def _assemble(pre: np.ndarray, plen: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Message records one after the other: ``pre[i, :plen[i]]`` then ``rows[i]``.

    Consecutive messages of one prefix length form a regular 2-D block, filled with two
    slice copies; the length changes only when a timestamp varint grows (a few times a second
    of log time)."""
    k, nb = rows.shape
    out = np.empty(int(plen.sum()) + k * nb, np.uint8)
    cuts = [0, *(np.flatnonzero(np.diff(plen)) + 1).tolist(), k]
    pos = 0
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        n, w = b - a, int(plen[a])
        blk = out[pos:pos + n * (w + nb)].reshape(n, w + nb)
        blk[:, :w] = pre[a:b, :w]
        blk[:, w:] = rows[a:b]
        pos += n * (w + nb)
    return out


def compress(kind: str, data: bytes | bytearray, level: int | None = None) -> bytes:
    """Compress one chunk's records (with the format's own checksum)."""
    if kind == "zstd":
        import zstandard

        # level 1: float32 maps compress no better at 3 (sizes within 0.3 %) and twice as fast
        return zstandard.ZstdCompressor(level=1 if level is None else level, write_checksum=True,
                                        write_content_size=True).compress(data)
    if kind == "lz4":
        import lz4.frame

        return lz4.frame.compress(bytes(data), content_checksum=True, store_size=True,
                                  compression_level=0 if level is None else level)
    return bytes(data)


def _compress_job(kind: str, data: bytearray, level: int | None) -> tuple[bytes, int]:
    return compress(kind, data, level), crc32(data)


@dataclass
class _Channel:
    id: int
    topic: str
    kind: str
    codec: sch.Codec | None
    schema_id: int
    count: int = 0
    first: int = -1
    last: int = -1
    last_time: int = -1
    gaps: list[list[int]] = field(default_factory=list)
    chunks: list[list[int]] = field(default_factory=list)  # [chunk number, first, last, count]


class LogWriter:
    """Write frame telemetry to an MCAP stream, one chunk at a time (bounded memory).

    Parameters
    ----------
    stream : binary file
        Written from its current position, which must be the start of the file (MCAP offsets
        are absolute). Not closed by the writer.
    compression : {"zstd", "lz4", "none"}
        Chunk compression.
    chunk_size : int
        Uncompressed bytes per chunk (seek granularity; ~1 MiB is a good trade-off).
    level : int, optional
        Compression level (zstd default 1, lz4 default 0).
    threads : int
        Compression worker threads (0 = compress in the calling thread).

    Examples
    --------
    >>> with write_log("t.mcap") as w:                                   # doctest: +SKIP
    ...     w.add_metadata("telemetry_tools", {"rate_hz": "1000"})
    ...     w.add_image_channel("/wfs/phase", 24, 24)
    ...     w.write("/wfs/phase", frames, (frames * 1_000_000), maps)
    """

    def __init__(self, stream: BinaryIO, compression: str = "zstd",
                 chunk_size: int = DEFAULT_CHUNK_SIZE, *, level: int | None = None,
                 threads: int = 1) -> None:
        if compression not in COMPRESSIONS:
            raise TTError(f"unknown compression {compression!r}; choose one of "
                          f"{', '.join(COMPRESSIONS)}")
        if chunk_size < 1024:
            raise ValueError("chunk_size below 1 KiB")
        from mcap.data_stream import RecordBuilder  # noqa: F401  (fail early if mcap is missing)

        self._out = stream
        self.compression = compression
        self.chunk_size = int(chunk_size)
        self._level = level
        self._pool = ThreadPoolExecutor(max_workers=threads) if threads > 0 else None
        self._max_pending = max(2, 2 * threads)
        self._queue: deque[Any] = deque()
        self._pos = 0
        self._crc = 0
        self._meta_crcs: list[str] = []
        self._finished = False
        self._aborted = False
        self._schemas: dict[str, int] = {}
        self._schema_records: list[Any] = []
        self._channels: dict[str, _Channel] = {}
        self._channel_records: list[Any] = []
        self._chunk_indexes: list[Any] = []
        self._chunk_offsets: dict[int, int] = {}
        self._attachment_indexes: list[Any] = []
        self._metadata_indexes: list[Any] = []
        self._message_count = 0
        self._msg_start: int | None = None
        self._msg_end = 0
        self._chunk_no = 0
        self._new_chunk()
        self._write(MAGIC)
        from mcap.records import Header

        self._emit_record(Header(profile="", library=f"telemetry_tools/{__version__}"))

    # ------------------------------------------------------------------ channels and records

    def _register_schema(self, name: str, encoding: str = "protobuf",
                         data: bytes | None = None) -> int:
        from mcap.records import Schema

        if name not in self._schemas:
            sid = len(self._schemas) + 1
            record = Schema(id=sid, name=name, encoding=encoding,
                            data=sch.file_descriptor_set(name) if data is None else data)
            self._schemas[name] = sid
            self._schema_records.append(record)
            self._emit_record(record)
        return self._schemas[name]

    def _register_channel(self, topic: str, kind: str, codec: sch.Codec | None, schema_id: int,
                          metadata: Mapping[str, str], message_encoding: str = "protobuf") -> None:
        from mcap.records import Channel

        if topic in self._channels:
            raise ValueError(f"channel {topic} is already registered")
        if len(self._channels) >= 65535:
            raise ValueError("too many channels")
        cid = len(self._channels) + 1
        record = Channel(id=cid, topic=topic, message_encoding=message_encoding,
                         schema_id=schema_id, metadata={k: str(v) for k, v in metadata.items()})
        self._channels[topic] = _Channel(cid, topic, kind, codec, schema_id)
        self._channel_records.append(record)
        self._emit_record(record)

    def add_image_channel(self, topic: str, height: int, width: int, *, units: str = "nm",
                          frames_expected: int | None = None,
                          metadata: Mapping[str, str] | None = None) -> None:
        """Register a channel of ``height x width`` float32 maps (``foxglove.RawImage`` 32FC1)."""
        if height < 1 or width < 1:
            raise ValueError("image height and width must be positive")
        meta = {"kind": "image", "shape": f"{int(height)},{int(width)}", "dtype": "float32",
                "units": units, **(metadata or {})}
        if frames_expected is not None:
            meta["frames_expected"] = str(int(frames_expected))
        sid = self._register_schema(sch.IMAGE_SCHEMA)
        self._register_channel(topic, "image", sch.ImageCodec(height, width), sid, meta)

    def add_vector_channel(self, topic: str, length: int, *, units: str = "",
                           frames_expected: int | None = None,
                           metadata: Mapping[str, str] | None = None) -> None:
        """Register a channel of float32 vectors of ``length`` values (``tt.FrameVector``)."""
        if length < 1:
            raise ValueError("vector length must be positive")
        meta = {"kind": "vector", "shape": str(int(length)), "dtype": "float32", "units": units,
                **(metadata or {})}
        if frames_expected is not None:
            meta["frames_expected"] = str(int(frames_expected))
        sid = self._register_schema(sch.VECTOR_SCHEMA)
        self._register_channel(topic, "vector", sch.VectorCodec(length), sid, meta)

    def add_raw_channel(self, topic: str, schema_name: str, schema_encoding: str,
                        schema_data: bytes, message_encoding: str,
                        metadata: Mapping[str, str]) -> None:
        """Register a channel copied from another log (used by recovery); write with
        :meth:`write_raw`. Channels of our own schemas get their codec back from ``metadata``."""
        codec = None
        kind = metadata.get("kind", "other")
        if kind in ("image", "vector") and schema_name in (sch.IMAGE_SCHEMA, sch.VECTOR_SCHEMA):
            shape = tuple(int(s) for s in metadata["shape"].split(","))
            codec = sch.codec_for(schema_name, shape)
        sid = self._register_schema(schema_name, schema_encoding, schema_data) if schema_name \
            else 0
        self._register_channel(topic, kind, codec, sid, metadata, message_encoding)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add a metadata record (string keys and values)."""
        from mcap.records import Metadata, MetadataIndex

        record = Metadata(name=name, metadata={str(k): str(v) for k, v in data.items()})

        def index(offset: int, length: int) -> None:
            self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

        raw = self._emit_record(record, index)
        if name != CHECK_RECORD:
            self._meta_crcs.append(f"{crc32(raw):08x}")

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream",
                       log_time: int = 0, create_time: int = 0) -> None:
        """Add an attachment (a file carried inside the log, with its own CRC)."""
        from mcap.records import Attachment, AttachmentIndex

        record = Attachment(create_time=create_time, log_time=log_time, name=name,
                            media_type=media_type, data=bytes(data))

        def index(offset: int, length: int) -> None:
            self._attachment_indexes.append(AttachmentIndex(
                offset=offset, length=length, log_time=log_time, create_time=create_time,
                data_size=len(record.data), name=name, media_type=media_type))

        self._emit_record(record, index)

    def add_array_attachment(self, name: str, array: np.ndarray) -> None:
        """Attach a numpy array as the bytes of ``np.save`` (media type ``application/x-npy``)."""
        buf = io.BytesIO()
        np.save(buf, np.asarray(array), allow_pickle=False)
        self.add_attachment(name, buf.getvalue(), "application/x-npy")

    # ------------------------------------------------------------------ messages

    def write(self, topic: str, frames: np.ndarray, times_ns: np.ndarray,
              data: np.ndarray) -> None:
        """Append ``k`` frames to a channel.

        Parameters
        ----------
        topic : str
            A registered channel.
        frames : int array (k,)
            Frame counters, strictly increasing, after the channel's last frame, < 2**32.
        times_ns : int array (k,)
            Log times in ns, non-decreasing, >= 0 (``frame * 1e9 / rate`` for uniform sampling).
        data : array (k, height, width), (k, height*width) or (k, length)
            Values; stored as little-endian float32 (other dtypes are cast).
        """
        ch = self._channel(topic)
        if ch.codec is None:
            raise ValueError(f"channel {topic} takes raw messages only (write_raw)")
        frames = np.asarray(frames)
        times_ns = np.asarray(times_ns)
        if frames.ndim != 1 or times_ns.shape != frames.shape:
            raise ValueError("frames and times_ns must be 1-D arrays of the same length")
        k = frames.shape[0]
        if k == 0:
            return
        if not (np.issubdtype(frames.dtype, np.integer) and np.issubdtype(times_ns.dtype,
                                                                          np.integer)):
            raise ValueError("frames and times_ns must be integer arrays")
        m = ch.codec.length
        arr = np.asarray(data)
        if arr.shape[:1] != (k,) or int(np.prod(arr.shape[1:], dtype=np.int64)) != m or \
                (arr.ndim > 2 and arr.shape[1:] != ch.codec.shape):
            raise ValueError(f"{topic}: data of shape {arr.shape} does not match {k} frames of "
                             f"shape {ch.codec.shape}")
        arr = np.ascontiguousarray(arr.reshape(k, m), dtype="<f4")
        fl = frames.astype(np.int64).tolist()
        tl = times_ns.astype(np.int64).tolist()
        self._check_order(ch, frames.astype(np.int64), times_ns.astype(np.int64))
        nb = ch.codec.nbytes
        cid = ch.id
        limit = self.chunk_size
        # Every message's bytes built at once (numpy) rather than one message at a time
        # (6-13 us each): the record head, the protobuf header, the data prefix, then the row.
        fr64, tr64 = np.asarray(fl, np.int64), np.asarray(tl, np.int64)
        hmat, hlen = sch.concat_fields(ch.codec.header_fields(fr64, tr64), k)
        head = np.empty(k, _MSG_DTYPE)
        head["op"] = _OP_MESSAGE
        head["length"] = 22 + len(ch.codec.data_prefix) + nb + hlen
        head["channel"] = cid
        head["sequence"] = fr64
        head["log_time"] = tr64
        head["publish_time"] = tr64
        pre, plen = sch.concat_fields(
            [(head.view(np.uint8).reshape(k, _MSG_HEAD.size), _MSG_HEAD.size), (hmat, hlen),
             sch.const_field(ch.codec.data_prefix, k)], k)
        rows = arr.view(np.uint8).reshape(k, nb)
        ends = np.cumsum(plen + nb)  # end of each message, counted from the first
        i = 0
        while i < k:
            # one chunk's worth of messages per pass; the chunk may already hold some
            buf = self._buf
            times, offs = self._chunk_lists(cid, fl[i])
            before = int(ends[i - 1]) if i else 0
            base = len(buf) - before  # buffer offset = base + (message start from the first)
            # the chunk closes after the first message that brings it to the limit
            j = min(int(np.searchsorted(ends, limit - base, "left")), k - 1) + 1
            offs.extend((base + np.concatenate(([before], ends[i:j - 1]))).tolist())
            times.extend(tl[i:j])
            buf += memoryview(_assemble(pre[i:j], plen[i:j], rows[i:j]))
            i = j
            rng = self._idx[cid][2]
            rng[1] = fl[i - 1]
            rng[2] = len(offs)
            if len(buf) >= limit:
                self._finalize_chunk()
        self._update_stats(ch, fl, tl)

    def write_raw(self, topic: str, sequence: int, log_time: int, publish_time: int,
                  payload: bytes) -> None:
        """Append one message whose payload is already encoded (recovery copies these).

        Frame channels keep the frame-counter rule (sequence increasing, times not decreasing);
        other channels (another tool's) are copied in the order given: their sequence numbers
        need not mean anything (MCAP allows them all to be 0) and their log times need not be
        ordered.
        """
        ch = self._channel(topic)
        if not 0 <= sequence <= MAX_SEQUENCE or log_time < 0 or publish_time < 0:
            raise ValueError("sequence or times out of range")
        if ch.codec is not None:
            self._check_order(ch, np.array([sequence]), np.array([log_time]))
        buf = self._buf
        off = len(buf)
        buf += _MSG_HEAD.pack(_OP_MESSAGE, 22 + len(payload), ch.id, sequence, log_time,
                              publish_time)
        buf += payload
        times, offs = self._chunk_lists(ch.id, sequence)
        times.append(log_time)
        offs.append(off)
        rng = self._idx[ch.id][2]
        rng[0], rng[1] = min(rng[0], sequence), max(rng[1], sequence)
        rng[2] = len(offs)
        self._update_stats(ch, [sequence], [log_time])
        if len(buf) >= self.chunk_size:
            self._finalize_chunk()

    def _channel(self, topic: str) -> _Channel:
        if self._finished or self._aborted:
            raise ValueError("the log is finished")
        try:
            return self._channels[topic]
        except KeyError:
            raise ValueError(f"channel {topic} is not registered (add_image_channel / "
                             "add_vector_channel first)") from None

    @staticmethod
    def _check_order(ch: _Channel, frames: np.ndarray, times: np.ndarray) -> None:
        if frames[0] <= ch.last or frames.min() < 0 or frames.max() > MAX_SEQUENCE:
            raise ValueError(f"{ch.topic}: frame {int(frames[0])} is not after the last frame "
                             f"written ({ch.last}) or is outside 0..2**32-1")
        if times[0] < ch.last_time or times.min() < 0:
            raise ValueError(f"{ch.topic}: log times must be >= 0 and non-decreasing")
        if frames.size > 1 and ((np.diff(frames) <= 0).any() or (np.diff(times) < 0).any()):
            raise ValueError(f"{ch.topic}: frames must increase and times must not decrease")

    def _chunk_lists(self, cid: int, frame: int) -> tuple[list[int], list[int]]:
        """(log times, offsets) of channel ``cid`` in the open chunk; ``frame`` starts it."""
        idx = self._idx.get(cid)
        if idx is None:
            idx = self._idx[cid] = ([], [], [frame, frame, 0])
        return idx[0], idx[1]

    def _update_stats(self, ch: _Channel, fl: list[int], tl: list[int]) -> None:
        f0 = fl[0]
        if ch.codec is None:  # another tool's channel: sequence numbers are no frame counter
            ch.first = f0 if ch.first < 0 else min(ch.first, min(fl))
            ch.last = max(ch.last, max(fl))
            ch.last_time = max(ch.last_time, max(tl))
            ch.count += len(fl)
            self._message_count += len(fl)
            self._msg_start = min(tl) if self._msg_start is None else min(self._msg_start,
                                                                          min(tl))
            self._msg_end = max(self._msg_end, max(tl))
            return
        if ch.last >= 0 and f0 > ch.last + 1:
            ch.gaps.append([ch.last + 1, f0 - ch.last - 1])
        if len(fl) > 1:
            d = np.diff(np.asarray(fl, dtype=np.int64))
            for j in np.flatnonzero(d > 1).tolist():
                ch.gaps.append([fl[j] + 1, int(d[j]) - 1])
        if ch.first < 0:
            ch.first = f0
        ch.last = fl[-1]
        ch.last_time = tl[-1]
        ch.count += len(fl)
        self._message_count += len(fl)
        lo, hi = min(tl), max(tl)
        self._msg_start = lo if self._msg_start is None else min(self._msg_start, lo)
        self._msg_end = max(self._msg_end, hi)

    # ------------------------------------------------------------------ chunks and output

    def _new_chunk(self) -> None:
        self._buf = bytearray()
        self._idx: dict[int, tuple[list[int], list[int], list[int]]] = {}

    def _finalize_chunk(self) -> None:
        if not self._idx:
            return
        data, idx = self._buf, self._idx
        self._new_chunk()
        number = self._chunk_no
        self._chunk_no += 1
        by_id = {c.id: c for c in self._channels.values()}
        for cid, (_, _, rng) in idx.items():
            by_id[cid].chunks.append([number, rng[0], rng[1], rng[2]])
        start = min(min(t) for t, _, _ in idx.values())
        end = max(max(t) for t, _, _ in idx.values())
        if self._pool is not None:
            fut: Future | None = self._pool.submit(_compress_job, self.compression, data,
                                                   self._level)
            self._queue.append(("chunk", fut, (number, data, idx, start, end)))
        else:
            self._queue.append(("chunk", None, (number, data, idx, start, end)))
        self._drain()

    def _emit_record(self, record: Any, on_write: Any = None) -> bytes:
        from mcap.data_stream import RecordBuilder

        rb = RecordBuilder()
        record.write(rb)
        raw = rb.end()
        self._queue.append(("raw", raw, on_write))
        self._drain()
        return raw

    def _drain(self, wait: bool = False) -> None:
        q = self._queue
        while q:
            kind, a, b = q[0]
            if kind == "chunk":
                if a is not None and not (wait or a.done() or len(q) > self._max_pending):
                    return
                q.popleft()
                self._write_chunk(a, b)
            else:
                q.popleft()
                offset = self._pos
                self._write(a)
                if b is not None:
                    b(offset, len(a))

    def _write_chunk(self, fut: Future | None, meta: tuple) -> None:
        from mcap.records import ChunkIndex

        number, data, idx, start, end = meta
        if fut is None:
            compressed, crc = _compress_job(self.compression, data, self._level)
        else:
            compressed, crc = fut.result()
        name = b"" if self.compression == "none" else self.compression.encode()
        length = 8 + 8 + 8 + 4 + 4 + len(name) + 8 + len(compressed)
        offset = self._pos
        self._write(_CHUNK_HEAD.pack(_OP_CHUNK, length, start, end, len(data), crc)
                    + struct.pack("<I", len(name)) + name + struct.pack("<Q", len(compressed)))
        self._write(compressed)
        index_start = self._pos
        offsets: dict[int, int] = {}
        for cid, (times, offs, _) in idx.items():
            pairs = np.empty((len(times), 2), dtype="<u8")
            pairs[:, 0] = times
            pairs[:, 1] = offs
            body = pairs.tobytes()
            offsets[cid] = self._pos
            self._write(_MSG_INDEX_HEAD.pack(_OP_MESSAGE_INDEX, 6 + len(body), cid, len(body))
                        + body)
        self._chunk_offsets[number] = offset
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=offset,
            chunk_length=9 + length, message_index_offsets=offsets,
            message_index_length=self._pos - index_start, compression=name.decode(),
            compressed_size=len(compressed), uncompressed_size=len(data)))

    def _write(self, data: bytes | bytearray | memoryview) -> None:
        self._out.write(data)
        self._crc = crc32(data, self._crc)
        self._pos += len(data)

    # ------------------------------------------------------------------ finish

    @property
    def frames_written(self) -> dict[str, int]:
        """Messages written so far per topic."""
        return {t: c.count for t, c in self._channels.items()}

    def finish(self) -> int:
        """Flush the last chunk, write the frame table, data end, summary and footer.

        Returns the number of bytes written. The stream is flushed, not closed.
        """
        if self._finished:
            return self._pos
        if self._aborted:
            raise ValueError("the writer was aborted")
        from mcap.data_stream import RecordBuilder
        from mcap.records import DataEnd, Footer, Statistics, SummaryOffset

        self._finalize_chunk()
        self._drain(wait=True)
        table = {}
        for t, c in self._channels.items():
            table[t] = json.dumps({
                "count": c.count, "first": c.first, "last": c.last, "gaps": c.gaps,
                "chunks": [[self._chunk_offsets[n], f0, f1, k] for n, f0, f1, k in c.chunks]},
                separators=(",", ":"))
        self.add_metadata(FRAMES_RECORD, table)
        self.add_metadata(CHECK_RECORD, {"crc32": " ".join(self._meta_crcs)})
        self._drain(wait=True)
        self._finished = True
        if self._pool is not None:
            self._pool.shutdown(wait=True)

        rb = RecordBuilder()
        DataEnd(data_section_crc=self._crc).write(rb)
        self._write(rb.end())
        summary_start = self._pos
        groups: list[tuple[int, list[Any]]] = [
            (OPCODES["schema"], self._schema_records),
            (OPCODES["channel"], self._channel_records),
            (OPCODES["statistics"], [Statistics(
                message_count=self._message_count, schema_count=len(self._schema_records),
                channel_count=len(self._channel_records),
                attachment_count=len(self._attachment_indexes),
                metadata_count=len(self._metadata_indexes),
                chunk_count=len(self._chunk_indexes),
                message_start_time=self._msg_start or 0, message_end_time=self._msg_end,
                channel_message_counts={c.id: c.count for c in self._channels.values()})]),
            (OPCODES["chunk_index"], self._chunk_indexes),
            (OPCODES["attachment_index"], self._attachment_indexes),
            (OPCODES["metadata_index"], self._metadata_indexes),
        ]
        rb = RecordBuilder()
        summary_offsets = []
        for opcode, records in groups:
            if not records:
                continue
            start = rb.count
            for r in records:
                r.write(rb)
            summary_offsets.append(SummaryOffset(group_opcode=opcode,
                                                 group_start=summary_start + start,
                                                 group_length=rb.count - start))
        summary_offset_start = summary_start + rb.count
        for so in summary_offsets:
            so.write(rb)
        summary = rb.end()
        footer_fields = struct.pack("<BQQQ", OPCODES["footer"], 20, summary_start,
                                    summary_offset_start)
        summary_crc = crc32(footer_fields, crc32(summary))
        rb = RecordBuilder()
        Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
               summary_crc=summary_crc).write(rb)
        self._write(summary)
        self._write(rb.end())
        self._write(MAGIC)
        self._out.flush()
        return self._pos

    def abort(self) -> None:
        """Stop without finishing (the output is left incomplete; callers delete it)."""
        self._aborted = True
        self._queue.clear()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type: object, *rest: object) -> None:
        if exc_type is None:
            self.finish()
        else:
            self.abort()


@contextlib.contextmanager
def write_log(path: str | os.PathLike[str], force: bool = False, *,
              compression: str = "zstd", chunk_size: int = DEFAULT_CHUNK_SIZE,
              level: int | None = None, threads: int = 1,
              write_behind: bool = True) -> Iterator[LogWriter]:
    """Open a :class:`LogWriter` on a temporary file beside ``path``; rename it onto ``path``
    only when the body finishes without error (a killed or failed run leaves any previous
    file intact).

    With ``write_behind`` the log is put on disk and dropped from the page cache every 32 MiB
    as it is written (:class:`~telemetry_tools.pagecache.WriteBehind`; the same bytes).

    Raises TTError if ``path`` exists and ``force`` is false.
    """
    from telemetry_tools.fileio import atomic_output

    with atomic_output(path, force, write_behind=write_behind) as fh:
        writer = LogWriter(fh, compression, chunk_size, level=level, threads=threads)
        try:
            yield writer
        except BaseException:
            writer.abort()
            raise
        writer.finish()
