"""Reading and parsing scenario TOML: types, unknown keys with a did-you-mean hint."""

from __future__ import annotations

import difflib
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from telemetry_tools.errors import TTError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


SCENARIO_TYPES = ("simulate", "bench")


def _number(key: str, value: Any, unit: str, *, positive: bool = False, minimum: float | None = None,
            below: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TTError(f"{key} must be a number ({unit}), got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise TTError(f"{key} must be finite ({unit}), got {value!r}")
    if positive and v <= 0:
        raise TTError(f"{key} must be > 0 ({unit}), got {value!r}")
    if minimum is not None and v < minimum:
        raise TTError(f"{key} must be >= {minimum:g} ({unit}), got {value!r}")
    if below is not None and v >= below:
        raise TTError(f"{key} must be < {below:g} ({unit}), got {value!r}")
    return v


def _integer(key: str, value: Any, unit: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer, float)) or \
            (isinstance(value, float) and not value.is_integer()):
        raise TTError(f"{key} must be a whole number ({unit}), got {value!r}")
    v = int(value)
    if v < minimum:
        raise TTError(f"{key} must be >= {minimum} ({unit}), got {value!r}")
    return v


def read_scenario(path_or_text: str | os.PathLike[str]) -> tuple[str, str, str | None]:
    """(text, label, path) from a path or from TOML text (a str with a newline or '=' is text;
    then path is None). Shared by every scenario type."""
    if isinstance(path_or_text, os.PathLike) or (
            isinstance(path_or_text, str) and "\n" not in path_or_text and "=" not in path_or_text):
        path = Path(path_or_text)
        if path.is_dir():
            raise TTError(f"{path} is a directory, not a scenario file; give the path of a "
                          ".toml scenario")
        if not path.is_file():
            raise TTError(f"scenario file {path} not found; give the path of a .toml scenario")
        try:
            return path.read_text(encoding="utf-8"), path.name, str(path)
        except (OSError, UnicodeDecodeError) as exc:
            raise TTError(f"cannot read scenario {path}: {exc}".replace("\n", " ")) from None
    if not isinstance(path_or_text, str):
        raise TTError(f"give a scenario path or TOML text, got {type(path_or_text).__name__}")
    return path_or_text, "scenario", None


def parse_scenario(text: str, label: str) -> dict[str, Any]:
    """The TOML of a scenario of any type; bad TOML or an unknown type is one line."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise TTError(f"{label}: not valid TOML: {exc}".replace("\n", " ")) from None
    kind = data.get("type", "simulate")
    if kind not in SCENARIO_TYPES:
        raise TTError(f"{label}: type must be one of {', '.join(SCENARIO_TYPES)}, got {kind!r}")
    return data


def unknown_key(label: str, key: str, where: str, allowed: tuple[str, ...]) -> TTError:
    """The error for an unknown scenario key, with the nearest known key as a hint."""
    near = difflib.get_close_matches(key, allowed, n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    return TTError(f"{label}: unknown key {key!r} in {where}{hint}; allowed keys: "
                   f"{', '.join(allowed)}")


def scenario_type(path_or_text: str | os.PathLike[str]) -> str:
    """The ``type`` of a scenario file or text: ``"simulate"`` (default) or ``"bench"``."""
    text, label, _ = read_scenario(path_or_text)
    return str(parse_scenario(text, label).get("type", "simulate"))
