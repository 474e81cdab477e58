"""Frozen-flow scenarios: the typed model, its defaults, metadata and loading."""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from telemetry_tools.errors import TTError
from telemetry_tools.optics import pupil
from telemetry_tools.optics.atmosphere import MOTIONS, WAVELENGTH_NM, Layer, resolve_r0
from telemetry_tools.quantities import check_rate_hz

if sys.version_info >= (3, 11):
    pass
else:  # pragma: no cover
    pass
from telemetry_tools.scenarios.loading import (
    _integer,
    _number,
    parse_scenario,
    read_scenario,
    unknown_key,
)

_TOP_KEYS = ("name", "description", "type", "diameter", "n_pix", "obstruction", "rate", "frames",
             "lag", "seed", "r0", "remove_modes", "motion", "noise", "layers")


_NOISE_KEYS = ("rms", "spectrum", "truth")


_LAYER_KEYS = ("r0", "weight", "L0", "speed", "direction", "altitude", "speed_schedule",
               "direction_schedule", "r0_schedule", "boil_time")


@dataclass(frozen=True)
class Noise:
    """Measurement noise added to the recorded stream (see :mod:`telemetry_tools.optics.noise`).

    Parameters
    ----------
    rms : float
        Expected RMS of one frame of noise over the valid points, nm (>= 0).
    spectrum : str
        ``"white"`` or ``"shack-hartmann"`` (power ~ 1/k^2).
    truth : bool
        Also record the noise-free frames as ``/truth/phase``.
    """

    rms: float = 0.0
    spectrum: str = "white"
    truth: bool = False

    def __post_init__(self) -> None:
        from telemetry_tools.optics.noise import NOISE_SPECTRA

        object.__setattr__(self, "rms", _number("noise rms", self.rms,
                                                "nm per sample per frame", minimum=0.0))
        if self.spectrum not in NOISE_SPECTRA:
            raise TTError(f"noise spectrum must be one of "
                          f"{', '.join(repr(x) for x in NOISE_SPECTRA)}, got {self.spectrum!r}")
        if not isinstance(self.truth, bool):
            raise TTError(f"noise truth must be true or false, got {self.truth!r}")


@dataclass(frozen=True)
class Scenario:
    """A simulated telemetry run: telescope, sampling, turbulence and seed.

    Parameters
    ----------
    layers : tuple of Layer
        Turbulent layers (at least one).
    name, description : str
        Labels recorded in the log.
    diameter : float
        Telescope diameter, m.
    n_pix : int
        Samples across the pupil.
    obstruction : float
        Central obstruction, fraction of the diameter, in [0, 1).
    rate : float
        Frame rate, Hz.
    frames : int
        Number of frames.
    lag : int
        Control lag in frames (recorded for replay; does not change the frames).
    seed : int
        Seed of every random draw.
    r0 : float, optional
        Total r0 (m at 500 nm) when layers carry weights.
    remove_modes : tuple of str
        Modes removed from every frame over the valid points (see ``pupil.MODE_NAMES``).
    motion : str
        How screens move between frames: ``"box"`` (default; statistics independent of the
        sub-pixel offset) or ``"bilinear"`` (legacy interpolation, cyclostationary at the
        pixel-crossing period; kept to reproduce earlier logs). See ``optics.atmosphere``.
    noise : Noise, optional
        Measurement noise on the recorded stream (and whether to record the truth).
    source_text : str, optional
        The TOML text this scenario was read from (recorded as provenance).
    """

    layers: tuple[Layer, ...] = ()
    name: str = "scenario"
    description: str = ""
    diameter: float = 10.0
    n_pix: int = 48
    obstruction: float = 0.0
    rate: float = 1000.0
    frames: int = 70_000
    lag: int = 2
    seed: int = 0
    r0: float | None = None
    remove_modes: tuple[str, ...] = pupil.PTT
    motion: str = "box"
    noise: Noise | None = None
    source_text: str | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for key in ("name", "description"):
            if not isinstance(getattr(self, key), str):
                raise TTError(f"{key} must be a string, got {getattr(self, key)!r}")
        set_(self, "diameter", _number("diameter", self.diameter, "m", positive=True))
        set_(self, "n_pix", _integer("n_pix", self.n_pix, "samples across the pupil", 2))
        set_(self, "obstruction", _number("obstruction", self.obstruction,
                                          "fraction of the diameter", minimum=0.0, below=1.0))
        set_(self, "rate", _number("rate", self.rate, "Hz", positive=True))
        set_(self, "frames", _integer("frames", self.frames, "frames", 1))
        check_rate_hz(self.rate, "rate", self.frames)
        set_(self, "lag", _integer("lag", self.lag, "frames", 1))
        set_(self, "seed", _integer("seed", self.seed, "integer", 0))
        if self.r0 is not None:
            set_(self, "r0", _number("r0", self.r0, "m at 500 nm", positive=True))
        modes = self.remove_modes
        if isinstance(modes, str) or not all(isinstance(m, str) for m in modes):
            raise TTError(f"remove_modes must be a list of mode names, got {modes!r}")
        for m in modes:
            if m not in pupil.MODE_NAMES:
                raise TTError(f"remove_modes: unknown mode {m!r}; choose from "
                              f"{', '.join(pupil.MODE_NAMES)}")
        set_(self, "remove_modes", tuple(modes))
        if self.motion not in MOTIONS:
            raise TTError(f"motion must be one of {', '.join(repr(m) for m in MOTIONS)} "
                          f"(\"bilinear\" is the legacy interpolation), got {self.motion!r}")
        if self.noise is not None and not isinstance(self.noise, Noise):
            raise TTError(f"noise must be a Noise, got {type(self.noise).__name__}")
        layers = (self.layers,) if isinstance(self.layers, Layer) else tuple(self.layers)
        if not layers:
            raise TTError("a scenario needs at least one [[layers]] table")
        for ly in layers:
            if not isinstance(ly, Layer):
                raise TTError(f"layers must be Layer objects, got {type(ly).__name__}")
        set_(self, "layers", layers)
        resolve_r0(layers, self.r0)
        duration = self.frames / self.rate
        for i, ly in enumerate(layers, start=1):
            if ly.schedule_end > duration:
                raise TTError(f"layer {i}: a schedule names t = {ly.schedule_end:g} s, after the "
                              f"run ends ({self.frames} frames at {self.rate:g} Hz = "
                              f"{duration:g} s); keep schedule times within the run")
            if (ly.speed_schedule is not None or ly.direction_schedule is not None) and \
                    self.motion != "box":
                raise TTError(f"layer {i}: speed and direction schedules need motion = \"box\"")
        check_memory(self)  # before the mask below, which alone is n_pix² bytes
        mask = pupil.circular_mask(self.n_pix, self.obstruction)
        if mask.sum() < len(self.remove_modes) + 1:
            raise TTError(f"n_pix = {self.n_pix} with obstruction = {self.obstruction:g} leaves "
                          f"{int(mask.sum())} valid points, too few; raise n_pix")

    @property
    def r0_layers(self) -> list[float]:
        """r0 of each layer, m at 500 nm."""
        return resolve_r0(self.layers, self.r0)

    @property
    def r0_total(self) -> float:
        """Combined r0, ``(sum r0_i^(-5/3))^(-3/5)``, m at 500 nm."""
        return float(sum(r ** (-5.0 / 3.0) for r in self.r0_layers) ** (-3.0 / 5.0))

    def replace(self, **changes: Any) -> Scenario:
        """A copy with some fields changed (validated again; the source text is dropped)."""
        changes.setdefault("source_text", None)
        return dataclasses.replace(self, **changes)

    def to_toml(self) -> str:
        """The scenario as TOML text that :func:`load_scenario` reads back to an equal Scenario."""
        def val(v: Any) -> str:
            if isinstance(v, bool):
                return "true" if v else "false"
            if isinstance(v, int):
                return str(v)
            if isinstance(v, float):
                if math.isinf(v):
                    return "inf" if v > 0 else "-inf"
                return repr(v)
            if isinstance(v, str):
                return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
            if isinstance(v, (tuple, list)):
                return "[" + ", ".join(val(x) for x in v) + "]"
            raise TypeError(type(v))

        lines = [f"name = {val(self.name)}", f"description = {val(self.description)}",
                 'type = "simulate"']
        for key in ("diameter", "n_pix", "obstruction", "rate", "frames", "lag", "seed"):
            lines.append(f"{key} = {val(getattr(self, key))}")
        if self.r0 is not None:
            lines.append(f"r0 = {val(self.r0)}")
        lines.append(f"remove_modes = {val(list(self.remove_modes))}")
        lines.append(f"motion = {val(self.motion)}")
        if self.noise is not None:
            lines += ["", "[noise]"] + [f"{k} = {val(getattr(self.noise, k))}"
                                        for k in _NOISE_KEYS]
        for ly in self.layers:
            lines += ["", "[[layers]]"]
            for key in _LAYER_KEYS:
                v = getattr(ly, key)
                if v is not None:
                    lines.append(f"{key} = {val(v)}")
        return "\n".join(lines) + "\n"


def load_scenario(path_or_text: str | os.PathLike[str]) -> Scenario:
    """Read and validate a ``type = "simulate"`` scenario from a TOML path or TOML text.

    Every problem (unknown key, wrong type, out-of-range value, bad TOML) raises
    :class:`~telemetry_tools.errors.TTError` with one line naming the key and its table.
    """
    text, label, _ = read_scenario(path_or_text)
    data = parse_scenario(text, label)
    if data.get("type", "simulate") == "bench":
        raise TTError(f'{label} is a bench scenario (type = "bench"); load it with '
                      f"telemetry_tools.sim.bench, or check scenario_type() first")
    for key in data:
        if key not in _TOP_KEYS:
            raise unknown_key(label, key, "the top level", _TOP_KEYS)
    raw_layers = data.get("layers")
    if raw_layers is None:
        raise TTError(f"{label}: no [[layers]] table; add at least one turbulent layer")
    if not isinstance(raw_layers, list) or not all(isinstance(t, dict) for t in raw_layers):
        raise TTError(f"{label}: layers must be an array of tables, written [[layers]]")
    layers = []
    for i, table in enumerate(raw_layers, start=1):
        for key in table:
            if key not in _LAYER_KEYS:
                raise unknown_key(label, key, f"[[layers]] #{i}", _LAYER_KEYS)
        try:
            layers.append(Layer(**table))
        except TTError as exc:
            raise TTError(f"{label}: [[layers]] #{i}: {exc}") from None
    kwargs = {k: v for k, v in data.items() if k not in ("layers", "type")}
    if "noise" in kwargs:
        table = kwargs["noise"]
        if not isinstance(table, dict):
            raise TTError(f"{label}: noise must be a table, written [noise]")
        for key in table:
            if key not in _NOISE_KEYS:
                raise unknown_key(label, key, "[noise]", _NOISE_KEYS)
        try:
            kwargs["noise"] = Noise(**table)
        except TTError as exc:
            raise TTError(f"{label}: [noise]: {exc}") from None
    if "remove_modes" in kwargs and isinstance(kwargs["remove_modes"], list):
        kwargs["remove_modes"] = tuple(kwargs["remove_modes"])
    try:
        return Scenario(layers=tuple(layers), source_text=text, **kwargs)
    except TTError as exc:
        raise TTError(f"{label}: {exc}") from None


def default_scenario_path() -> Path:
    """Path of the shipped default scenario (``sample_data/default.toml``)."""
    return Path(str(importlib.resources.files("telemetry_tools.sample_data").joinpath(
        "default.toml")))


# Working memory of :func:`simulate`, measured with tracemalloc (n_pix 32-192, winds along and
# across the grid): the yielded float32 block (4 bytes per pixel and frame) plus, per layer, the
# extruded screen and its kriging matrices (<= 1 430 bytes per pupil pixel at 30°; 1 500 here).
_SCREEN_BYTES_PER_PIXEL = 1500


_BASE_BYTES = 16 << 20


#: Frames per simulated block: at most 1 000, and at most ~64 MB of float32 frames.
_BLOCK_BYTES = 64 << 20


def block_frames(n_pix: int) -> int:
    """Frames per :func:`simulate` block for ``tt ingest`` (the frames do not depend on it)."""
    return int(max(1, min(1000, _BLOCK_BYTES // (4 * n_pix * n_pix))))


def memory_estimate(scenario: Scenario, block: int | None = None) -> int:
    """Bytes :func:`simulate` holds at once (block of frames + screens), from measured costs."""
    P = int(scenario.n_pix) ** 2
    block = block_frames(scenario.n_pix) if block is None else int(block)
    return int(P * (4 * block + _SCREEN_BYTES_PER_PIXEL * len(scenario.layers)) + _BASE_BYTES)


def available_memory() -> int | None:
    """Bytes of RAM available to a new allocation (Linux ``MemAvailable``), None if unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def _gb(n: float) -> str:
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{int(n):,} bytes"


def check_memory(scenario: Scenario) -> None:
    """One line instead of a MemoryError when the simulator cannot fit in available RAM."""
    need = memory_estimate(scenario)
    have = available_memory()
    if have is not None and need > have:
        raise TTError(f"n_pix = {scenario.n_pix} with {len(scenario.layers)} layer(s) needs about "
                      f"{_gb(need)} of memory to simulate but {_gb(have)} is available; lower "
                      "n_pix")


def log_bytes(scenario: Scenario) -> int:
    """Bytes of the frames of a simulated log before compression: frames × n_pix² × 4."""
    return int(scenario.frames) * int(scenario.n_pix) ** 2 * 4


def check_disk(scenario: Scenario, folder: str | os.PathLike[str], compression: str) -> None:
    """One line when the log cannot fit on the disk of ``folder`` (checked before any work).

    Maps compress poorly (zstd kept 70 % of 48×48 frames); allow a factor 2 for compressed logs so
    that only a log that cannot fit is refused.
    """
    import shutil

    raw = log_bytes(scenario)
    need = raw if compression == "none" else raw // 2
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return
    if need > free:
        raise TTError(f"the log needs at least {_gb(need)} ({scenario.frames:,} frames × "
                      f"{scenario.n_pix}² pixels × 4 bytes = {_gb(raw)} before compression) but "
                      f"{_gb(free)} is free on {folder}; lower frames or n_pix, or write elsewhere "
                      "with -o")


def scenario_metadata(scenario: Scenario) -> dict[str, str]:
    """Metadata strings for the log's ``telemetry_tools`` record (provenance included)."""
    text = scenario.source_text if scenario.source_text is not None else scenario.to_toml()
    return {
        "source": "simulate",
        "rate_hz": repr(float(scenario.rate)),
        "units": "nm",
        "wavelength_nm": f"{WAVELENGTH_NM:g}",
        "diameter_m": repr(float(scenario.diameter)),
        "lag_frames": str(scenario.lag),
        "n_pix": str(scenario.n_pix),
        "obstruction": repr(float(scenario.obstruction)),
        "seed": str(scenario.seed),
        "scenario_toml": text,
        "scenario_name": scenario.name,
        "frames": str(scenario.frames),
        "r0_m": repr(scenario.r0_total),
        "remove_modes": ",".join(scenario.remove_modes),
        "motion": scenario.motion,
        **({} if scenario.noise is None else {
            "noise_rms_nm": repr(scenario.noise.rms), "noise_spectrum": scenario.noise.spectrum,
            "truth_channel": "/truth/phase" if scenario.noise.truth else ""}),
    }


def describe(scenario: Scenario) -> Mapping[str, Any]:
    """A short JSON-friendly summary (for ``tt ingest --json`` and logs)."""
    return {"name": scenario.name, "frames": scenario.frames, "n_pix": scenario.n_pix,
            "rate_hz": scenario.rate, "diameter_m": scenario.diameter,
            "r0_m": scenario.r0_total, "layers": len(scenario.layers),
            "duration_s": scenario.frames / scenario.rate}
