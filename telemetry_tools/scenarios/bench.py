"""Bench (closed-loop) scenarios: the typed model (keys, defaults, ranges) and loading.

The model is flat (``sc.coupling``, ``sc.latency``) because the simulator and ``replace`` use it
that way; each field names the TOML table it lives in (``section``), so the file layout, the
allowed keys of every table and the did-you-mean hints all come from this one field list.
"""

from __future__ import annotations

import difflib
import os
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, field_validator, model_validator

from telemetry_tools.errors import TTError
from telemetry_tools.quantities import check_rate_hz
from telemetry_tools.scenarios.fields import MODEL_CONFIG, Flag, Number, Text, Whole, field
from telemetry_tools.scenarios.loading import (
    allowed_keys,
    as_layers,
    build,
    parse_scenario,
    read_scenario,
    unknown_key_error,
)

_Layers = Annotated[tuple, BeforeValidator(lambda v: as_layers(v, "[[atmosphere.layers]]"))]


def _one_layer() -> tuple:
    from telemetry_tools.optics.turbulence import Layer

    return (Layer(),)  # takes the whole atmosphere.r0


class BenchScenario(BaseModel):
    """A ``type = "bench"`` scenario (see ``sample_data/bench_seal.toml`` for the keys).

    ``rate`` and ``n_pix`` are spelled as in frozen-flow scenarios; ``rate_hz`` and
    ``[dm] pupil_pixels`` (the earlier bench spellings) are accepted as aliases.
    """

    model_config = MODEL_CONFIG

    # top level
    name: Text = field("bench")
    seed: Whole = field(1, "integer", ge=0)
    frames: Whole = field(70_000, "frames", ge=1)
    rate: Number = field(1000.0, "Hz", aliases=("rate_hz",), gt=0)
    description: Text = field("")
    # [atmosphere]
    r0: Number = field(0.1, "m at 500 nm", section="atmosphere", gt=0)
    diameter: Number = field(10.0, "m", section="atmosphere", gt=0)
    opd_scale: Number = field(0.1, "OPD scale into the DM's linear range", section="atmosphere",
                              gt=0)
    remove_ptt: Flag = field(True, section="atmosphere")
    layers: _Layers = field(_one_layer, section="atmosphere")
    # [dm]
    actuators: Whole = field(24, "across the pupil", section="dm", ge=2)
    coupling: Number = field(0.2, "influence at the neighbouring actuator; a MEMS is 0.15-0.3",
                             section="dm", gt=0, lt=1)
    n_pix: Whole = field(48, "pupil samples across, >= dm.actuators", section="dm",
                         aliases=("pupil_pixels",), ge=2)
    # [wfs]
    subapertures: Whole = field(20, "across the pupil", section="wfs", ge=2)
    min_illumination: Number = field(0.5, "fraction of a sub-aperture inside the pupil",
                                     section="wfs", ge=0, le=1)
    noise_nm: Number = field(1.0, "nm RMS per slope", section="wfs", ge=0)
    # [control]
    gain: Number = field(0.2, section="control", ge=0)
    leak: Number = field(0.0, section="control", ge=0, le=1)
    latency: Number = field(2.0, "frames", section="control", ge=1, le=20)
    regularisation: Number = field(1e-3, "fraction of the largest eigenvalue of D^T D",
                                   section="control", ge=0)
    # [record]
    truth_phase: Flag = field(False, section="record")
    drop_frames: tuple = field((), "[first, count] pairs", section="record")
    drop_rate: Number = field(0.0, "fraction of frames", section="record", ge=0, lt=1)
    block: Whole = field(4096, "frames", section="record", ge=1)
    # provenance, not TOML keys
    toml_text: str = field("", internal=True, repr=False)
    source_file: str = field("", internal=True)

    def __init__(self, **data: Any) -> None:
        from pydantic import ValidationError

        from telemetry_tools.scenarios.loading import model_error

        try:
            super().__init__(**data)
        except ValidationError as exc:
            raise model_error(exc, type(self), _key_name) from None

    @field_validator("drop_frames", mode="before")
    @classmethod
    def _drops(cls, value: Any) -> tuple:
        items = value if isinstance(value, (list, tuple)) else [value]
        for item in items:
            if (not isinstance(item, (list, tuple)) or len(item) != 2
                    or not all(isinstance(v, int) and not isinstance(v, bool) for v in item)
                    or item[0] < 0 or item[1] < 1):
                raise TTError(f"bench scenario key record.drop_frames must be a list of [first, "
                              f"count] pairs of whole numbers (first >= 0, count >= 1), got "
                              f"{item!r}")
        return tuple(tuple(x) for x in items)

    @model_validator(mode="after")
    def _geometry(self) -> BenchScenario:
        if self.n_pix < self.actuators:
            raise TTError(f"bench scenario key dm.n_pix ({self.n_pix}) must be >= "
                          f"dm.actuators ({self.actuators})")
        if not self.layers:
            raise TTError("bench scenario needs at least one [[atmosphere.layers]] table")
        return self

    @model_validator(mode="after")
    def _rate(self) -> BenchScenario:
        check_rate_hz(self.rate, "bench scenario key rate", self.frames)
        return self

    @property
    def rate_hz(self) -> float:
        """Deprecated spelling of :attr:`rate` (Hz)."""
        return self.rate

    @property
    def pupil_pixels(self) -> int:
        """Deprecated spelling of :attr:`n_pix`."""
        return self.n_pix

    def replace(self, **changes: Any) -> BenchScenario:
        """A copy with some fields changed (validated again)."""
        return type(self)(**{**{k: getattr(self, k) for k in type(self).model_fields}, **changes})


SECTIONS = ("", "atmosphere", "dm", "wfs", "control", "record")


def _section(name: str) -> str:
    return (BenchScenario.model_fields[name].json_schema_extra or {}).get("section", "")


def _key_name(name: str | None) -> str:
    if name is None:
        return "the arguments"
    sec = _section(name)
    return f"bench scenario key {sec + '.' if sec else ''}{name}"


def section_keys(section: str) -> tuple[str, ...]:
    """The keys a table of a bench file accepts (``""``: the top level, with ``type``)."""
    keys = tuple(k for k in allowed_keys(BenchScenario)
                 if _section(_field_of(k)) == section)
    return ("type", *keys) if section == "" else keys


def _field_of(key: str) -> str:
    for name, info in BenchScenario.model_fields.items():
        if key == name or key in getattr(info.validation_alias, "choices", ()):
            return name
    return key


def load_bench_scenario(source: str | os.PathLike[str]) -> BenchScenario:
    """Parse and validate a bench scenario from a TOML path or TOML text.

    Unknown keys, wrong types and out-of-range values raise TTError naming the key.
    """
    text, label, path = read_scenario(source)
    doc = parse_scenario(text, label)
    if doc.get("type", "simulate") != "bench":
        raise TTError(f"scenario type is {doc.get('type', 'simulate')!r}, not 'bench'; this "
                      'loader reads type = "bench" scenarios')
    flat: dict[str, Any] = {}
    tables = {"": {k: v for k, v in doc.items() if not isinstance(v, dict)},
              **{k: v for k, v in doc.items() if isinstance(v, dict)}}
    for section, table in tables.items():
        if section not in SECTIONS:
            near = difflib.get_close_matches(section, SECTIONS[1:], n=1)
            hint = f" (did you mean [{near[0]}]?)" if near else ""
            raise TTError(f"{label}: unknown table [{section}] in the bench scenario{hint}; known "
                          f"tables: {', '.join(SECTIONS[1:])}")
        allowed = section_keys(section)
        for key, value in table.items():
            if key not in allowed:
                where = f"[{section}]" if section else "the top level"
                raise TTError(f"{label}: {unknown_key_error(key, where, allowed)}")
            if key != "type":
                flat[key] = value
    try:
        return build(BenchScenario, {**flat, "toml_text": text, "source_file": path or ""},
                     _key_name)
    except TTError as exc:
        raise TTError(f"{label}: {exc}") from None


def default_bench_path() -> Path:
    """The shipped SEAL-like bench scenario, ``sample_data/bench_seal.toml``."""
    from importlib import resources

    return Path(str(resources.files("telemetry_tools.sample_data") / "bench_seal.toml"))
