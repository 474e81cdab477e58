"""A small real MCAP log of DM vectors with influence functions (shared by replay/grid tests)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_dm_vector_log(path: Path, T: int = 1500, seed: int = 5):  # noqa: N803
    """16 actuators with Gaussian influence functions on a 12 px pupil; slowly drifting commands
    (predictable, so EOF must beat the hold). Returns ``(path, commands, IF, pupil)``."""
    from telemetry_tools.log.writer import write_log

    rng = np.random.default_rng(seed)
    a, ny = 16, 12
    yy, xx = np.mgrid[:ny, :ny] - (ny - 1) / 2
    pupil = np.hypot(yy, xx) <= ny / 2
    centres = np.stack(np.meshgrid(np.linspace(-4.5, 4.5, 4), np.linspace(-4.5, 4.5, 4)), -1)
    IF = np.exp(-((xx[None] - centres[..., 0].reshape(-1, 1, 1)) ** 2  # noqa: N806
                  + (yy[None] - centres[..., 1].reshape(-1, 1, 1)) ** 2) / 4.0)  # (a, ny, nx)
    t = np.arange(T)[:, None]
    cmds = (50 * np.sin(2 * np.pi * (t / 200 + rng.uniform(size=a)))).astype(np.float32)
    with write_log(path) as w:
        w.add_metadata("telemetry_tools", {"rate_hz": "1000", "units": "nm", "lag_frames": "2"})
        w.add_array_attachment("influence_functions.npy", IF.astype(np.float32))
        w.add_array_attachment("pupil_mask.npy", pupil)
        w.add_vector_channel("/pol/commands", a, units="nm")
        fr = np.arange(T)
        w.write("/pol/commands", fr, fr * 10**6, cmds)
    return path, cmds, IF, pupil
