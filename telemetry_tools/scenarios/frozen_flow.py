"""Frozen-flow scenarios: the typed model, its defaults, metadata and loading.

The model (pydantic v2, imported with this module and never by ``import telemetry_tools``) is the
one place for the fields, their defaults, units and ranges. To add a key, add one field here (and
one validator if it has a rule of its own); the TOML loader, the did-you-mean hint, ``to_toml`` and
the error lines follow from the field list.
"""

from __future__ import annotations

import importlib.resources
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, field_validator, model_validator

from telemetry_tools.errors import TTError
from telemetry_tools.optics import pupil
from telemetry_tools.optics.screens import MOTIONS
from telemetry_tools.optics.turbulence import WAVELENGTH_NM, resolve_r0
from telemetry_tools.quantities import check_rate_hz
from telemetry_tools.scenarios.fields import MODEL_CONFIG, Flag, Number, Text, Whole, field
from telemetry_tools.scenarios.loading import as_layers, build, parse_scenario, read_scenario

_Layers = Annotated[tuple, BeforeValidator(lambda v: as_layers(v, "[[layers]]"))]


def _top_name(key: str | None) -> str:
    return "the top level" if key is None else key


def _noise_name(key: str | None) -> str:
    return "[noise]" if key is None else f"noise.{key}"


class Noise(BaseModel):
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

    model_config = MODEL_CONFIG

    rms: Number = field(0.0, "nm per sample per frame", ge=0)
    spectrum: Text = field("white")
    truth: Flag = field(False)

    def __init__(self, **data: Any) -> None:
        from pydantic import ValidationError

        from telemetry_tools.scenarios.loading import model_error

        try:
            super().__init__(**data)
        except ValidationError as exc:
            raise model_error(exc, type(self), _noise_name) from None

    @field_validator("spectrum")
    @classmethod
    def _spectrum(cls, v: str) -> str:
        from telemetry_tools.optics.noise import NOISE_SPECTRA

        if v not in NOISE_SPECTRA:
            raise TTError(f"noise.spectrum must be one of "
                          f"{', '.join(repr(x) for x in NOISE_SPECTRA)}, got {v!r}")
        return v


def _as_noise(value: Any) -> Noise | None:
    """A ``[noise]`` table (or a Noise, or None) as a Noise; errors name the table's key."""
    if value is None or isinstance(value, Noise):
        return value
    if not isinstance(value, dict):
        raise TTError(f"noise must be a table, written [noise], got {value!r}")
    return Noise(**value)


_NoiseField = Annotated[Any, BeforeValidator(_as_noise)]


class Scenario(BaseModel):
    """A simulated telemetry run: telescope, sampling, turbulence and seed.

    Every field is also a TOML key of a ``type = "simulate"`` file (``rate_hz`` and
    ``pupil_pixels`` are accepted as aliases of ``rate`` and ``n_pix``, the bench's old spellings).
    Bad values raise :class:`~telemetry_tools.errors.TTError` with one line naming the key.

    Parameters
    ----------
    layers : tuple of Layer
        Turbulent layers (at least one; TOML ``[[layers]]`` tables).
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
        Measurement noise on the recorded stream (TOML ``[noise]``; and whether to record the
        truth).
    source_text : str, optional
        The TOML text this scenario was read from (recorded as provenance; not compared).
    """

    model_config = MODEL_CONFIG

    layers: _Layers = field(())
    name: Text = field("scenario")
    description: Text = field("")
    diameter: Number = field(10.0, "m", gt=0)
    n_pix: Whole = field(48, "samples across the pupil", aliases=("pupil_pixels",), ge=2)
    obstruction: Number = field(0.0, "fraction of the diameter", ge=0, lt=1)
    rate: Number = field(1000.0, "Hz", aliases=("rate_hz",), gt=0)
    frames: Whole = field(70_000, "frames", ge=1)
    lag: Whole = field(2, "frames", ge=1)
    seed: Whole = field(0, "integer", ge=0)
    r0: Number | None = field(None, "m at 500 nm", gt=0)
    remove_modes: tuple[str, ...] = field(pupil.PTT)
    motion: Text = field("box")
    noise: _NoiseField = field(None)
    source_text: str | None = field(None, internal=True, repr=False)

    def __init__(self, **data: Any) -> None:
        from pydantic import ValidationError

        from telemetry_tools.scenarios.loading import model_error

        try:
            super().__init__(**data)
        except ValidationError as exc:
            raise model_error(exc, type(self), _top_name) from None

    @field_validator("remove_modes", mode="before")
    @classmethod
    def _modes(cls, modes: Any) -> tuple[str, ...]:
        if isinstance(modes, str) or not isinstance(modes, (list, tuple)) or \
                not all(isinstance(m, str) for m in modes):
            raise TTError(f"remove_modes must be a list of mode names, got {modes!r}")
        for m in modes:
            if m not in pupil.MODE_NAMES:
                raise TTError(f"remove_modes: unknown mode {m!r}; choose from "
                              f"{', '.join(pupil.MODE_NAMES)}")
        return tuple(modes)

    @field_validator("motion")
    @classmethod
    def _motion(cls, v: str) -> str:
        if v not in MOTIONS:
            raise TTError(f"motion must be one of {', '.join(repr(m) for m in MOTIONS)} "
                          f"(\"bilinear\" is the legacy interpolation), got {v!r}")
        return v

    @model_validator(mode="after")
    def _turbulence(self) -> Scenario:
        if not self.layers:
            raise TTError("a scenario needs at least one [[layers]] table")
        resolve_r0(self.layers, self.r0)
        duration = self.frames / self.rate
        for i, ly in enumerate(self.layers, start=1):
            if ly.schedule_end > duration:
                raise TTError(f"[[layers]] #{i}: a schedule names t = {ly.schedule_end:g} s, "
                              f"after the run ends ({self.frames} frames at {self.rate:g} Hz = "
                              f"{duration:g} s); keep schedule times within the run")
            if (ly.speed_schedule is not None or ly.direction_schedule is not None) and \
                    self.motion != "box":
                raise TTError(f"[[layers]] #{i}: speed and direction schedules need "
                              f"motion = \"box\"")
        return self

    @model_validator(mode="after")
    def _resources(self) -> Scenario:
        check_rate_hz(self.rate, "rate", self.frames)
        check_memory(self)  # before the mask below, which alone is n_pix² bytes
        mask = pupil.circular_mask(self.n_pix, self.obstruction)
        if mask.sum() < len(self.remove_modes) + 1:
            raise TTError(f"n_pix = {self.n_pix} with obstruction = {self.obstruction:g} leaves "
                          f"{int(mask.sum())} valid points, too few; raise n_pix")
        return self

    def _key(self) -> tuple:
        return tuple(getattr(self, k) for k in type(self).model_fields if k != "source_text")

    def __eq__(self, other: object) -> bool:
        # the source text is provenance: a scenario read back from to_toml() is the same one
        if type(other) is not type(self):
            return NotImplemented
        return self._key() == other._key()  # type: ignore[attr-defined]

    def __hash__(self) -> int:
        return hash(self._key())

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
        return type(self)(**{**{k: getattr(self, k) for k in type(self).model_fields}, **changes})

    def to_toml(self) -> str:
        """The scenario as TOML text that :func:`load_scenario` reads back to an equal Scenario."""
        lines = [f"name = {_toml(self.name)}", f"description = {_toml(self.description)}",
                 'type = "simulate"']
        for key in type(self).model_fields:
            v = getattr(self, key)
            if key in ("name", "description", "layers", "noise", "source_text") or v is None:
                continue
            lines.append(f"{key} = {_toml(list(v) if isinstance(v, tuple) else v)}")
        if self.noise is not None:
            lines += ["", "[noise]"] + [f"{k} = {_toml(getattr(self.noise, k))}"
                                        for k in type(self.noise).model_fields]
        for ly in self.layers:
            lines += ["", "[[layers]]"]
            for key in LAYER_KEYS:
                v = getattr(ly, key)
                if v is not None:
                    lines.append(f"{key} = {_toml(v)}")
        return "\n".join(lines) + "\n"


LAYER_KEYS = ("r0", "weight", "L0", "speed", "direction", "altitude", "speed_schedule",
              "direction_schedule", "r0_schedule", "boil_time")


def _toml(v: Any) -> str:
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
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    raise TypeError(type(v))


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
    if "layers" not in data:
        raise TTError(f"{label}: no [[layers]] table; add at least one turbulent layer")
    data.pop("type", None)
    if "source_text" in data:  # not a TOML key
        raise TTError(f"{label}: unknown key 'source_text' in the top level")
    try:
        return build(Scenario, {**data, "source_text": text}, _top_name)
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
