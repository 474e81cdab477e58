"""The Python API in a notebook: frames built with numpy, replayed and gridded, no file.

Run it as a script (``python examples/api_notebook.py [--quick] [--png PATH]``) or open it as a
notebook (VS Code, Jupyter with jupytext: every ``# %%`` is a cell). ``--quick`` (or the
environment variable ``TT_EXAMPLE_QUICK=1``) uses a small pupil and few frames, as CI does;
the heat map goes to ``--png`` (or ``TT_EXAMPLE_PNG``), default ``api_heatmap.png``.
"""

# %% Settings: small and quick in CI, closer to the paper otherwise
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

import telemetry_tools as tt
from telemetry_tools.optics.atmosphere import FrozenFlow
from telemetry_tools.optics.pupil import circular_mask, mode_basis, remove_modes
from telemetry_tools.optics.turbulence import Layer

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--quick", action="store_true", help="small data (as CI runs it)")
ap.add_argument("--png", default=os.environ.get("TT_EXAMPLE_PNG", "api_heatmap.png"),
                help="where the heat map goes")
args, _unknown = ap.parse_known_args(sys.argv[1:] if __name__ == "__main__" else [])
quick = args.quick or os.environ.get("TT_EXAMPLE_QUICK") == "1"
n_pix, frames = (8, 8000) if quick else (16, 40000)
rate, lag = 1000.0, 2

# %% Frames with numpy: one 10 m/s frozen-flow layer, D/r0 = 67, on a circular pupil
# (phase in rad at 500 nm -> OPD in nm; piston, tip and tilt removed as a woofer would)
flow = FrozenFlow(Layer(r0=0.15, speed=10.0, direction=30.0), diameter=10.0, n_pix=n_pix,
                  rate=rate, seed=3)
mask = circular_mask(n_pix)
opd = flow.step(frames) * (500.0 / (2 * np.pi))           # (T, ny, nx) nm
opd[:, mask] = remove_modes(opd[:, mask], mode_basis(mask))
opd[:, ~mask] = 0.0
print(f"{frames} frames of {n_pix} x {n_pix} px, {mask.sum()} pupil points, "
      f"{opd[:, mask].std():.1f} nm RMS")

# %% Telemetry from the array (no file): rate, units and lag stated, the mask given
tel = tt.Telemetry.from_array(opd, mask=mask, rate=rate, units="nm", lag=lag)
print("assumed:", tel.warnings or "nothing")

# %% One replay: EOF against no prediction and an integrator
res = tt.replay(tel, l=3 * frames // 4, n=2, focal=False)
for name, s in res.summary().items():
    print(f"{name:14s} median {s['median_rms_nm']:7.2f} nm   p90 {s['p90_rms_nm']:7.2f} nm")

# %% A grid over l x n in one streaming pass, as a DataFrame
ls = [frames // 4, frames // 2, 3 * frames // 4]
g = tt.grid(tel, l=ls, n=range(1, 4))
print(g.to_pandas()[["l", "n", "median_nm", "hold_nm"]].to_string(index=False))
print("optimum:", g.optimum)

# %% The heat map (in a notebook it shows inline; here it is saved)
import matplotlib  # noqa: E402

if __name__ == "__main__":
    matplotlib.use("Agg")
ax = g.plot()
ax.figure.savefig(args.png, dpi=100)
print(f"heat map: {args.png}")
