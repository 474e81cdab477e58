"""``tt info``: what a telemetry log holds (channels, frames, rate, gaps, provenance)."""

from __future__ import annotations

import argparse
import json
from typing import Any

from telemetry_tools.cli import HelpFormatter, add_common


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "info", help="describe an MCAP telemetry log",
        description="Print a log's channels (kind, shape, units, frame count and range, gaps), "
        "duration, frame rate, provenance (scenario and seed, or source file and SHA-256) and "
        "attachments. Every chunk and CRC is checked unless --no-verify is given; a damaged log "
        "is reported with the `tt recover` command that rescues it.",
        formatter_class=HelpFormatter)
    p.add_argument("log", nargs="?", default="telemetry.mcap", help="MCAP log")
    p.add_argument("--no-verify", action="store_true",
                   help="skip the full integrity check (read the summary only)")
    add_common(p, json_flag=True, force=False)
    p.set_defaults(run=run)


def describe(reader: Any) -> dict[str, Any]:
    """Everything ``tt info`` shows, as a JSON-ready dict."""
    meta = reader.metadata
    tt = meta.get("telemetry_tools", {})
    rate = reader.rate_hz
    channels = {}
    for topic, info in reader.channels.items():
        # ends=True: frames missing before the first / after the last frame of the run count too
        gaps = reader.gaps(topic, ends=True) if info.kind in ("image", "vector") else []
        span = info.last_frame - info.first_frame + 1 if info.count else 0
        channels[topic] = {
            "kind": info.kind, "shape": list(info.shape), "units": info.units,
            "schema": info.schema, "frames": info.count, "first_frame": info.first_frame,
            "last_frame": info.last_frame,
            "duration_s": span / rate if rate and span else None,
            "gaps": [list(g) for g in gaps], "missing_frames": sum(n for _, n in gaps),
            "frames_expected": info.frames_expected,
            "missing_at_end": (gaps[-1][1] if gaps and gaps[-1][0] == info.last_frame + 1
                               else 0),
        }
    compression = sorted({ci.compression or "none" for ci in reader.chunk_indexes})
    provenance = {k: tt[k] for k in ("source", "source_file", "source_sha256", "seed",
                                     "created_by", "schema_version") if tt.get(k)}
    params = {k: tt[k] for k in ("rate_hz", "units", "units_converted_from", "wavelength_nm",
                                 "diameter_m", "lag_frames", "n_pix", "obstruction") if tt.get(k)}
    frames = max((c["frames"] for c in channels.values()), default=0)
    durations = [c["duration_s"] for c in channels.values() if c["duration_s"]]
    return {
        "pupil": pupil_info(reader),
        "path": str(reader.path), "bytes": reader.size, "chunks": len(reader.chunk_indexes),
        "compression": compression, "rate_hz": rate, "frames": frames,
        "duration_s": max(durations) if durations else None,
        "units": tt.get("units", ""), "parameters": params, "provenance": provenance,
        "scenario_toml": tt.get("scenario_toml", ""),
        "channels": channels,
        "attachments": {a.name: {"media_type": a.media_type, "bytes": a.data_size}
                        for a in reader.attachment_indexes},
        "metadata_records": sorted(meta),
        # what no checksum vouches for (other writers' files): damage there cannot be detected
        "chunks_without_crc": len(getattr(reader, "unchecked_chunks", ())),
        "metadata_checked": bool(getattr(reader, "metadata_checked", False)),
    }


def pupil_info(reader: Any) -> dict[str, Any] | None:
    """The points replay scores on and how they were chosen (None when the log has neither a
    pupil mask nor influence functions: maps are then scored on every point)."""
    from telemetry_tools.playback.telemetry import dm_pupil

    names = reader.attachment_names
    if "influence_functions.npy" in names:
        return dm_pupil(reader, reader.array_attachment("influence_functions.npy"))[1]
    if "pupil_mask.npy" in names:
        pm = reader.array_attachment("pupil_mask.npy").astype(bool)
        return {"source": "pupil_mask.npy", "points": int(pm.sum()), "grid_points": int(pm.size)}
    return None


def _gaps_text(gaps: list[list[int]]) -> str:
    if not gaps:
        return "none"
    missing = sum(n for _, n in gaps)
    first = ", ".join(f"{a}" if n == 1 else f"{a}-{a + n - 1}" for a, n in gaps[:3])
    more = ", ..." if len(gaps) > 3 else ""
    return f"{missing} missing in {len(gaps)} ({first}{more})"


def format_info(d: dict[str, Any], verified: bool | None) -> str:
    """The readable table."""
    lines = []
    check = {True: "all chunks and CRCs verified", False: "not verified (--no-verify)",
             None: ""}[verified]
    lines.append(f"{d['path']}: {d['bytes'] / 1e6:,.1f} MB, {d['chunks']} chunks "
                 f"({'/'.join(d['compression']) or 'empty'}); {check}")
    rate = f"{d['rate_hz']:g} Hz" if d["rate_hz"] else "unknown"
    dur = f"{d['duration_s']:.3f} s" if d["duration_s"] else "-"
    p = d["parameters"]
    conv = f" (converted from {p['units_converted_from']})" if p.get("units_converted_from") else ""
    lines.append(f"  frames {d['frames']:,}   rate {rate}   duration {dur}   units "
                 f"{d['units'] or '-'}{conv}")
    extra = [f"{label} {p[k]}{unit}" for k, label, unit in (
        ("lag_frames", "lag", " frames"), ("diameter_m", "D", " m"), ("n_pix", "pupil", " px"),
        ("obstruction", "obstruction", ""), ("wavelength_nm", "wavelength", " nm")) if k in p]
    if extra:
        lines.append("  " + "   ".join(extra))
    pu = d.get("pupil")
    if pu:
        lines.append(f"  pupil: {pu['points']:,} of {pu['grid_points']:,} points, {pu['source']}")
    prov = d["provenance"]
    if prov:
        src = prov.get("source", "?")
        what = prov.get("source_file", "")
        seed = f", seed {prov['seed']}" if prov.get("seed") else ""
        sha = f", sha256 {prov['source_sha256'][:16]}..." if prov.get("source_sha256") else ""
        lines.append(f"  provenance: {src} {what}{seed}{sha}; {prov.get('created_by', '')}, "
                     f"schema v{prov.get('schema_version', '?')}")
    header = ("channel", "kind", "shape", "units", "frames", "first", "last", "gaps")
    rows = [header]
    for topic, c in d["channels"].items():
        rows.append((topic, c["kind"], "x".join(map(str, c["shape"])) or "-", c["units"] or "-",
                     f"{c['frames']:,}", str(c["first_frame"]), str(c["last_frame"]),
                     _gaps_text(c["gaps"])))
    widths = [max(len(r[i]) for r in rows) for i in range(len(header))]
    lines.append("")
    for r in rows:
        lines.append("  " + "  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip())
    if d["attachments"]:
        from telemetry_tools.log.checkpoints import checkpoint_frame

        # The bench's emulator checkpoints (one per block) in one line of their own.
        ckpt = {n: a for n, a in d["attachments"].items() if checkpoint_frame(n) is not None}
        lines.append("")
        lines.append("  attachments: " + ", ".join(
            f"{n} ({a['bytes']:,} B)" for n, a in d["attachments"].items() if n not in ckpt))
        if ckpt:
            fr = sorted(checkpoint_frame(n) for n in ckpt)
            lines.append(f"  emulator checkpoints: {len(fr)} at frames {fr[0]:,} … {fr[-1]:,} "
                         f"({sum(a['bytes'] for a in ckpt.values()):,} B; the closed-loop "
                         "check starts from them)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from telemetry_tools.log.reader import LogReader
    from telemetry_tools.progress import Progress

    with LogReader(args.log) as reader:
        verified = None
        if not args.no_verify:
            with Progress(len(reader.chunk_indexes), "verify", quiet=args.quiet,
                          unit="chunks") as bar:
                reader.verify(progress=bar)
            verified = True
        else:
            verified = False
        d = describe(reader)
    d["verified"] = verified
    if args.json:
        print(json.dumps(d))
    else:
        print(format_info(d, verified))
    return 0
