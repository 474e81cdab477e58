"""Message schemas of the log: the ``.proto`` text in ``schemas/`` and the bytes it describes.

The ``.proto`` files shipped as ``telemetry_tools.schemas`` are the source of truth. This module
parses them (a small parser for the proto3 subset they use) into the ``FileDescriptorSet`` that an
MCAP schema record carries, and encodes messages by hand: a numpy row becomes a protobuf message
by concatenating a few constant bytes, because filling protobuf objects costs ~25x more.

Wire layout written by :class:`ImageCodec` / :class:`VectorCodec` (any protobuf decoder reads it;
the field order is ours, protobuf allows any order)::

    foxglove.RawImage   timestamp(1) width(2) height(3) encoding(4) step(5) frame(100) data(6)
    tt.FrameVector      frame(1) timestamp(2) length(3) data(4, packed float32)

The pixel / value bytes always come last, so a reader finds them at ``end - 4*m`` without parsing.
"""

from __future__ import annotations

import json
import re
import struct
from dataclasses import dataclass
from functools import cache, lru_cache
from importlib import resources
from typing import Any

IMAGE_SCHEMA = "foxglove.RawImage"
VECTOR_SCHEMA = "tt.FrameVector"
IMAGE_ENCODING = "32FC1"

_SCALARS = {
    # name: FieldDescriptorProto.Type value
    "double": 1, "float": 2, "int64": 3, "uint64": 4, "int32": 5, "fixed64": 6, "fixed32": 7,
    "bool": 8, "string": 9, "bytes": 12, "uint32": 13, "sfixed32": 15, "sfixed64": 16,
    "sint32": 17, "sint64": 18,
}
_TYPE_MESSAGE, _TYPE_ENUM = 11, 14
_LABEL_OPTIONAL, _LABEL_REPEATED = 1, 3


class SchemaError(ValueError):
    """A ``.proto`` file outside the subset this parser understands (a bug in ``schemas/``)."""


# ---------------------------------------------------------------------------------------------
# Loading the shipped text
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


def proto_text(proto_name: str) -> str:
    """The ``.proto`` text of an import path such as ``"foxglove/RawImage.proto"``."""
    files = manifest()["files"]
    if proto_name not in files:
        raise SchemaError(f"no schema file for import {proto_name!r} in schemas/manifest.json")
    return _schema_dir().joinpath(files[proto_name]).read_text(encoding="utf-8")


# ---------------------------------------------------------------------------------------------
# A parser for the proto3 subset used in schemas/
# ---------------------------------------------------------------------------------------------

_TOKEN = re.compile(r'\s*(?:(//[^\n]*)|(/\*.*?\*/)|("(?:[^"\\]|\\.)*")|([A-Za-z_.][\w.]*)'
                    r'|(-?\d+)|([{}=;\[\]<>,()]))', re.S)


def _tokens(text: str) -> list[str]:
    out: list[str] = []
    pos = 0
    text = text.rstrip()
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if m is None or m.end() == pos:
            raise SchemaError(f"cannot parse .proto text near {text[pos:pos + 30]!r}")
        pos = m.end()
        if m.group(1) or m.group(2):
            continue
        out.append(next(g for g in m.groups()[2:] if g is not None))
    return out


class _Parser:
    def __init__(self, text: str) -> None:
        self.toks = _tokens(text)
        self.i = 0

    def peek(self) -> str | None:
        return self.toks[self.i] if self.i < len(self.toks) else None

    def next(self) -> str:
        if self.i >= len(self.toks):
            raise SchemaError("unexpected end of .proto text")
        tok = self.toks[self.i]
        self.i += 1
        return tok

    def expect(self, tok: str) -> None:
        got = self.next()
        if got != tok:
            raise SchemaError(f"expected {tok!r} in .proto text, found {got!r}")

    def skip_statement(self) -> None:
        while self.next() != ";":
            pass


def parse_proto(text: str, name: str):
    """Parse proto3 text into an (unresolved) ``FileDescriptorProto`` called ``name``.

    Supports ``syntax``, ``package``, ``import``, ``option`` (ignored), messages (nested too) with
    scalar, message and enum fields, ``repeated`` and ``reserved``, and enums. Type names are left
    as written; :func:`file_descriptor_set` resolves them.
    """
    from google.protobuf import descriptor_pb2

    p = _Parser(text)
    fd = descriptor_pb2.FileDescriptorProto(name=name)
    while (tok := p.peek()) is not None:
        p.next()
        if tok == "syntax":
            p.expect("=")
            syntax = p.next().strip('"')
            if syntax != "proto3":
                raise SchemaError(f"{name}: only proto3 schemas are supported, found {syntax}")
            fd.syntax = "proto3"
            p.expect(";")
        elif tok == "package":
            fd.package = p.next()
            p.expect(";")
        elif tok == "import":
            path = p.next()
            if path in ("public", "weak"):
                path = p.next()
            fd.dependency.append(path.strip('"'))
            p.expect(";")
        elif tok == "option":
            p.skip_statement()
        elif tok == "message":
            _parse_message(p, fd.message_type.add())
        elif tok == "enum":
            _parse_enum(p, fd.enum_type.add())
        elif tok == ";":
            continue
        else:
            raise SchemaError(f"{name}: unsupported top-level statement {tok!r}")
    if fd.syntax != "proto3":
        raise SchemaError(f"{name}: missing 'syntax = \"proto3\";'")
    return fd


def _parse_enum(p: _Parser, enum) -> None:
    enum.name = p.next()
    p.expect("{")
    while (tok := p.next()) != "}":
        if tok in ("option", "reserved"):
            p.skip_statement()
            continue
        value = enum.value.add(name=tok)
        p.expect("=")
        value.number = int(p.next())
        if p.peek() == "[":
            while p.next() != "]":
                pass
        p.expect(";")


def _parse_message(p: _Parser, msg) -> None:
    msg.name = p.next()
    p.expect("{")
    while (tok := p.next()) != "}":
        if tok == "message":
            _parse_message(p, msg.nested_type.add())
        elif tok == "enum":
            _parse_enum(p, msg.enum_type.add())
        elif tok in ("option", "reserved"):
            p.skip_statement()
        elif tok in ("oneof", "map", "extensions", "extend", "optional", "group", "required"):
            raise SchemaError(f"message {msg.name}: {tok!r} is outside the supported subset")
        elif tok == ";":
            continue
        else:
            field = msg.field.add()
            field.label = _LABEL_OPTIONAL
            if tok == "repeated":
                field.label = _LABEL_REPEATED
                tok = p.next()
            if tok in _SCALARS:
                field.type = _SCALARS[tok]
            else:
                field.type_name = tok  # resolved later
            field.name = p.next()
            p.expect("=")
            field.number = int(p.next())
            field.json_name = _json_name(field.name)
            if p.peek() == "[":
                while p.next() != "]":
                    pass
            p.expect(";")


def _json_name(name: str) -> str:
    head, *rest = name.split("_")
    return head + "".join(w[:1].upper() + w[1:] for w in rest)


def _collect_types(prefix: str, messages, enums, out: dict[str, int]) -> None:
    for e in enums:
        out[f"{prefix}.{e.name}"] = _TYPE_ENUM
    for m in messages:
        full = f"{prefix}.{m.name}"
        out[full] = _TYPE_MESSAGE
        _collect_types(full, m.nested_type, m.enum_type, out)


def _resolve(fd, known: dict[str, int]) -> None:
    """Turn the type names written in ``fd`` into fully qualified ones (protobuf scoping rules)."""
    pkg = f".{fd.package}" if fd.package else ""

    def walk(messages, scope: str) -> None:
        for m in messages:
            inner = f"{scope}.{m.name}"
            for f in m.field:
                if not f.type_name or f.type_name.startswith("."):
                    if f.type_name and f.type_name not in known:
                        raise SchemaError(f"unknown type {f.type_name} in {fd.name}")
                    if f.type_name:
                        f.type = known[f.type_name]
                    continue
                # innermost scope first, then outwards
                parts = inner.split(".")
                for k in range(len(parts), 0, -1):
                    cand = ".".join(parts[:k]) + "." + f.type_name
                    if cand in known:
                        f.type_name, f.type = cand, known[cand]
                        break
                else:
                    cand = "." + f.type_name
                    if cand not in known:
                        raise SchemaError(f"unknown type {f.type_name!r} in {fd.name} "
                                          f"(field {m.name}.{f.name})")
                    f.type_name, f.type = cand, known[cand]
            walk(m.nested_type, inner)

    walk(fd.message_type, pkg)


@cache
def _file_descriptor(proto_name: str):
    return parse_proto(proto_text(proto_name), proto_name)


def file_descriptor_set(message: str) -> bytes:
    """Serialized ``FileDescriptorSet`` for ``message`` (e.g. ``"foxglove.RawImage"``).

    Holds the message's file and every file it imports, dependencies first, as MCAP's
    ``protobuf`` schema encoding requires.
    """
    from google.protobuf import descriptor_pb2

    messages = manifest()["messages"]
    if message not in messages:
        raise SchemaError(f"no schema for message {message!r} in schemas/manifest.json")
    order: list[str] = []

    def visit(name: str, stack: tuple[str, ...] = ()) -> None:
        if name in order:
            return
        if name in stack:
            raise SchemaError(f"import cycle through {name}")
        for dep in _file_descriptor(name).dependency:
            visit(dep, (*stack, name))
        order.append(name)

    visit(messages[message])
    fds = descriptor_pb2.FileDescriptorSet()
    known: dict[str, int] = {}
    for name in order:
        fd = descriptor_pb2.FileDescriptorProto()
        fd.CopyFrom(_file_descriptor(name))
        pkg = f".{fd.package}" if fd.package else ""
        _collect_types(pkg, fd.message_type, fd.enum_type, known)
        _resolve(fd, known)
        fds.file.append(fd)
    top = fds.file[-1]
    short = message.rsplit(".", 1)[-1]
    if top.package + "." + short != message or short not in [m.name for m in top.message_type]:
        raise SchemaError(f"{messages[message]} does not define {message}")
    return fds.SerializeToString()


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


class VectorCodec(Codec):
    """``tt.FrameVector``: frame counter, timestamp, length, packed float32 values."""

    def __init__(self, length: int) -> None:
        n = int(length)
        super().__init__(VECTOR_SCHEMA, n, (n,), _tag(4, _LEN) + varint(4 * n), 1)
        object.__setattr__(self, "_len", _tag(3, _I32) + struct.pack("<I", n))
        object.__setattr__(self, "_ts", _Timestamps(2))

    def header(self, frame: int, time_ns: int) -> bytes:
        return b"\x09" + _U64(frame) + self._ts(time_ns) + self._len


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
