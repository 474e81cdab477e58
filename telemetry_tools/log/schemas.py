"""Message schemas of the log: the ``.proto`` text in ``schemas/`` and the bytes it describes.

The ``.proto`` files shipped as ``telemetry_tools.schemas`` are the source of truth. Beside them,
``schemas/descriptors.txtpb`` holds protoc's ``FileDescriptorSet`` of those files (text format, so
a schema change shows in a diff); ``tests/test_schemas.py`` recompiles the ``.proto`` text with
protoc and fails if the two differ (``python tests/test_schemas.py --write`` regenerates it). At
run time protobuf's own ``DescriptorPool`` loads that set (checking that every type resolves) and
picks the files an MCAP schema record of one message carries; nothing parses ``.proto`` text.

Messages are encoded by hand: a numpy row becomes a protobuf message by concatenating a few
constant bytes, because filling protobuf objects costs ~25x more.

Wire layout written by :class:`ImageCodec` / :class:`VectorCodec` (any protobuf decoder reads it;
the field order is ours, protobuf allows any order)::

    foxglove.RawImage   timestamp(1) width(2) height(3) encoding(4) step(5) frame(100) data(6)
    tt.FrameVector      frame(1) timestamp(2) length(3) data(4, packed float32)

The pixel / value bytes always come last, so a reader finds them at ``end - 4*m`` without parsing.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from functools import cache, lru_cache
from importlib import resources
from typing import Any

import numpy as np

IMAGE_SCHEMA = "foxglove.RawImage"
VECTOR_SCHEMA = "tt.FrameVector"
IMAGE_ENCODING = "32FC1"
DESCRIPTOR_SET = "descriptors.txtpb"


class SchemaError(ValueError):
    """A message without a shipped schema, or a ``schemas/`` folder that is inconsistent (a bug)."""


# ---------------------------------------------------------------------------------------------
# The shipped schemas
# ---------------------------------------------------------------------------------------------

def _schema_dir():
    return resources.files("telemetry_tools.schemas")


@lru_cache(maxsize=1)
def manifest() -> dict[str, Any]:
    """The schema manifest (``schemas/manifest.json``): version, files, message -> file."""
    return json.loads(_schema_dir().joinpath("manifest.json").read_text(encoding="utf-8"))


def schema_version() -> str:
    """Version of the message schemas, recorded in every log's metadata."""
    return str(manifest()["schema_version"])


@lru_cache(maxsize=1)
def _descriptors():
    """The shipped ``FileDescriptorSet`` in a fresh ``DescriptorPool``, and its files by name."""
    from google.protobuf import descriptor_pb2, descriptor_pool, text_format

    fds = descriptor_pb2.FileDescriptorSet()
    pool = descriptor_pool.DescriptorPool()
    try:
        text_format.Parse(_schema_dir().joinpath(DESCRIPTOR_SET).read_text(encoding="utf-8"), fds)
        for fd in fds.file:  # dependencies first; the pool rejects unresolved types and cycles
            pool.Add(fd)
    except Exception as exc:  # protobuf raises ParseError, TypeError or KeyError here
        raise SchemaError(f"schemas/{DESCRIPTOR_SET} is unusable ({exc}); regenerate it with "
                          "'python tests/test_schemas.py --write'") from None
    return pool, {fd.name: fd for fd in fds.file}


@cache
def file_descriptor_set(message: str) -> bytes:
    """Serialized ``FileDescriptorSet`` for ``message`` (e.g. ``"foxglove.RawImage"``).

    Holds the message's file and every file it imports, dependencies first, as MCAP's
    ``protobuf`` schema encoding requires.
    """
    from google.protobuf import descriptor_pb2

    messages = manifest()["messages"]
    if message not in messages:
        raise SchemaError(f"no schema for message {message!r} in schemas/manifest.json")
    pool, files = _descriptors()
    try:
        desc = pool.FindMessageTypeByName(message)
    except KeyError:
        desc = None
    if desc is None or desc.file.name != messages[message]:
        raise SchemaError(f"{messages[message]} does not define {message} in "
                          f"schemas/{DESCRIPTOR_SET}")
    order: list[str] = []

    def visit(f) -> None:
        if f.name not in order:
            for dep in f.dependencies:
                visit(dep)
            order.append(f.name)

    visit(desc.file)
    return descriptor_pb2.FileDescriptorSet(file=[files[n] for n in order]).SerializeToString()


# ---------------------------------------------------------------------------------------------
# Hand encoding
# ---------------------------------------------------------------------------------------------

def varint(value: int) -> bytes:
    """Protobuf base-128 varint of a non-negative integer."""
    if value < 0:
        raise ValueError("varint of a negative number")
    out = bytearray()
    while value > 0x7F:
        out.append((value & 0x7F) | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _tag(field: int, wire: int) -> bytes:
    return varint((field << 3) | wire)


_VARINT, _I64, _LEN, _I32 = 0, 1, 2, 5
_U64 = struct.Struct("<Q").pack


class _Timestamps:
    """Encodes ``google.protobuf.Timestamp`` fields, caching the varints (they repeat a lot)."""

    def __init__(self, field: int) -> None:
        self.tag = _tag(field, _LEN)
        self.sec: dict[int, bytes] = {}
        self.nsec: dict[int, bytes] = {}

    def __call__(self, time_ns: int) -> bytes:
        sec, nsec = divmod(time_ns, 1_000_000_000)
        s = self.sec.get(sec)
        if s is None:
            if len(self.sec) > 100_000:
                self.sec.clear()
            s = self.sec[sec] = b"\x08" + varint(sec) if sec else b""  # proto3 omits zeros
        n = self.nsec.get(nsec)
        if n is None:
            if len(self.nsec) > 100_000:
                self.nsec.clear()
            n = self.nsec[nsec] = b"\x10" + varint(nsec) if nsec else b""
        return self.tag + _LEN_BYTES[len(s) + len(n)] + s + n


_LEN_BYTES = [bytes([i]) for i in range(128)]

# ---- the same bytes for a block of messages at once (numpy); the writer's fast path

Fields = list[tuple[np.ndarray, np.ndarray | int]]
"""Byte fields of ``k`` messages: ``(bytes (k, w) uint8, lengths (k,) or one int)``; row ``i``
of a field holds its bytes left-aligned, the rest of the row is ignored."""


def varints(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`varint` of each value: ``(bytes (k, 10) uint8, lengths (k,))``."""
    v = np.asarray(values, dtype=np.uint64)
    j = np.arange(10, dtype=np.uint64)
    groups = (v[:, None] >> (np.uint64(7) * j)) & np.uint64(0x7F)
    # length: 1 + the number of 7-bit groups above the lowest that are needed
    n = np.ones(v.shape, np.int64)
    for b in range(1, 10):
        n += v >= (np.uint64(1) << np.uint64(7 * b))
    more = j[None, :].astype(np.int64) < (n[:, None] - 1)
    return (groups | (more.astype(np.uint64) << np.uint64(7))).astype(np.uint8), n


def const_field(data: bytes, k: int) -> tuple[np.ndarray, int]:
    """The same bytes in each of ``k`` messages."""
    return np.broadcast_to(np.frombuffer(data, np.uint8), (k, len(data))), len(data)


def u64_field(values: np.ndarray) -> tuple[np.ndarray, int]:
    """Little-endian uint64 of each value."""
    return np.ascontiguousarray(values, dtype="<u8").view(np.uint8).reshape(-1, 8), 8


def concat_fields(fields: Fields, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Fields one after the other in each message: ``(bytes (k, W) uint8, lengths (k,))``.

    Each field is copied whole (all ``w`` columns) at its row offsets; the columns past a row's
    own length are overwritten by the fields after it, or lie past the row's total length.
    """
    lens = [np.broadcast_to(np.asarray(ln, np.int64), (k,)) for _, ln in fields]
    total = np.sum(lens, axis=0) if lens else np.zeros(k, np.int64)
    if k == 0:
        return np.zeros((0, 0), np.uint8), total
    out = np.zeros((k, int(total.max()) + max(m.shape[1] for m, _ in fields)), np.uint8)
    pos = np.zeros(k, np.int64)
    rows = np.arange(k)[:, None]
    for (mat, _), n in zip(fields, lens, strict=True):
        w = mat.shape[1]
        p0 = int(pos[0])
        if (pos == p0).all():
            out[:, p0:p0 + w] = mat  # same offset in every row: one slice
        else:
            out[rows, pos[:, None] + np.arange(w)] = mat
        pos = pos + n
    return out[:, :int(total.max())], total


def timestamp_fields(field_no: int, times_ns: np.ndarray) -> Fields:
    """``google.protobuf.Timestamp`` field ``field_no`` of each time (as :class:`_Timestamps`:
    proto3 omits a zero ``seconds`` or ``nanos``)."""
    t = np.asarray(times_ns, dtype=np.int64)
    k = t.shape[0]
    sec, nsec = np.divmod(t, 1_000_000_000)
    sb, sn = varints(sec)
    nb, nn = varints(nsec)
    slen = np.where(sec != 0, 1 + sn, 0)
    nlen = np.where(nsec != 0, 1 + nn, 0)
    s = np.concatenate([np.full((k, 1), 0x08, np.uint8), sb], axis=1)
    n = np.concatenate([np.full((k, 1), 0x10, np.uint8), nb], axis=1)
    return [const_field(_tag(field_no, _LEN), k), ((slen + nlen).astype(np.uint8)[:, None], 1),
            (s, slen), (n, nlen)]


@dataclass(frozen=True)
class Codec:
    """How one channel's messages look on the wire.

    ``data_prefix`` is the tag and length that precede the float32 payload at the end of every
    message; a reader checks those bytes instead of parsing the message.
    """

    schema: str
    length: int  # float32 values per message
    shape: tuple[int, ...]
    data_prefix: bytes
    frame_field: int

    @property
    def nbytes(self) -> int:
        return 4 * self.length

    def header(self, frame: int, time_ns: int) -> bytes:  # pragma: no cover - overridden
        raise NotImplementedError

    def encode(self, frame: int, time_ns: int, row: bytes) -> bytes:
        """One complete message (header + data prefix + the row's bytes)."""
        return self.header(frame, time_ns) + self.data_prefix + row


class ImageCodec(Codec):
    """``foxglove.RawImage`` 32FC1 with the frame counter in field 100."""

    def __init__(self, height: int, width: int) -> None:
        n = int(height) * int(width)
        super().__init__(IMAGE_SCHEMA, n, (int(height), int(width)),
                         _tag(6, _LEN) + varint(4 * n), 100)
        const = (_tag(2, _I32) + struct.pack("<I", width) + _tag(3, _I32)
                 + struct.pack("<I", height) + _tag(4, _LEN) + bytes([len(IMAGE_ENCODING)])
                 + IMAGE_ENCODING.encode() + _tag(5, _I32) + struct.pack("<I", 4 * width)
                 + _tag(100, _I64))
        object.__setattr__(self, "_const", const)
        object.__setattr__(self, "_ts", _Timestamps(1))

    def header(self, frame: int, time_ns: int) -> bytes:
        return self._ts(time_ns) + self._const + _U64(frame)

    def header_fields(self, frames: np.ndarray, times_ns: np.ndarray) -> Fields:
        """:meth:`header` of a block of messages, as byte fields (see :func:`concat_fields`)."""
        k = len(frames)
        return [*timestamp_fields(1, times_ns), const_field(self._const, k), u64_field(frames)]


class VectorCodec(Codec):
    """``tt.FrameVector``: frame counter, timestamp, length, packed float32 values."""

    def __init__(self, length: int) -> None:
        n = int(length)
        super().__init__(VECTOR_SCHEMA, n, (n,), _tag(4, _LEN) + varint(4 * n), 1)
        object.__setattr__(self, "_len", _tag(3, _I32) + struct.pack("<I", n))
        object.__setattr__(self, "_ts", _Timestamps(2))

    def header(self, frame: int, time_ns: int) -> bytes:
        return b"\x09" + _U64(frame) + self._ts(time_ns) + self._len

    def header_fields(self, frames: np.ndarray, times_ns: np.ndarray) -> Fields:
        """:meth:`header` of a block of messages, as byte fields (see :func:`concat_fields`)."""
        k = len(frames)
        return [const_field(b"\x09", k), u64_field(frames), *timestamp_fields(2, times_ns),
                const_field(self._len, k)]


def codec_for(schema: str, shape: tuple[int, ...]) -> Codec:
    """The codec of a channel from its schema name and shape."""
    if schema == IMAGE_SCHEMA:
        return ImageCodec(*shape)
    if schema == VECTOR_SCHEMA:
        return VectorCodec(*shape)
    raise SchemaError(f"unknown message schema {schema!r}")


# ---------------------------------------------------------------------------------------------
# A minimal wire-format reader (slow path for messages not laid out by our codecs)
# ---------------------------------------------------------------------------------------------

def _read_varint(buf: bytes | memoryview, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= len(buf) or shift > 63:
            raise ValueError("truncated or overlong varint")
        b = buf[pos]
        pos += 1
        value |= (b & 0x7F) << shift
        if not b & 0x80:
            return value, pos
        shift += 7


def parse_fields(buf: bytes | memoryview) -> dict[int, Any]:
    """Top-level fields of a protobuf message: number -> int (varint / fixed) or bytes (LEN).

    Fixed-width fields come back as unsigned integers; the last occurrence wins.
    """
    out: dict[int, Any] = {}
    pos = 0
    n = len(buf)
    while pos < n:
        key, pos = _read_varint(buf, pos)
        field, wire = key >> 3, key & 7
        if wire == _VARINT:
            out[field], pos = _read_varint(buf, pos)
        elif wire == _I64:
            out[field] = int.from_bytes(buf[pos:pos + 8], "little")
            pos += 8
        elif wire == _I32:
            out[field] = int.from_bytes(buf[pos:pos + 4], "little")
            pos += 4
        elif wire == _LEN:
            size, pos = _read_varint(buf, pos)
            out[field] = bytes(buf[pos:pos + size])
            pos += size
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        if pos > n:
            raise ValueError("protobuf field runs past the end of the message")
    return out
