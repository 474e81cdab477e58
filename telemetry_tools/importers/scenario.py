"""Frozen-flow scenarios into a log: simulate the phase screens and write them with the mask."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def ingest_scenario(path: Path, writer: Any, progress: Any, out: Path,
                    compression: str) -> dict[str, str]:
    """Simulate the frozen-flow scenario ``path`` into ``writer``; returns the metadata written.

    ``out`` and ``compression`` size the disk check made before the first frame; ``progress``:
    None, a callable ``f(k)`` or a Reporter.
    """
    import hashlib

    import numpy as np

    from telemetry_tools._version import __version__
    from telemetry_tools.log.schemas import schema_version
    from telemetry_tools.optics import pupil
    from telemetry_tools.progress import track
    from telemetry_tools.scenarios.frozen_flow import (
        block_frames,
        check_disk,
        load_scenario,
        scenario_metadata,
    )
    from telemetry_tools.sim import frozen_flow as sim_frozen_flow

    text = path.read_text(encoding="utf-8")
    sc = load_scenario(path)  # (refuses a scenario that cannot fit in memory)
    check_disk(sc, out.parent if str(out.parent) else ".", compression)
    meta = {str(k): str(v) for k, v in scenario_metadata(sc).items()}
    n_pix, rate, frames = int(sc.n_pix), float(sc.rate), int(sc.frames)
    meta.setdefault("schema_version", schema_version())
    meta.setdefault("units", "nm")
    meta.update({
        "source": "simulate", "scenario_toml": text, "seed": str(sc.seed),
        "source_file": path.name,
        "source_sha256": hashlib.sha256(text.encode("utf-8")).hexdigest(),
        "created_by": f"telemetry_tools {__version__}",
    })
    writer.add_metadata("telemetry_tools", meta)
    writer.add_image_channel("/wfs/phase", n_pix, n_pix, units=meta["units"],
                             frames_expected=frames)
    truth = sc.noise is not None and sc.noise.truth
    if truth:  # the noise-free frames, for scoring against what was there
        writer.add_image_channel("/truth/phase", n_pix, n_pix, units=meta["units"],
                                 frames_expected=frames)
    writer.add_array_attachment("pupil_mask.npy", pupil.circular_mask(n_pix, sc.obstruction))
    dt = 1e9 / rate
    done = 0
    with track(progress, frames, f"simulate {path.name}") as bar:
        for item in sim_frozen_flow.simulate(sc, block=block_frames(n_pix), truth=truth):
            block, clean = item if truth else (item, None)
            k = block.shape[0]
            fr = np.arange(done, done + k, dtype=np.int64)
            t_ns = np.round(fr * dt).astype(np.int64)
            writer.write("/wfs/phase", fr, t_ns, block)
            if truth:
                writer.write("/truth/phase", fr, t_ns, clean)
            done += k
            bar.update(k)
    return meta
