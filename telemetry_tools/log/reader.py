"""Read frame telemetry back from an MCAP log: numpy blocks, exact frame-range seeks, CRC checks.

Reading never builds per-message Python objects. For each chunk the reader decompresses the
records once, takes the message offsets of one channel from the chunk's message index, checks the
layout of all of them at once (opcode, channel, length, the bytes that precede the float32 data)
and copies the data rows into a preallocated array with a few strided copies. A frame range is
found through the chunk index and the per-chunk frame ranges the writer stores
(``telemetry_tools.frames``); logs without that record are scanned chunk by chunk.

Everything read is verified (never a silent wrong number from a flipped bit): each chunk touched
against its CRC (or, for zstd / lz4 frames carrying their own checksum, by the decompressor),
the metadata records against the CRC the writer stores with them, each chunk's frames against
the frame table, and frame data for NaN / inf. Damage is reported as
:class:`~telemetry_tools.log.errors.DamagedLog` naming what is broken (truncated file, summary
CRC, a chunk that does not decompress or fails its CRC, ...), in one line that says how to
recover the rest.

Chunks and attachments are read with :class:`~telemetry_tools.pagecache.DropBehindReads`: a log in
the page cache stays there; one that is not (the writer drops what it writes) is not pulled into
it, what was read from the disk being dropped behind the reader.

Why not ``mcap.reader.make_reader(f).iter_messages``: ``benchmarks/bench_log.py`` reads the same
log into the same float32 array both ways (CPU s, best of 5; mcap 1.6.0, a shared 2-core machine
under load, so figures are indicative; "x" = mcap's time over ours)::

    log                          LogReader.read   mcap iter_messages   + validate_crcs   seek 100
    70 000 x 24x24, zstd         0.35 s           0.73 s  (2.1x)       2.1x              1.3x
    70 000 x 24x24, uncompressed 0.20 s           0.48 s  (2.4x)       2.7x              1.4x
    20 000 x 48x48, zstd         0.39 s           0.40 s  (1.0x)       1.2x              1.0x
    20 000 x 48x48, uncompressed 0.19 s           0.24 s  (1.2x)       1.3x              1.0x

(decoding each message with protobuf on top of ``iter_messages`` adds 3-35 %). The mcap package
builds a Python object per message (~4 us), so the vectorised decode wins 2x on many small
frames and nothing once the per-frame copy dominates (48x48 and up); a seek (open + 100 frames)
takes 2-5 ms either way. What keeps this reader is what ``mcap`` does not do: seeks by frame
counter (``mcap`` selects by log_time, which equals a frame range only at a constant rate),
the check of every message's layout and payload frame counter against its sequence, numpy
frames / times arrays, and damage named as above. The ``mcap`` package does the rest: it parses
every non-message record (:func:`read_record`: header, schemas, channels, indexes, statistics,
metadata, attachments), the writer builds those records with it, and the tests read our logs
with its ``make_reader`` / ``NonSeekingReader`` as the reference.
"""

from __future__ import annotations

import io
import json
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

# ISA-L's CRC32 (carry-less multiply folding), ~25x zlib 1.2.13's: reads CRC every chunk
from isal.isal_zlib import crc32

from telemetry_tools.log import schemas as sch
from telemetry_tools.log.errors import DamagedLog, LogError
from telemetry_tools.log.records import (
    _FOOTER_LEN,
    OPCODES,
    _slow_rows,
    attachment_crc_ok,
    chunk_checked,
    copy_rows,
    expand_chunk,
    message_layout,
    metadata_crc_mismatch,
    parse_chunk,
    read_record,
    walk_records,
)
from telemetry_tools.log.writer import CHECK_RECORD, FRAMES_RECORD, MAGIC
from telemetry_tools.pagecache import DROP_BEHIND_MIN_READ, DropBehindReads


@dataclass(frozen=True)
class ChannelInfo:
    """What a channel holds: ``kind`` is ``"image"`` or ``"vector"``; ``shape`` is (ny, nx) or
    (length,); frames are counted from the messages' frame counters."""

    topic: str
    kind: str
    shape: tuple[int, ...]
    count: int
    first_frame: int
    last_frame: int
    units: str = ""
    schema: str = ""
    frames_expected: int | None = None
    metadata: dict[str, str] = field(default_factory=dict, compare=False, repr=False)

    @property
    def m(self) -> int:
        """Values per frame (ny * nx for images)."""
        return int(np.prod(self.shape)) if self.shape else 0


@dataclass
class Block:
    """Consecutive messages of one channel: ``data[i]`` is frame ``frames[i]`` at ``times_ns[i]``."""

    frames: np.ndarray
    times_ns: np.ndarray
    data: np.ndarray

    def __len__(self) -> int:
        return int(self.frames.shape[0])


class LogReader:
    """Random access to an MCAP telemetry log.

    Parameters
    ----------
    path : path
        The ``.mcap`` file.
    validate_crcs : bool
        Also check the CRC of compressed chunks whose frame carries its own checksum (which the
        decompressor checks anyway). Every other chunk read is always checked against its CRC,
        frame data is always checked to be finite, and each chunk's frames against the frame
        table; :meth:`verify` checks every byte.

    Raises
    ------
    DamagedLog
        The file is truncated or its summary / indexes are damaged.
    LogError
        The file cannot be opened or is not an MCAP log.
    """

    #: False only in benchmarks/bench_log.py, to time the unchecked read it is compared with
    _checks = True

    def __init__(self, path: str | os.PathLike[str], validate_crcs: bool = False) -> None:
        self.path = Path(path)
        self.validate_crcs = bool(validate_crcs)
        self.unchecked_chunks: set[int] = set()  # offsets of chunks nothing checks (no CRC)
        #: bytes read from the file so far (summary, metadata, attachments, chunks): what a
        #: range read costs, measured rather than assumed
        self.bytes_read = 0
        self._attachments: dict[str, bytes] | None = None
        try:
            self._f = open(self.path, "rb")  # noqa: SIM115 - closed by close()
        except OSError as exc:
            raise LogError(f"cannot open {self.path}: {exc.strerror or exc}") from None
        self._big = DropBehindReads(self._f.fileno())
        try:
            self.size = os.fstat(self._f.fileno()).st_size
            self._load_summary()
            self._load_metadata()
            self._load_channels()
        except BaseException:
            self._f.close()
            raise

    @classmethod
    def summary_only(cls, path: str | os.PathLike[str]) -> LogReader | None:
        """A reader with only the summary (and the metadata, if readable) loaded, or None when the
        summary is missing or damaged. Recovery uses it for hints; channels are not loaded."""
        self = cls.__new__(cls)
        self.path = Path(path)
        self.validate_crcs = False
        self.unchecked_chunks = set()
        self.bytes_read = 0
        try:
            self._f = open(self.path, "rb")  # noqa: SIM115 - closed by close()
        except OSError:
            return None
        self._big = DropBehindReads(self._f.fileno())
        try:
            self.size = os.fstat(self._f.fileno()).st_size
            self._load_summary()
        except (LogError, DamagedLog, OSError):
            self._f.close()
            return None
        try:
            self._load_metadata()
        except DamagedLog:
            self.metadata, self._frame_table, self.metadata_checked = {}, {}, False
        return self

    # ------------------------------------------------------------------ context

    def close(self) -> None:
        """Close the file."""
        if not self._f.closed:
            self._big.close()
        self._f.close()

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _damaged(self, what: str, offset: int | None = None) -> DamagedLog:
        return DamagedLog(self.path, what, offset)

    def _pread(self, offset: int, n: int) -> bytes | bytearray:
        if n >= DROP_BEHIND_MIN_READ:  # chunks: not left in the page cache of an uncached file
            data = self._big.pread(offset, n)
        else:
            self._f.seek(offset)
            data = self._f.read(n)
        self.bytes_read += len(data)
        if len(data) != n:
            raise self._damaged(f"truncated at byte {self.size} (needed bytes {offset}-"
                                f"{offset + n})", self.size)
        return data

    # ------------------------------------------------------------------ opening

    def _load_summary(self) -> None:
        size = self.size
        head = self._f.read(8)
        self.bytes_read += len(head)
        if head != MAGIC:
            same = sum(a == b for a, b in zip(head, MAGIC, strict=False))
            if len(head) == 8 and same >= 6:
                raise self._damaged("the MCAP magic at byte 0 is damaged", 0)
            if head == MAGIC[:len(head)]:
                raise self._damaged(f"truncated at byte {size} (summary missing)", size)
            raise LogError(f"{self.path} is not an MCAP log (it does not start with the MCAP "
                           "magic); give a log written by `tt ingest`")
        if size < 8 + _FOOTER_LEN + 8:
            raise self._damaged(f"truncated at byte {size} (summary missing)", size)
        tail = self._pread(size - _FOOTER_LEN - 8, _FOOTER_LEN + 8)
        footer, magic = tail[:_FOOTER_LEN], tail[_FOOTER_LEN:]
        footer_ok = footer[0] == OPCODES["footer"] and footer[1:9] == struct.pack("<Q", 20)
        if magic != MAGIC or not footer_ok:
            near = sum(a == b for a, b in zip(magic, MAGIC, strict=False)) >= 7
            if near and footer_ok:
                raise self._damaged(f"the closing MCAP magic at byte {size - 8} is damaged",
                                    size - 8)
            if magic == MAGIC:
                raise self._damaged(f"the footer at byte {size - 8 - _FOOTER_LEN} is damaged",
                                    size - 8 - _FOOTER_LEN)
            raise self._damaged(f"truncated at byte {size} (summary missing)", size)
        summary_start, summary_offset_start, summary_crc = struct.unpack_from("<QQI", footer, 9)
        footer_pos = size - _FOOTER_LEN - 8
        if summary_start == 0:
            raise self._damaged("the log has no summary section (no chunk index)")
        if not 8 <= summary_start <= footer_pos or not (
                summary_offset_start == 0 or summary_start <= summary_offset_start <= footer_pos):
            raise self._damaged(f"the footer at byte {footer_pos} points outside the file",
                                footer_pos)
        summary = self._pread(summary_start, footer_pos - summary_start)
        if summary_crc and crc32(footer[:25], crc32(summary)) != summary_crc:
            raise self._damaged(f"the summary section (bytes {summary_start}-{footer_pos}) fails "
                                "its CRC check", summary_start)
        self.summary_start = summary_start
        self.schemas: dict[int, Any] = {}
        self._channel_records: dict[int, Any] = {}
        self.chunk_indexes: list[Any] = []
        self.attachment_indexes: list[Any] = []
        self.metadata_indexes: list[Any] = []
        self.statistics: Any = None
        try:
            for op, a, b in walk_records(summary):
                rec = read_record(op, memoryview(summary)[a:b])
                if op == OPCODES["schema"]:
                    self.schemas[rec.id] = rec
                elif op == OPCODES["channel"]:
                    self._channel_records[rec.id] = rec
                elif op == OPCODES["chunk_index"]:
                    self.chunk_indexes.append(rec)
                elif op == OPCODES["attachment_index"]:
                    self.attachment_indexes.append(rec)
                elif op == OPCODES["metadata_index"]:
                    self.metadata_indexes.append(rec)
                elif op == OPCODES["statistics"]:
                    self.statistics = rec
        except Exception as exc:  # a damaged summary that still matched its CRC (or had none)
            raise self._damaged(f"the summary section cannot be parsed ({exc})",
                                summary_start) from None
        self.chunk_indexes.sort(key=lambda c: c.chunk_start_offset)
        for ci in self.chunk_indexes:
            if ci.chunk_start_offset + ci.chunk_length > summary_start:
                raise self._damaged("a chunk index entry points past the data section",
                                    ci.chunk_start_offset)
        self._chunk_by_offset = {ci.chunk_start_offset: ci for ci in self.chunk_indexes}

    def _load_metadata(self) -> None:
        self.metadata: dict[str, dict[str, str]] = {}
        crcs: list[tuple[str, int, str]] = []  # (name, offset, CRC32) of each record in file order
        for mi in sorted(self.metadata_indexes, key=lambda m: m.offset):
            raw = self._pread(mi.offset, mi.length)
            try:
                if raw[0] != OPCODES["metadata"]:
                    raise ValueError("not a metadata record")
                (length,) = struct.unpack_from("<Q", raw, 1)
                if 9 + length != mi.length:
                    raise ValueError("length differs from its index")
                rec = read_record(OPCODES["metadata"], memoryview(raw)[9:])
                if rec.name != mi.name:  # the index sits in the summary, under its CRC
                    raise ValueError(f"its name reads {rec.name!r}")
            except Exception as exc:
                raise self._damaged(f"metadata record {mi.name!r} at byte {mi.offset} is "
                                    f"unreadable ({exc})", mi.offset) from None
            if rec.name != CHECK_RECORD:
                crcs.append((rec.name, mi.offset, f"{crc32(raw):08x}"))
            self.metadata.setdefault(rec.name, {}).update(rec.metadata)
        check = self.metadata.pop(CHECK_RECORD, None)
        #: whether the metadata records were checked against the writer's CRCs (older logs and
        #: other writers' files have none)
        self.metadata_checked = check is not None
        if check is not None:
            bad = metadata_crc_mismatch(check, [c for _, _, c in crcs])
            if bad is not None and bad < len(crcs):
                name, offset, _ = crcs[bad]
                raise self._damaged(f"metadata record {name!r} at byte {offset} (frame rate, "
                                    "units, frame table, ...) fails its CRC check", offset)
            if bad is not None:
                raise self._damaged(f"the {CHECK_RECORD} metadata record does not match the "
                                    "metadata records")
        self._frame_table: dict[str, dict[str, Any]] = {}
        table = self.metadata.pop(FRAMES_RECORD, None)
        if table is not None:
            try:
                self._frame_table = {t: json.loads(v) for t, v in table.items()}
            except ValueError:
                raise self._damaged(f"the {FRAMES_RECORD} metadata record is not valid "
                                    "JSON") from None

    def _load_channels(self) -> None:
        self.channels: dict[str, ChannelInfo] = {}
        self._cid: dict[str, int] = {}
        self._codecs: dict[str, sch.Codec | None] = {}
        for cid, rec in sorted(self._channel_records.items()):
            meta = dict(rec.metadata)
            schema = self.schemas.get(rec.schema_id)
            schema_name = schema.name if schema is not None else ""
            kind = meta.get("kind", "other")
            shape: tuple[int, ...] = ()
            codec = None
            if kind in ("image", "vector") and "shape" in meta:
                try:
                    shape = tuple(int(s) for s in meta["shape"].split(","))
                    codec = sch.codec_for(schema_name, shape)
                except (ValueError, sch.SchemaError):
                    kind, codec = "other", None
            else:
                kind = "other"
            self._cid[rec.topic] = cid
            self._codecs[rec.topic] = codec
            entry = self._frame_table.get(rec.topic)
            if entry is None:
                frames = self._scan_frames(rec.topic)
                count = int(frames.size)
                first = int(frames[0]) if count else -1
                last = int(frames[-1]) if count else -1
            else:
                count, first, last = int(entry["count"]), int(entry["first"]), int(entry["last"])
            expected = meta.get("frames_expected")
            self.channels[rec.topic] = ChannelInfo(
                topic=rec.topic, kind=kind, shape=shape, count=count, first_frame=first,
                last_frame=last, units=meta.get("units", ""), schema=schema_name,
                frames_expected=int(expected) if expected and expected.isdigit() else None,
                metadata=meta)
        if self.statistics is not None:
            for topic, cid in self._cid.items():
                n = self.statistics.channel_message_counts.get(cid, 0)
                if n != self.channels[topic].count:
                    raise self._damaged(f"{topic}: the statistics count {n} messages but the "
                                        f"frame table {self.channels[topic].count}")

    # ------------------------------------------------------------------ metadata, attachments

    @property
    def rate_hz(self) -> float | None:
        """Frame rate from the ``telemetry_tools`` metadata, if recorded."""
        value = self.metadata.get("telemetry_tools", {}).get("rate_hz")
        try:
            return float(value) if value is not None else None
        except ValueError:
            return None

    @property
    def attachment_names(self) -> set[str]:
        """Names of the attachments, from the summary index (reads none of them)."""
        return {ai.name for ai in self.attachment_indexes}

    @property
    def attachments(self) -> dict[str, bytes]:
        """Every attachment's bytes by name (each checked against its CRC; read once)."""
        if self._attachments is None:
            self._attachments = {ai.name: self._attachment(ai) for ai in self.attachment_indexes}
        return self._attachments

    def _attachment(self, ai: Any) -> bytes:
        raw = self._pread(ai.offset, ai.length)
        try:
            if raw[0] != OPCODES["attachment"]:
                raise ValueError("not an attachment record")
            body = memoryview(raw)[9:]
            if not attachment_crc_ok(body):
                raise ValueError("fails its CRC check")
            rec = read_record(OPCODES["attachment"], body)
        except Exception as exc:
            raise self._damaged(f"attachment {ai.name!r} at byte {ai.offset} {exc}",
                                ai.offset) from None
        return rec.data

    def attachment(self, name: str) -> bytes:
        """One attachment's bytes (checked against its CRC: DamagedLog if it fails), reading
        only that one."""
        for ai in self.attachment_indexes:
            if ai.name == name:
                return self._attachments[name] if self._attachments is not None \
                    else self._attachment(ai)
        raise LogError(f"{self.path.name} has no attachment {name!r}")

    def array_attachment(self, name: str) -> np.ndarray:
        """An attachment written with ``add_array_attachment`` (``.npy`` bytes) as an array."""
        for ai in self.attachment_indexes:
            if ai.name == name:
                data = self._attachments[name] if self._attachments is not None \
                    else self._attachment(ai)
                return np.load(io.BytesIO(data), allow_pickle=False)
        raise LogError(f"{self.path.name} has no attachment {name!r} (it has: "
                       f"{', '.join(a.name for a in self.attachment_indexes) or 'none'})")

    # ------------------------------------------------------------------ chunks

    def _info(self, topic: str) -> ChannelInfo:
        try:
            return self.channels[topic]
        except KeyError:
            raise LogError(f"{self.path.name} has no channel {topic} (it has: "
                           f"{', '.join(self.channels) or 'none'})") from None

    def _chunk_label(self, ci: Any) -> str:
        n = self.chunk_indexes.index(ci) if ci in self.chunk_indexes else -1
        spans = []
        for topic, entry in self._frame_table.items():
            for off, f0, f1, _k in entry.get("chunks", []):
                if off == ci.chunk_start_offset:
                    spans.append(f"frames {f0}-{f1} of {topic}")
        where = f" ({', '.join(spans)})" if spans else ""
        return f"chunk {n} at byte {ci.chunk_start_offset}{where}"

    def _read_chunk(self, ci: Any, validate: bool | None = None) -> tuple[bytes, bytes, int]:
        """(decompressed records, raw message-index region, file offset of that region)."""
        validate = self.validate_crcs if validate is None else validate
        raw = self._pread(ci.chunk_start_offset, ci.chunk_length + ci.message_index_length)
        try:
            chunk = parse_chunk(memoryview(raw), 0, ci.chunk_length)
            if chunk.length != ci.chunk_length or chunk.uncompressed_size != ci.uncompressed_size:
                raise ValueError("does not match its chunk index entry")
            data = expand_chunk(chunk, validate, _skip_crc=not self._checks)
        except ValueError as exc:
            raise self._damaged(f"{self._chunk_label(ci)} {exc}", ci.chunk_start_offset) from None
        if not chunk_checked(chunk):
            self.unchecked_chunks.add(ci.chunk_start_offset)
        return data, raw[ci.chunk_length:], ci.chunk_start_offset + ci.chunk_length

    def _prefetch(self, chunks: list[Any], i: int, ahead: int = 2) -> None:
        """Before reading ``chunks[i]`` of an uncached log: ask for the next ``ahead`` chunks
        (the kernel's own readahead is off for it, see DropBehindReads)."""
        self._big.prefetch((ci.chunk_start_offset, ci.chunk_length + ci.message_index_length)
                           for ci in chunks[i + 1:i + 1 + ahead])

    def _message_offsets(self, ci: Any, cid: int, index_region: bytes, region_offset: int,
                         data: bytes) -> np.ndarray:
        pos = ci.message_index_offsets.get(cid)
        if pos is None:  # no index: walk the records
            try:
                return np.array([a - 9 for op, a, _ in walk_records(data)
                                 if op == OPCODES["message"]
                                 and struct.unpack_from("<H", data, a)[0] == cid], np.int64)
            except ValueError as exc:
                raise self._damaged(f"{self._chunk_label(ci)}: {exc}",
                                    ci.chunk_start_offset) from None
        p = pos - region_offset
        try:
            if p < 0 or p + 15 > len(index_region) or index_region[p] != OPCODES["message_index"]:
                raise ValueError("message index record missing")
            length, chan, rlen = struct.unpack_from("<QHI", index_region, p + 1)
            if chan != cid or rlen != length - 6 or rlen % 16 or p + 9 + length > len(
                    index_region):
                raise ValueError("message index record is inconsistent")
        except (ValueError, struct.error) as exc:
            raise self._damaged(f"{self._chunk_label(ci)}: {exc}", pos) from None
        pairs = np.frombuffer(index_region, "<u8", count=rlen // 8, offset=p + 15)
        return pairs[1::2].astype(np.int64)

    def _chunks_for(self, topic: str, start: int | None, stop: int | None) -> list[Any]:
        cid = self._cid[topic]
        entry = self._frame_table.get(topic)
        if entry is not None:
            out = []
            for off, f0, f1, _k in entry["chunks"]:
                if (start is None or f1 >= start) and (stop is None or f0 < stop):
                    ci = self._chunk_by_offset.get(off)
                    if ci is None:
                        raise self._damaged(f"the frame table names a chunk at byte {off} that "
                                            "the chunk index lacks", off)
                    out.append(ci)
            return out
        return [ci for ci in self.chunk_indexes
                if not ci.message_index_offsets or cid in ci.message_index_offsets]

    def _iter_chunk_messages(self, topic: str, start: int | None, stop: int | None
                             ) -> Iterator[tuple[Any, bytes, np.ndarray, np.ndarray,
                                                 np.ndarray | None, np.ndarray]]:
        """Per chunk: (chunk index, records, frames, times, data starts or None, offsets) in
        [start, stop). The frames of each chunk are checked against the frame table."""
        cid = self._cid[topic]
        codec = self._codecs[topic]
        entry = self._frame_table.get(topic)
        spans = {int(c[0]): c[1:] for c in entry["chunks"]} if entry is not None else {}
        chunks = self._chunks_for(topic, start, stop)
        for i, ci in enumerate(chunks):
            self._prefetch(chunks, i)
            data, region, region_off = self._read_chunk(ci)
            offs = self._message_offsets(ci, cid, region, region_off, data)
            try:
                seq, logt, dstart = message_layout(data, offs, cid, codec)
            except ValueError as exc:
                raise self._damaged(f"{self._chunk_label(ci)}: {exc}",
                                    ci.chunk_start_offset) from None
            if seq.size > 1 and (np.diff(seq) <= 0).any():
                order = np.argsort(seq, kind="stable")
                seq, logt, offs = seq[order], logt[order], offs[order]
                dstart = None if dstart is None else dstart[order]
                if codec is not None and (np.diff(seq) == 0).any():
                    # a message index entry (outside the chunk CRC) points at the wrong message
                    raise self._damaged(f"{self._chunk_label(ci)}: {topic} holds frame "
                                        f"{int(seq[np.flatnonzero(np.diff(seq) == 0)[0]])} twice",
                                        ci.chunk_start_offset)
            span = spans.get(ci.chunk_start_offset)
            if span is not None and seq.size and list(span) != [int(seq[0]), int(seq[-1]),
                                                                int(seq.size)]:
                raise self._damaged(f"{self._chunk_label(ci)}: its {topic} frames do not match "
                                    "the frame table", ci.chunk_start_offset)
            a = 0 if start is None else int(np.searchsorted(seq, start, "left"))
            b = seq.size if stop is None else int(np.searchsorted(seq, stop, "left"))
            if b > a:
                yield (ci, data, seq[a:b], logt[a:b], None if dstart is None else dstart[a:b],
                       offs[a:b])

    def _fill(self, topic: str, codec: sch.Codec, ci: Any, data: bytes,
              dstart: np.ndarray | None, offs: np.ndarray, out: np.ndarray,
              seq: np.ndarray) -> None:
        if dstart is not None:
            copy_rows(data, dstart, codec.nbytes, out.view(np.uint8).reshape(out.shape[0], -1))
        else:
            try:
                rows, frames = _slow_rows(data, offs, codec)
            except ValueError as exc:
                raise self._damaged(f"{topic}: {exc}") from None
            if any(f not in (-1, s) for f, s in zip(frames, seq.tolist(), strict=True)):
                raise self._damaged(f"{topic}: payload frame counters differ from the message "
                                    "sequence numbers")
            out[:] = rows
        self._check_finite(topic, ci, out, seq)

    def _check_finite(self, topic: str, ci: Any, out: np.ndarray, seq: np.ndarray) -> None:
        """Refuse NaN / inf in frame data: no statistic of ours survives one. One vectorised
        pass over rows just copied (still in cache: ~20 us per MiB)."""
        if not self._checks or out.size == 0 or np.isfinite(out).all():
            return
        bad = np.flatnonzero(~np.isfinite(out).all(axis=1))
        frame = int(seq[bad[0]])
        what = (f"frame {frame} of {topic} holds non-finite values (NaN or inf)"
                + (f" ({bad.size} such frames in this chunk)" if bad.size > 1 else ""))
        if ci.chunk_start_offset in self.unchecked_chunks:
            # no CRC or checksum vouches for these bytes: damage is the likely cause
            raise self._damaged(f"{self._chunk_label(ci)}: {what} (the chunk has no CRC)",
                                ci.chunk_start_offset)
        raise LogError(f"{self.path.name}: {what}; its chunk passes its checksum, so they were "
                       "written so: re-ingest the source without them")

    def _require_frames(self, topic: str) -> sch.Codec:
        self._info(topic)
        codec = self._codecs[topic]
        if codec is None:
            raise LogError(f"{topic} in {self.path.name} is not a frame channel written by "
                           "telemetry_tools (no image/vector shape)")
        return codec

    def iter_blocks(self, topic: str, start: int | None = None, stop: int | None = None,
                    block: int = 4096, count: int | None = None) -> Iterator[Block]:
        """Yield the frames of ``topic`` in ``[start, stop)`` as blocks of up to ``block`` rows.

        ``data`` is float32 ``(k, m)`` (maps flattened row-major); ``frames`` and ``times_ns`` are
        int64. Only the chunks that hold the range are read; with ``count``, only the first
        ``count`` frames of it (a number of messages, not a frame number: with dropped frames
        the two differ), so no chunk after the one holding the last of them is read.
        """
        codec = self._require_frames(topic)
        if block < 1:
            raise ValueError("block must be >= 1")
        if count is not None and count < 1:
            return
        m = codec.length
        buf = np.empty((block, m), np.float32)
        fbuf = np.empty(block, np.int64)
        tbuf = np.empty(block, np.int64)
        j = 0
        left = -1 if count is None else int(count)  # frames still wanted (-1: all)
        for ci, data, seq, logt, dstart, offs in self._iter_chunk_messages(topic, start, stop):
            if 0 <= left < seq.size:
                seq, logt, offs = seq[:left], logt[:left], offs[:left]
                dstart = None if dstart is None else dstart[:left]
            if left >= 0:
                left -= seq.size
            i = 0
            while i < seq.size:
                n = min(block - j, seq.size - i)
                sl = slice(i, i + n)
                self._fill(topic, codec, ci, data, None if dstart is None else dstart[sl],
                           offs[sl], buf[j:j + n], seq[sl])
                fbuf[j:j + n] = seq[sl]
                tbuf[j:j + n] = logt[sl]
                j += n
                i += n
                if j == block:
                    yield Block(fbuf, tbuf, buf)
                    buf = np.empty((block, m), np.float32)
                    fbuf = np.empty(block, np.int64)
                    tbuf = np.empty(block, np.int64)
                    j = 0
            if left == 0:
                break  # the generator stops here: the next chunk is never read
        if j:
            yield Block(fbuf[:j].copy(), tbuf[:j].copy(), buf[:j].copy())

    def read(self, topic: str, start: int | None = None, stop: int | None = None) -> Block:
        """All frames of ``topic`` in ``[start, stop)`` as one :class:`Block`."""
        codec = self._require_frames(topic)
        parts = list(self._iter_chunk_messages(topic, start, stop))
        total = sum(p[2].size for p in parts)
        out = np.empty((total, codec.length), np.float32)
        frames = np.empty(total, np.int64)
        times = np.empty(total, np.int64)
        j = 0
        for ci, data, seq, logt, dstart, offs in parts:
            n = seq.size
            self._fill(topic, codec, ci, data, dstart, offs, out[j:j + n], seq)
            frames[j:j + n] = seq
            times[j:j + n] = logt
            j += n
        return Block(frames, times, out)

    def _scan_frames(self, topic: str) -> np.ndarray:
        parts = [seq for _, _, seq, _, _, _ in self._iter_chunk_messages(topic, None, None)]
        return np.concatenate(parts) if parts else np.empty(0, np.int64)

    def gaps(self, topic: str, ends: bool = False) -> list[tuple[int, int]]:
        """Missing frames of ``topic`` between its first and last frame: (first missing, count).

        With ``ends``, also the frames missing after its last frame up to the end of the run
        (see :meth:`run_range`): the last chunks of one channel lost, or a recording cut short.
        Frames before its first are not counted: derived channels (POL commands) legitimately
        start a lag later than the others.
        """
        info = self._info(topic)
        entry = self._frame_table.get(topic)
        if entry is not None:
            inner = [(int(a), int(n)) for a, n in entry["gaps"]]
        else:
            frames = self._scan_frames(topic)
            d = np.diff(frames)
            inner = [(int(frames[j]) + 1, int(d[j]) - 1) for j in np.flatnonzero(d > 1)]
        run = self.run_range() if ends and self._codecs.get(topic) is not None else None
        if run is None:
            return inner
        lo, hi = run
        if info.count == 0:
            return [(lo, hi - lo + 1)]
        tail = [(info.last_frame + 1, hi - info.last_frame)] if info.last_frame < hi else []
        return inner + tail

    def run_range(self) -> tuple[int, int] | None:
        """First and last frame of the run: the frame channels share one frame counter, so the
        run spans from the earliest first frame to the latest last frame of any of them, and at
        least ``frames_expected`` frames (channel metadata, when the writer recorded it) from
        its start. None for a log without frame channels."""
        chans = [c for t, c in self.channels.items() if self._codecs.get(t) is not None]
        seen = [c for c in chans if c.count]
        if not seen:
            return None
        lo = min(c.first_frame for c in seen)
        hi = max(c.last_frame for c in seen)
        for c in chans:
            if c.frames_expected:
                hi = max(hi, lo + c.frames_expected - 1)
        return lo, hi

    # ------------------------------------------------------------------ integrity

    def verify(self, progress: Any = None) -> dict[str, Any]:
        """Check every byte: each chunk (decompression, CRC, message layout), each attachment,
        the frame table against the messages, and the data-section CRC.

        Returns a small report dict; raises DamagedLog naming the first damage found.
        """
        checked = 0
        for i, ci in enumerate(self.chunk_indexes):
            self._prefetch(self.chunk_indexes, i)
            data, region, region_off = self._read_chunk(ci, validate=True)
            for topic, cid in self._cid.items():
                if ci.message_index_offsets and cid not in ci.message_index_offsets:
                    continue
                offs = self._message_offsets(ci, cid, region, region_off, data)
                codec = self._codecs[topic]
                try:
                    seq, _, dstart = message_layout(data, offs, cid, codec)
                except ValueError as exc:
                    raise self._damaged(f"{self._chunk_label(ci)}: {exc}",
                                        ci.chunk_start_offset) from None
                if codec is not None and seq.size:  # the frame data, finite (as a read checks)
                    rows = np.empty((seq.size, codec.length), np.float32)
                    self._fill(topic, codec, ci, data, dstart, offs, rows, seq)
                entry = self._frame_table.get(topic)
                if entry is not None and seq.size:
                    spans = [c for c in entry["chunks"] if c[0] == ci.chunk_start_offset]
                    if not spans or spans[0][1:] != [int(seq[0]), int(seq[-1]), int(seq.size)]:
                        raise self._damaged(f"{self._chunk_label(ci)}: its {topic} frames do not "
                                            "match the frame table", ci.chunk_start_offset)
            checked += 1
            if progress is not None:
                progress.update(1)
        for ai in self.attachment_indexes:
            self._attachment(ai)
        # the data-end record sits just before the summary
        de = self._pread(self.summary_start - 13, 13)
        if de[0] != OPCODES["data_end"] or de[1:9] != struct.pack("<Q", 4):
            raise self._damaged(f"the data-end record at byte {self.summary_start - 13} is "
                                "damaged", self.summary_start - 13)
        (want,) = struct.unpack_from("<I", de, 9)
        if want:
            crc = 0
            pos, end, step = 0, self.summary_start - 13, 8 << 20
            while pos < end:
                n = min(end - pos, step)
                self._big.prefetch([(pos + n, min(end - pos - n, step))])
                piece = self._big.pread(pos, n)
                if not piece:
                    raise self._damaged(f"truncated at byte {self.size}", self.size)
                crc = crc32(piece, crc)
                pos += len(piece)
            if crc != want:
                raise self._damaged("a byte outside the chunks (a message index, metadata or "
                                    "attachment record) is damaged: the data section fails its "
                                    "CRC check")
        return {"chunks": checked, "attachments": len(self.attachment_indexes),
                "data_crc": bool(want)}
