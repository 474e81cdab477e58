"""Rescue a damaged MCAP log: copy every intact chunk into a new log and say what was lost.

The source is walked record by record from the start, as a non-seeking reader does (an index at
the end of a cut file is gone, and messages must be taken in file order, not log-time order).
Unlike ``mcap``'s ``NonSeekingReader``, a chunk that fails to decompress or fails its CRC is
skipped instead of ending the walk, and after bytes that are not a valid record the walk
resynchronises on the next chunk (found through the summary's chunk index when the summary is
intact, otherwise by scanning for a self-consistent chunk whose CRC matches). Message payloads
are copied byte for byte; schemas, channels, metadata and attachments are carried over.
"""

from __future__ import annotations

import mmap
import os
import struct
import zlib
from dataclasses import asdict, dataclass, field
from typing import Any, BinaryIO

import numpy as np

from telemetry_tools.errors import TTError
from telemetry_tools.log.reader import LogReader
from telemetry_tools.log.records import (
    OPCODE_NAMES,
    OPCODES,
    attachment_crc_ok,
    expand_chunk,
    parse_chunk,
    read_record,
    walk_records,
)
from telemetry_tools.log.writer import CHECK_RECORD, FRAMES_RECORD, MAGIC, LogWriter
from telemetry_tools.progress import ProgressArg, track

_CHUNK_BYTE = bytes([OPCODES["chunk"]])
_MAX_RECORD = 1 << 34  # 16 GiB: anything longer is a damaged length field


@dataclass
class LostChunk:
    """A chunk that could not be recovered."""

    offset: int
    reason: str
    frames: dict[str, tuple[int, int]] = field(default_factory=dict)  # topic -> (first, last)


@dataclass
class TopicRecovery:
    """What came back of one channel."""

    topic: str
    recovered: int
    first: int
    last: int
    expected: int | None
    missing: list[tuple[int, int]]  # (first missing frame, count); (-1, count) for messages
    unit: str = "frames"  # "messages" for another tool's channel (sequence is no frame counter)

    @property
    def lost(self) -> int:
        """Frames known to be missing (inside the range, and at the ends when the expected
        range is known)."""
        return sum(n for _, n in self.missing)


@dataclass
class RecoveryReport:
    """Outcome of :func:`recover`."""

    source: str
    size: int
    summary_intact: bool
    chunks_recovered: int = 0
    chunks_lost: list[LostChunk] = field(default_factory=list)
    truncated_at: int | None = None
    damaged_ranges: list[tuple[int, int, str]] = field(default_factory=list)
    topics: dict[str, TopicRecovery] = field(default_factory=dict)
    metadata: list[str] = field(default_factory=list)
    attachments: list[str] = field(default_factory=list)
    lost_records: list[str] = field(default_factory=list)

    @property
    def damaged(self) -> bool:
        """Whether anything at all was wrong with the source."""
        return bool(self.chunks_lost or self.truncated_at is not None or self.damaged_ranges
                    or self.lost_records or any(t.missing for t in self.topics.values()))

    def lines(self) -> list[str]:
        """Human-readable summary, one fact per line."""
        out = []
        if self.truncated_at is not None:
            out.append(f"source cut short at byte {self.truncated_at:,} "
                       f"(summary {'intact' if self.summary_intact else 'missing'})")
        for start, end, why in self.damaged_ranges:
            out.append(f"skipped damaged bytes {start:,}-{end:,} ({why})")
        for lc in self.chunks_lost:
            spans = ", ".join(f"{t} frames {a}-{b}" for t, (a, b) in lc.frames.items())
            out.append(f"lost chunk at byte {lc.offset:,}: {lc.reason}"
                       + (f" ({spans})" if spans else ""))
        for rec in self.lost_records:
            out.append(f"lost {rec}")
        for t in self.topics.values():
            exp = f" of {t.expected:,}" if t.expected is not None else ""
            if t.unit == "messages":
                out.append(f"{t.topic}: recovered {t.recovered:,}{exp} messages (not a frame "
                           "channel: copied in file order)"
                           + (f"; {t.lost:,} lost" if t.missing else ""))
                continue
            line = f"{t.topic}: recovered {t.recovered:,}{exp} frames"
            if t.recovered:
                line += f" ({t.first}-{t.last})"
            if t.missing:
                shown = ", ".join(f"{a}-{a + n - 1}" if n > 1 else f"{a}"
                                  for a, n in t.missing[:8])
                more = f" and {len(t.missing) - 8} more ranges" if len(t.missing) > 8 else ""
                line += f"; missing {t.lost:,} frames: {shown}{more}"
            out.append(line)
        out.append(f"kept {self.chunks_recovered} chunks, {len(self.metadata)} metadata records, "
                   f"{len(self.attachments)} attachments"
                   + ("" if self.damaged else "; no damage found"))
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        d = asdict(self)
        d["damaged"] = self.damaged
        for t in d["topics"].values():
            t["lost"] = sum(n for _, n in t["missing"])
        return d


class _Walker:
    """Where records start: known exactly from an intact summary, else found by scanning."""

    def __init__(self, buf: Any, size: int, hints: LogReader | None, report: RecoveryReport):
        self.buf = buf
        self.size = size
        self.hints = hints
        self.report = report
        starts: set[int] = set()
        if hints is not None:  # the summary passed its CRC: its offsets can be trusted
            for ci in hints.chunk_indexes:
                starts.add(ci.chunk_start_offset)
                starts.update(ci.message_index_offsets.values())
            starts.update(m.offset for m in hints.metadata_indexes)
            starts.update(a.offset for a in hints.attachment_indexes)
            starts.add(hints.summary_start - 13)  # the data-end record
        self.starts = sorted(starts)
        self.data_end = hints.summary_start if hints is not None else size

    def next_known(self, after: int) -> int | None:
        """The first known record start after byte ``after`` (None without a summary)."""
        import bisect

        i = bisect.bisect_right(self.starts, after)
        return self.starts[i] if i < len(self.starts) else None

    def next_start(self, after: int) -> int | None:
        """Start of the next record to trust after damage at byte ``after``."""
        if self.starts:
            return self.next_known(after)
        buf, pos = self.buf, after + 1
        while True:
            pos = buf.find(_CHUNK_BYTE, pos, self.size)
            if pos < 0:
                return None
            try:
                chunk = parse_chunk(buf, pos, self.size)
                expand_chunk(chunk, validate_crc=True)
                if chunk.crc:  # without a CRC a random match cannot be trusted
                    return pos
            except (ValueError, struct.error):
                pass
            pos += 1


def _hint_frames(hints: LogReader | None, offset: int) -> dict[str, tuple[int, int]]:
    if hints is None:
        return {}
    out = {}
    for topic, entry in hints._frame_table.items():
        for off, f0, f1, _k in entry.get("chunks", []):
            if off == offset:
                out[topic] = (int(f0), int(f1))
    return out


def recover(src_path: str | os.PathLike[str], dst_stream: BinaryIO,
            compression: str | None = None, progress: ProgressArg = None) -> RecoveryReport:
    """Copy every intact chunk (and the schemas, channels, metadata, attachments) of a damaged
    log into a new log written to ``dst_stream``.

    Parameters
    ----------
    src_path : path
        The damaged (or intact) ``.mcap``.
    dst_stream : binary file
        Where the new log goes (e.g. from ``fileio.atomic_output``).
    compression : str, optional
        Chunk compression of the new log; default: that of the source's first intact chunk.
    progress : callable or Reporter, optional
        Told the bytes walked (see :mod:`telemetry_tools.progress`); the file size is the total.

    Returns
    -------
    RecoveryReport
        Chunks kept and lost, byte ranges skipped, frames recovered / missing per channel.
    """
    path = os.fspath(src_path)
    try:
        fh = open(path, "rb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise TTError(f"cannot open {path}: {exc.strerror or exc}") from None
    with fh:
        size = os.fstat(fh.fileno()).st_size
        if size < 8:
            raise TTError(f"{path} holds {size} bytes: nothing to recover")
        head = fh.read(8)
        if sum(a == b for a, b in zip(head, MAGIC, strict=False)) < 6:
            raise TTError(f"{path} is not an MCAP log (it does not start with the MCAP magic); "
                          "nothing to recover")
        hints = LogReader.summary_only(path)
        report = RecoveryReport(source=path, size=size, summary_intact=hints is not None)
        with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm, \
                track(progress, size, f"recover {os.path.basename(path)}", "B") as step:
            try:
                _recover(mm, size, hints, report, dst_stream, compression, step)
            finally:
                if hints is not None:
                    hints.close()
    return report


def _recover(buf: Any, size: int, hints: LogReader | None, report: RecoveryReport,
             dst_stream: BinaryIO, compression: str | None, progress: Any) -> None:
    walker = _Walker(buf, size, hints, report)
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    if hints is not None:  # the summary repeats schemas and channels: a fallback if lost
        fallback_schemas, fallback_channels = dict(hints.schemas), dict(hints._channel_records)
    else:
        fallback_schemas, fallback_channels = {}, {}
    writer: LogWriter | None = None
    pending: list[tuple[str, Any]] = []  # metadata / attachments met before the first chunk
    registered: dict[int, str] = {}
    rejected: set[int] = set()
    frames: dict[str, list[int]] = {}
    frame_topics: set[str] = set()  # our frame channels (the others are copied as they come)
    metas: list[tuple[str, int, Any]] = []  # (CRC32, offset, record) of each metadata record
    source_check: dict[str, str] | None = None
    skipped_unknown = 0
    out_of_order = 0
    data_end_at: int | None = None

    def get_writer(comp: str) -> LogWriter:
        nonlocal writer
        if writer is None:
            writer = LogWriter(dst_stream, compression or comp)
            for kind, rec in pending:
                _copy_record(writer, kind, rec)
            pending.clear()
        return writer

    def register(w: LogWriter, cid: int) -> str | None:
        if cid in registered:
            return registered[cid]
        if cid in rejected:
            return None
        # the summary's copies passed its CRC: prefer them to the data section's
        ch = fallback_channels.get(cid) or channels.get(cid)
        if ch is None:
            return None
        sc = fallback_schemas.get(ch.schema_id) or schemas.get(ch.schema_id)
        if ch.schema_id and sc is None:
            return None
        if ch.topic in frames:
            # A second definition of a topic already written: a damaged copy of the channel
            # record (e.g. a flipped id). The first, intact one stands.
            report.lost_records.append(f"a damaged second definition of channel {ch.topic} "
                                       f"(id {cid})")
            rejected.add(cid)
            return None
        w.add_raw_channel(ch.topic, sc.name if sc else "", sc.encoding if sc else "",
                          sc.data if sc else b"", ch.message_encoding, dict(ch.metadata))
        registered[cid] = ch.topic
        frames[ch.topic] = []
        if w._channels[ch.topic].codec is not None:
            frame_topics.add(ch.topic)
        return ch.topic

    pos = 8
    last_progress = 0
    while pos < walker.data_end:
        if progress is not None and pos - last_progress > (1 << 24):
            progress.update(pos - last_progress)
            last_progress = pos
        if pos + 9 > size:
            report.truncated_at = size
            break
        op, length = struct.unpack_from("<BQ", buf, pos)
        end = pos + 9 + length
        known = walker.next_known(pos)
        if known is not None and known < end:
            # the record would swallow a record the summary knows of: its length is damaged
            report.damaged_ranges.append((pos, known, f"{OPCODE_NAMES.get(op, 'unknown')} record "
                                          "with a damaged length"))
            pos = known
            continue
        if op not in OPCODE_NAMES or length > _MAX_RECORD or end > size:
            nxt = walker.next_start(pos)
            if nxt is None:
                if end > size or op not in OPCODE_NAMES:
                    report.truncated_at = size
                    if op in OPCODE_NAMES and end > size:
                        report.damaged_ranges.append((pos, size, f"{OPCODE_NAMES[op]} record cut "
                                                      "short by the end of the file"))
                    else:
                        report.damaged_ranges.append((pos, size, "not a valid record"))
                break
            report.damaged_ranges.append((pos, nxt, "not a valid record"))
            pos = nxt
            continue
        if op == OPCODES["data_end"]:
            data_end_at = pos
            break
        if op == OPCODES["chunk"]:
            try:
                chunk = parse_chunk(buf, pos, size)
                data = expand_chunk(chunk, validate_crc=True)
                inner = list(walk_records(data))
            except (ValueError, struct.error) as exc:
                cut = end > size
                report.chunks_lost.append(LostChunk(
                    pos, "cut short by the end of the file" if cut else str(exc),
                    _hint_frames(hints, pos)))
                if not cut and _plausible(buf, end, size):
                    pos = end  # the chunk's length is intact: carry on right after it
                    continue
                nxt = walker.next_start(pos)
                if nxt is None:
                    if cut:
                        report.truncated_at = size
                    else:
                        report.damaged_ranges.append((pos, size, "no valid record after a "
                                                      "damaged chunk"))
                    break
                report.damaged_ranges.append((pos, nxt, "damaged chunk"))
                pos = nxt
                continue
            w = get_writer(chunk.compression or "none")
            for iop, a, b in inner:
                if iop == OPCODES["schema"]:
                    rec = read_record(iop, data[a:b])
                    schemas[rec.id] = rec
                elif iop == OPCODES["channel"]:
                    rec = read_record(iop, data[a:b])
                    channels[rec.id] = rec
                elif iop == OPCODES["message"] and b - a >= 22:
                    cid, seq, logt, pubt = struct.unpack_from("<HIQQ", data, a)
                    topic = register(w, cid)
                    if topic is None:
                        skipped_unknown += 1
                        continue
                    got = frames[topic]
                    # Frame channels number their messages (sequence = frame counter): a
                    # repeated or earlier number is a duplicate copy. Another tool's channel may
                    # leave every sequence at 0 (MCAP allows it): its messages are told apart by
                    # their position in the file, and all of them are kept in file order.
                    if got and seq <= got[-1] and topic in frame_topics:
                        out_of_order += 1  # a duplicate or out-of-order copy: keep the first
                        continue
                    try:
                        w.write_raw(topic, seq, logt, pubt, data[a + 22:b])
                    except ValueError:
                        out_of_order += 1
                        continue
                    got.append(seq)
            report.chunks_recovered += 1
            pos = end
            continue
        body = buf[pos + 9:end]
        try:
            if op in (OPCODES["schema"], OPCODES["channel"]):
                rec = read_record(op, body)
                (schemas if op == OPCODES["schema"] else channels)[rec.id] = rec
            elif op == OPCODES["metadata"]:
                rec = read_record(op, body)
                if rec.name == CHECK_RECORD:
                    source_check = rec.metadata
                elif rec.name != FRAMES_RECORD:  # the new log writes its own frame table
                    # copied at the end, once the source's CRC record has been met
                    metas.append((f"{zlib.crc32(buf[pos:end]):08x}", pos, rec))
            elif op == OPCODES["attachment"]:
                rec = read_record(op, body)
                if not attachment_crc_ok(body):
                    report.lost_records.append(f"attachment {rec.name!r} at byte {pos:,} "
                                               "(fails its CRC check)")
                else:
                    _queue(writer, pending, "attachment", rec)
                    report.attachments.append(rec.name)
            elif op == OPCODES["message_index"]:
                cid, rlen = struct.unpack_from("<HI", body, 0)
                if rlen != length - 6 or rlen % 16:
                    raise ValueError("inconsistent message index")
            elif op == OPCODES["message"]:
                raise ValueError("message outside a chunk")
        except (ValueError, struct.error, UnicodeDecodeError) as exc:
            nxt = walker.next_start(pos)
            what = f"{OPCODE_NAMES[op]} record unreadable ({exc})"
            if nxt is None:
                report.damaged_ranges.append((pos, size, what))
                report.truncated_at = size if end > size else report.truncated_at
                break
            report.damaged_ranges.append((pos, nxt, what))
            pos = nxt
            continue
        pos = end
    if progress is not None:
        progress.update(max(0, min(pos, size) - last_progress))
    if data_end_at is None and report.truncated_at is None and hints is None:
        report.truncated_at = size  # walked to the end without meeting the data-end record
    if data_end_at is not None:
        _check_data_crc(buf, data_end_at, size, hints, report)
    w = get_writer("zstd")
    _copy_metadata(w, metas, source_check, hints, report)
    # channels defined but never seen in an intact chunk still belong in the new log
    for cid in sorted(set(channels) | set(fallback_channels)):
        register(w, cid)
    if out_of_order:
        report.lost_records.append(f"{out_of_order} duplicate or out-of-order messages")
    if skipped_unknown:
        report.lost_records.append(f"{skipped_unknown} messages of channels whose definition "
                                   "was lost")
    _summarise(report, hints, channels, fallback_channels, registered, frames, frame_topics)
    w.add_metadata("telemetry_tools.recovery", {
        "source": os.path.basename(report.source), "source_size": str(size),
        "chunks_recovered": str(report.chunks_recovered),
        "chunks_lost": str(len(report.chunks_lost)),
        "truncated_at": "" if report.truncated_at is None else str(report.truncated_at),
        "report": "; ".join(report.lines())})
    w.finish()


def _copy_metadata(w: LogWriter, metas: list[tuple[str, int, Any]],
                   source_check: dict[str, str] | None, hints: LogReader | None,
                   report: RecoveryReport) -> None:
    """Copy the source's metadata records that pass the CRCs its writer stored; drop (and
    report) the others, so the new log's fresh CRCs never vouch for a damaged frame rate."""
    if source_check is None:
        if hints is not None and any(m.name == CHECK_RECORD for m in hints.metadata_indexes):
            report.lost_records.append("the metadata CRC record (metadata copied unchecked)")
        good = None
    else:
        good = set(source_check.get("crc32", "").split())
    for crc, pos, rec in metas:
        if good is not None and crc not in good:
            report.lost_records.append(f"metadata record {rec.name!r} at byte {pos:,} (fails "
                                       "its CRC check)")
            continue
        _copy_record(w, "metadata", rec)
        report.metadata.append(rec.name)


def _check_data_crc(buf: Any, data_end_at: int, size: int, hints: LogReader | None,
                    report: RecoveryReport) -> None:
    """Compare the data-section CRC, which also covers the bytes outside chunks (message
    indexes, metadata) that have no CRC of their own; note a damaged summary."""
    import zlib

    other_damage = bool(report.chunks_lost or report.damaged_ranges or report.lost_records)
    if hints is None:
        report.damaged_ranges.append((data_end_at + 13, size, "summary or footer damaged "
                                      "(rebuilt in the new log)"))
    (want,) = struct.unpack_from("<I", buf, data_end_at + 9)
    if not want or other_damage:  # known damage already explains a CRC mismatch
        return
    crc = 0
    step = 8 << 20
    for a in range(0, data_end_at, step):
        crc = zlib.crc32(buf[a:min(a + step, data_end_at)], crc)
    if crc != want:
        report.damaged_ranges.append((8, data_end_at, "data section fails its CRC check "
                                      "outside the chunks: a message index or metadata record is "
                                      "damaged (indexes rebuilt, metadata copied as found)"))


def _plausible(buf: Any, pos: int, size: int) -> bool:
    """Whether a record that the walk can continue with starts at ``pos``."""
    if pos + 9 > size:
        return False
    op, length = struct.unpack_from("<BQ", buf, pos)
    return op in OPCODE_NAMES and pos + 9 + length <= size


def _queue(writer: LogWriter | None, pending: list, kind: str, rec: Any) -> None:
    if writer is None:
        pending.append((kind, rec))
    else:
        _copy_record(writer, kind, rec)


def _copy_record(w: LogWriter, kind: str, rec: Any) -> None:
    if kind == "metadata":
        w.add_metadata(rec.name, rec.metadata)
    else:
        w.add_attachment(rec.name, rec.data, rec.media_type, rec.log_time, rec.create_time)


def _summarise(report: RecoveryReport, hints: LogReader | None, channels: dict,
               fallback_channels: dict, registered: dict[int, str],
               frames: dict[str, list[int]], frame_topics: set[str]) -> None:
    table = hints._frame_table if hints is not None else {}
    for cid, topic in sorted(registered.items()):
        ch = fallback_channels.get(cid) or channels.get(cid)
        got = np.asarray(frames.get(topic, []), np.int64)
        if topic not in frame_topics:
            # another tool's channel: its sequence numbers are no frame counter, so nothing
            # can be said of missing messages except from the source's own statistics
            n_src = None
            if hints is not None and hints.statistics is not None:
                n_src = hints.statistics.channel_message_counts.get(cid)
            missing = [(-1, n_src - int(got.size))] if n_src and n_src > got.size else []
            report.topics[topic] = TopicRecovery(
                topic=topic, recovered=int(got.size),
                first=int(got.min()) if got.size else -1,
                last=int(got.max()) if got.size else -1, expected=n_src, missing=missing,
                unit="messages")
            continue
        entry = table.get(topic)
        expected = None
        lo = hi = None
        if entry is not None:
            expected, lo, hi = int(entry["count"]), int(entry["first"]), int(entry["last"])
            known_gaps = {(int(a), int(n)) for a, n in entry["gaps"]}
        else:
            known_gaps = set()
            meta_n = (ch.metadata or {}).get("frames_expected") if ch is not None else None
            if meta_n and meta_n.isdigit():
                expected = int(meta_n)
                lo, hi = 0, expected - 1  # ingest numbers frames from 0
        missing: list[tuple[int, int]] = []
        if got.size:
            if lo is not None and got[0] > lo:
                missing.append((lo, int(got[0]) - lo))
            d = np.diff(got)
            for j in np.flatnonzero(d > 1):
                gap = (int(got[j]) + 1, int(d[j]) - 1)
                if gap not in known_gaps:  # gaps the source already had are not losses
                    missing.append(gap)
            if hi is not None and got[-1] < hi:
                missing.append((int(got[-1]) + 1, hi - int(got[-1])))
        elif lo is not None and hi is not None and hi >= lo:
            missing.append((lo, hi - lo + 1))
        report.topics[topic] = TopicRecovery(
            topic=topic, recovered=int(got.size), first=int(got[0]) if got.size else -1,
            last=int(got[-1]) if got.size else -1, expected=expected, missing=missing)
