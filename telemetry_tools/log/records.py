"""MCAP record parsing: chunks, records, message layouts and vectorised row copies."""

from __future__ import annotations

import io
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

# ISA-L's CRC32 (carry-less multiply folding), ~25x zlib 1.2.13's: reads CRC every chunk
from isal.isal_zlib import crc32

from telemetry_tools.log import schemas as sch

_FOOTER_LEN = 9 + 20


# The one table of MCAP opcodes (the writer, the reader and recovery all use it; a test checks
# it against the mcap package's Opcode enum). A plain dict: mcap is not imported at import time.
OPCODES = {"header": 0x01, "footer": 0x02, "schema": 0x03, "channel": 0x04, "message": 0x05,
           "chunk": 0x06, "message_index": 0x07, "chunk_index": 0x08, "attachment": 0x09,
           "attachment_index": 0x0A, "statistics": 0x0B, "metadata": 0x0C,
           "metadata_index": 0x0D, "summary_offset": 0x0E, "data_end": 0x0F}
OPCODE_NAMES = {v: k for k, v in OPCODES.items()}


_MSG_FIXED = 9 + 22  # record header + channel, sequence, log_time, publish_time


@dataclass
class RawChunk:
    """A chunk record parsed from the file (compressed records not yet expanded)."""

    offset: int
    length: int  # whole record, opcode and length included
    start_time: int
    end_time: int
    uncompressed_size: int
    crc: int
    compression: str
    data: bytes | memoryview


def parse_chunk(buf: bytes | memoryview, pos: int, limit: int | None = None) -> RawChunk:
    """Parse the chunk record at ``buf[pos]``; ValueError if it is not a consistent chunk."""
    limit = len(buf) if limit is None else limit
    if pos + 9 + 36 > limit or buf[pos] != OPCODES["chunk"]:
        raise ValueError("no chunk record here")
    (length,) = struct.unpack_from("<Q", buf, pos + 1)
    end = pos + 9 + length
    if end > limit:
        raise ValueError(f"chunk record runs past byte {limit}")
    start_t, end_t, usize, crc, clen = struct.unpack_from("<QQQII", buf, pos + 9)
    if clen > 16:
        raise ValueError("implausible compression name")
    p = pos + 9 + 32
    comp = bytes(buf[p:p + clen]).decode("ascii", "replace")
    (rlen,) = struct.unpack_from("<Q", buf, p + clen)
    p += clen + 8
    if p + rlen != end:
        raise ValueError("chunk lengths are inconsistent")
    if comp not in ("", "zstd", "lz4"):
        raise ValueError(f"unknown chunk compression {comp!r}")
    return RawChunk(pos, 9 + length, start_t, end_t, usize, crc, comp, buf[p:end])


_ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"


_LZ4_MAGIC = b"\x04\x22\x4d\x18"


def embedded_checksum(chunk: RawChunk) -> bool:
    """Whether the compressed frame carries its own content checksum (zstd / lz4 frame flag),
    which the decompressor checks: then the chunk CRC adds nothing but time."""
    head = bytes(chunk.data[:5])
    if len(head) < 5:
        return False
    if chunk.compression == "zstd":
        return head[:4] == _ZSTD_MAGIC and bool(head[4] & 0x04)
    if chunk.compression == "lz4":
        return head[:4] == _LZ4_MAGIC and bool(head[4] & 0x04)
    return False


def chunk_checked(chunk: RawChunk) -> bool:
    """Whether anything checks the chunk's bytes (its CRC, or the compressor's checksum)."""
    return bool(chunk.crc) or embedded_checksum(chunk)


def expand_chunk(chunk: RawChunk, validate_crc: bool = False, _skip_crc: bool = False
                 ) -> bytes | memoryview:
    """Decompressed records of a chunk, verified; ValueError naming the problem if they cannot be
    had or fail their check.

    The chunk CRC is always checked, except when the compressed frame carries a checksum of its
    own that the decompressor has just checked (``validate_crc=True`` checks it then too).
    Uncompressed chunks come back as a view of ``chunk.data`` (no copy).
    """
    if chunk.compression == "zstd":
        import zstandard

        try:
            data = zstandard.ZstdDecompressor().decompress(
                chunk.data, max_output_size=chunk.uncompressed_size)
        except zstandard.ZstdError as exc:
            raise ValueError(f"cannot be decompressed (zstd: {exc})") from None
    elif chunk.compression == "lz4":
        import lz4.frame

        try:
            data = lz4.frame.decompress(chunk.data)
        except RuntimeError as exc:
            raise ValueError(f"cannot be decompressed (lz4: {exc})") from None
    else:
        data = memoryview(chunk.data)
    if len(data) != chunk.uncompressed_size:
        raise ValueError(f"decompresses to {len(data)} bytes instead of {chunk.uncompressed_size}")
    if chunk.crc and not _skip_crc and (validate_crc or not embedded_checksum(chunk)) \
            and crc32(data) != chunk.crc:
        raise ValueError("fails its CRC check")
    return data


def walk_records(data: bytes | memoryview) -> Iterator[tuple[int, int, int]]:
    """(opcode, start of body, end of body) of consecutive records; ValueError on overrun."""
    pos, n = 0, len(data)
    unpack = struct.Struct("<BQ").unpack_from
    while pos < n:
        if pos + 9 > n:
            raise ValueError(f"record header cut at byte {pos}")
        op, length = unpack(data, pos)
        end = pos + 9 + length
        if end > n:
            raise ValueError(f"record at byte {pos} runs past the end")
        yield op, pos + 9, end
        pos = end


def read_record(op: int, body: bytes | memoryview) -> Any:
    """Parse one record body with ``mcap.records``."""
    from mcap import records as r
    from mcap.data_stream import ReadDataStream

    cls = {OPCODES["schema"]: r.Schema, OPCODES["channel"]: r.Channel, OPCODES["chunk_index"]: r.ChunkIndex,
           OPCODES["attachment_index"]: r.AttachmentIndex, OPCODES["statistics"]: r.Statistics,
           OPCODES["metadata"]: r.Metadata, OPCODES["metadata_index"]: r.MetadataIndex,
           OPCODES["attachment"]: r.Attachment, OPCODES["header"]: r.Header,
           OPCODES["data_end"]: r.DataEnd, OPCODES["summary_offset"]: r.SummaryOffset}.get(op)
    if cls is None:
        return None
    stream = ReadDataStream(io.BytesIO(bytes(body)))
    try:
        rec = cls.read(stream)
    except ValueError:
        raise
    except Exception as exc:  # mcap's EndOfFile and friends: the body is too short
        raise ValueError(f"{cls.__name__} record cut short ({type(exc).__name__})") from None
    if stream.count != len(body):
        raise ValueError(f"{cls.__name__} record has {len(body) - stream.count} stray bytes")
    return rec


def metadata_crc_mismatch(check: dict[str, str], crcs: list[str]) -> int | None:
    """Index of the first metadata record whose CRC32 (hex) differs from the writer's list in
    the ``telemetry_tools.check`` record, ``len(crcs)`` when the lists differ in length (or
    the check record is damaged), None when all match."""
    want = check.get("crc32", "").split()
    for i, (a, b) in enumerate(zip(want, crcs, strict=False)):
        if a != b:
            return i
    return None if len(want) == len(crcs) else len(crcs)


def attachment_crc_ok(body: bytes | memoryview) -> bool:
    """Whether an attachment record body matches its own CRC (0 = not computed)."""
    (crc,) = struct.unpack_from("<I", body, len(body) - 4)
    return crc == 0 or crc32(body[:-4]) == crc


def _gather(arr: np.ndarray, off: np.ndarray, n: int, dtype: str) -> np.ndarray:
    return arr[off[:, None] + np.arange(n)].view(dtype).ravel()


def message_layout(data: bytes, offsets: np.ndarray, cid: int, codec: sch.Codec | None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Check messages of channel ``cid`` at ``offsets`` in decompressed ``data``, vectorised.

    Returns (sequence, log_time, start of the float32 data or None when the payloads are not laid
    out by our codec). ValueError when the records are not messages of that channel.
    """
    arr = np.frombuffer(data, np.uint8)
    off = offsets.astype(np.int64)
    if off.size == 0:
        return np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0, np.int64)
    if off.min() < 0 or off.max() + _MSG_FIXED > arr.size:
        raise ValueError("message index points outside the chunk")
    if (arr[off] != OPCODES["message"]).any():
        raise ValueError("message index does not point at message records")
    lens = _gather(arr, off + 1, 8, "<u8").astype(np.int64)
    if (_gather(arr, off + 9, 2, "<u2") != cid).any():
        raise ValueError("message index points at another channel's messages")
    end = off + 9 + lens
    if (lens < 22).any() or (end > arr.size).any():
        raise ValueError("message record length out of range")
    seq = _gather(arr, off + 11, 4, "<u4").astype(np.int64)
    logt = _gather(arr, off + 15, 8, "<u8").astype(np.int64)
    if codec is None:
        return seq, logt, None
    p = len(codec.data_prefix)
    dstart = end - codec.nbytes
    if (dstart - p < off + _MSG_FIXED).any():
        return seq, logt, None
    pre = arr[(dstart - p)[:, None] + np.arange(p)]
    if (pre != np.frombuffer(codec.data_prefix, np.uint8)).any():
        return seq, logt, None
    fpos = dstart - p - 8 if codec.schema == sch.IMAGE_SCHEMA else off + _MSG_FIXED + 1
    if (_gather(arr, fpos, 8, "<u8").astype(np.int64) != seq).any():
        return seq, logt, None
    return seq, logt, dstart


def copy_rows(data: bytes, dstart: np.ndarray, nbytes: int, out: np.ndarray) -> None:
    """Copy ``len(dstart)`` rows of ``nbytes`` from ``data`` into ``out`` (uint8 (k, nbytes)),
    one strided copy per run of equally spaced messages (record sizes change only when a
    timestamp varint grows, so a chunk holds a handful of runs)."""
    arr = np.frombuffer(data, np.uint8)
    k = dstart.size
    if k == 0:
        return
    if k > 1:
        step = np.diff(dstart)
        if (step < nbytes).any():
            raise ValueError("message data overlap")
        # step[p:q] constant => rows p..q-1 are equally spaced; the last row is copied alone
        bounds = [0, *(np.flatnonzero(np.diff(step)) + 1).tolist(), k - 1]
        for p, q in zip(bounds[:-1], bounds[1:], strict=False):
            view = np.lib.stride_tricks.as_strided(arr[dstart[p]:], shape=(q - p, nbytes),
                                                   strides=(int(step[p]), 1), writeable=False)
            out[p:q] = view
    last = int(dstart[-1])
    out[k - 1] = arr[last:last + nbytes]


def _slow_rows(data: bytes, offsets: np.ndarray, codec: sch.Codec) -> tuple[np.ndarray, list[int]]:
    """Data rows and payload frame counters by parsing each message (logs from other writers)."""
    data_field = 6 if codec.schema == sch.IMAGE_SCHEMA else 4
    out = np.empty((offsets.size, codec.length), "<f4")
    frames = []
    for i, o in enumerate(offsets.tolist()):
        (length,) = struct.unpack_from("<Q", data, o + 1)
        fields = sch.parse_fields(memoryview(data)[o + _MSG_FIXED:o + 9 + length])
        raw = fields.get(data_field, b"")
        if len(raw) != codec.nbytes:
            raise ValueError(f"message holds {len(raw)} data bytes instead of {codec.nbytes}")
        out[i] = np.frombuffer(raw, "<f4")
        frames.append(int(fields.get(codec.frame_field, -1)))
    return out, frames
