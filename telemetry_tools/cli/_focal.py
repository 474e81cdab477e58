"""Command-line options of the focal-plane metrics, shared by replay, grid and anneal."""

from __future__ import annotations

import argparse
from typing import Any


def add_focal_options(p: argparse.ArgumentParser, replay: bool = False) -> None:
    """``--metric``, ``--wavelength``, ``--pad``, ``--dark-zone`` (and ``--no-focal`` in replay)."""
    p.add_argument("--metric", choices=["rms", "strehl", "contrast"], default="rms",
                   help="score: median residual RMS (nm), long-exposure Strehl at --wavelength, "
                   "or mean raw contrast in --dark-zone behind a perfect coronagraph")
    p.add_argument("--wavelength", type=float, default=1650.0,
                   help="science wavelength (nm) of the focal-plane metrics")
    p.add_argument("--pad", type=float, default=4.0,
                   help="focal-plane samples per λ/D (zero padding of the pupil, >= 2)")
    p.add_argument("--dark-zone", default=None, metavar="INNER:OUTER",
                   help="dark-zone annulus in λ/D (default 3:10, shrunk to the control radius "
                   "the data can support, with a note)")
    if replay:
        p.add_argument("--no-focal", action="store_true",
                       help="skip the focal-plane and temporal metrics (RMS only)")
        p.add_argument("--figures", default=None, metavar="DIR",
                       help="write PNG figures (PSFs, coronagraphic images, contrast curves, "
                       "PSDs / rejection, RMS series) into DIR")


def focal_config(args: argparse.Namespace) -> Any:
    """A :class:`~telemetry_tools.playback.focal.FocalConfig` from the parsed options."""
    from telemetry_tools.optics.focal import parse_dark_zone
    from telemetry_tools.playback.focal import FocalConfig

    dz = parse_dark_zone(args.dark_zone) if args.dark_zone else None
    if not (args.wavelength > 0):
        from telemetry_tools.errors import TTError

        raise TTError(f"--wavelength must be a positive number of nm, got {args.wavelength}")
    return FocalConfig(wavelength_nm=float(args.wavelength), pad=float(args.pad), dark_zone=dz)
