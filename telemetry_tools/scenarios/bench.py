"""Bench (closed-loop) scenarios: keys, defaults, validation and loading."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from telemetry_tools.errors import TTError

_SECTIONS: dict[str, dict[str, tuple[type | tuple[type, ...], Any]]] = {
    "": {"type": (str, "bench"), "name": (str, "bench"), "seed": (int, 1),
         "frames": (int, 70_000), "rate_hz": ((int, float), 1000.0),
         "description": (str, "")},
    "atmosphere": {"r0": ((int, float), 0.1), "diameter": ((int, float), 10.0),
                   "opd_scale": ((int, float), 0.1), "remove_ptt": (bool, True),
                   "layers": (list, None)},
    "layer": {"r0": ((int, float), None), "weight": ((int, float), None),
              "L0": ((int, float), math.inf), "speed": ((int, float), 10.0),
              "direction": ((int, float), 0.0), "altitude": ((int, float), 0.0)},
    "dm": {"actuators": (int, 24), "coupling": ((int, float), 0.2),
           "pupil_pixels": (int, 48)},
    "wfs": {"subapertures": (int, 20), "min_illumination": ((int, float), 0.5),
            "noise_nm": ((int, float), 1.0)},
    "control": {"gain": ((int, float), 0.2), "leak": ((int, float), 0.0),
                "latency": ((int, float), 2.0), "regularisation": ((int, float), 1e-3)},
    "record": {"truth_phase": (bool, False), "drop_frames": (list, []),
               "drop_rate": ((int, float), 0.0), "block": (int, 4096)},
}


@dataclass(frozen=True)
class BenchScenario:
    """A parsed ``type = "bench"`` scenario (see ``sample_data/bench_seal.toml`` for the keys)."""

    name: str = "bench"
    seed: int = 1
    frames: int = 70_000
    rate_hz: float = 1000.0
    r0: float = 0.1
    diameter: float = 10.0
    opd_scale: float = 0.1
    remove_ptt: bool = True
    layers: tuple = ()
    actuators: int = 24
    coupling: float = 0.2
    pupil_pixels: int = 48
    subapertures: int = 20
    min_illumination: float = 0.5
    noise_nm: float = 1.0
    gain: float = 0.2
    leak: float = 0.0
    latency: float = 2.0
    regularisation: float = 1e-3
    truth_phase: bool = False
    drop_frames: tuple = ()
    drop_rate: float = 0.0
    block: int = 4096
    description: str = ""
    toml_text: str = field(default="", repr=False)
    source_file: str = ""

    def replace(self, **changes: Any) -> BenchScenario:
        """A copy with some fields changed (validated again)."""
        import dataclasses

        new = dataclasses.replace(self, **changes)
        _validate(new)
        return new


def _check_type(section: str, key: str, value: Any, types) -> None:
    where = f"{section}.{key}" if section else key
    if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise TTError(f"bench scenario key {where} must be a number, got {value!r}")
    if not isinstance(value, types):
        want = types.__name__ if isinstance(types, type) else " or ".join(t.__name__ for t in types)
        raise TTError(f"bench scenario key {where} must be {want}, got {value!r}")


def _table(doc: dict, section: str, label: str) -> dict:
    from telemetry_tools.scenarios.loading import unknown_key

    allowed = _SECTIONS[section]
    for key, value in doc.items():
        if key not in allowed:
            where = f"[{section}]" if section else "the top level"
            raise unknown_key(label, key, where, tuple(sorted(allowed)))
        _check_type(section, key, value, allowed[key][0])
    return {k: doc.get(k, d) for k, (_, d) in allowed.items()}


def _validate(sc: BenchScenario) -> None:
    def pos(name, v, allow_zero=False):
        ok = math.isfinite(v) and (v >= 0 if allow_zero else v > 0)
        if not ok:
            raise TTError(f"bench scenario key {name} must be "
                          f"{'>= 0' if allow_zero else '> 0'}, got {v!r}")

    if sc.frames < 1:
        raise TTError(f"bench scenario key frames must be >= 1, got {sc.frames}")
    if sc.seed < 0:
        raise TTError(f"bench scenario key seed must be >= 0, got {sc.seed}")
    pos("rate_hz", sc.rate_hz)
    from telemetry_tools.quantities import check_rate_hz

    check_rate_hz(sc.rate_hz, "bench scenario key rate_hz", sc.frames)
    pos("atmosphere.r0", sc.r0)
    pos("atmosphere.diameter", sc.diameter)
    pos("atmosphere.opd_scale", sc.opd_scale)
    pos("wfs.noise_nm", sc.noise_nm, allow_zero=True)
    pos("control.gain", sc.gain, allow_zero=True)
    pos("control.regularisation", sc.regularisation, allow_zero=True)
    if not 0.0 < sc.coupling < 1.0:
        raise TTError(f"bench scenario key dm.coupling must be between 0 and 1 (a MEMS is "
                      f"0.15-0.3), got {sc.coupling}")
    if sc.actuators < 2 or sc.subapertures < 2:
        raise TTError(f"bench scenario keys dm.actuators and wfs.subapertures must be >= 2, got "
                      f"{sc.actuators} and {sc.subapertures}")
    if sc.pupil_pixels < sc.actuators:
        raise TTError(f"bench scenario key dm.pupil_pixels ({sc.pupil_pixels}) must be >= "
                      f"dm.actuators ({sc.actuators})")
    if not 0.0 <= sc.leak <= 1.0:
        raise TTError(f"bench scenario key control.leak must be in [0, 1], got {sc.leak}")
    if not (math.isfinite(sc.latency) and 1.0 <= sc.latency <= 20.0):
        raise TTError(f"bench scenario key control.latency must be between 1 and 20 frames, got "
                      f"{sc.latency}")
    if not 0.0 <= sc.drop_rate < 1.0:
        raise TTError(f"bench scenario key record.drop_rate must be in [0, 1), got "
                      f"{sc.drop_rate}")
    if sc.block < 1:
        raise TTError(f"bench scenario key record.block must be >= 1, got {sc.block}")
    for item in sc.drop_frames:
        if (not isinstance(item, (list, tuple)) or len(item) != 2
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in item)
                or item[0] < 0 or item[1] < 1):
            raise TTError(f"bench scenario key record.drop_frames must be a list of [first, count] "
                          f"pairs of whole numbers (first >= 0, count >= 1), got {item!r}")
    if not sc.layers:
        raise TTError("bench scenario needs at least one [[atmosphere.layers]] table")


def load_bench_scenario(source: str | os.PathLike[str]) -> BenchScenario:
    """Parse and validate a bench scenario from a TOML path or TOML text.

    Unknown keys, wrong types and out-of-range values raise TTError naming the key.
    """
    from telemetry_tools.scenarios.loading import parse_scenario, read_scenario

    text, label, path = read_scenario(source)
    doc = parse_scenario(text, label)
    top = {k: v for k, v in doc.items() if not isinstance(v, dict)}
    for k, v in doc.items():
        if isinstance(v, dict) and (k not in _SECTIONS or k in ("layer", "")):
            raise TTError(f"unknown table [{k}] in the bench scenario; known tables: atmosphere, "
                          "dm, wfs, control, record")
    head = _table(top, "", label)
    if head["type"] != "bench":
        raise TTError(f"scenario type is {head['type']!r}, not 'bench'; this loader reads "
                      "type = \"bench\" scenarios")
    atm = _table(doc.get("atmosphere", {}), "atmosphere", label)
    dm = _table(doc.get("dm", {}), "dm", label)
    wfs = _table(doc.get("wfs", {}), "wfs", label)
    ctl = _table(doc.get("control", {}), "control", label)
    rec = _table(doc.get("record", {}), "record", label)
    from telemetry_tools.optics.atmosphere import Layer

    layers_doc = atm["layers"] if atm["layers"] is not None else [{}]
    layers = []
    for i, ly in enumerate(layers_doc):
        if not isinstance(ly, dict):
            raise TTError(f"bench scenario atmosphere.layers[{i}] must be a table")
        vals = _table(ly, "layer", label)
        layers.append(Layer(**vals))
    sc = BenchScenario(
        name=head["name"], seed=head["seed"], frames=head["frames"],
        rate_hz=float(head["rate_hz"]), description=head["description"],
        r0=float(atm["r0"]),
        diameter=float(atm["diameter"]), opd_scale=float(atm["opd_scale"]),
        remove_ptt=atm["remove_ptt"], layers=tuple(layers),
        actuators=dm["actuators"], coupling=float(dm["coupling"]),
        pupil_pixels=dm["pupil_pixels"], subapertures=wfs["subapertures"],
        min_illumination=float(wfs["min_illumination"]), noise_nm=float(wfs["noise_nm"]),
        gain=float(ctl["gain"]), leak=float(ctl["leak"]), latency=float(ctl["latency"]),
        regularisation=float(ctl["regularisation"]), truth_phase=rec["truth_phase"],
        drop_frames=tuple(tuple(x) if isinstance(x, list) else x for x in rec["drop_frames"]),
        drop_rate=float(rec["drop_rate"]), block=rec["block"], toml_text=text,
        source_file=path or "")
    _validate(sc)
    return sc


def default_bench_path() -> Path:
    """The shipped SEAL-like bench scenario, ``sample_data/bench_seal.toml``."""
    from importlib import resources

    return Path(str(resources.files("telemetry_tools.sample_data") / "bench_seal.toml"))
