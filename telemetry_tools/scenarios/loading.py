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


# -- typed models (pydantic v2, imported only by the model modules) --------------------------------
# The model modules build their fields with ``number``/``whole`` below; every ValidationError is
# turned into one line here, so both scenario kinds speak the same way.

def _bounds(info: Any) -> str:
    """``> 0``, ``>= 1``, ``in [0, 1)``, ... from a pydantic FieldInfo's constraints."""
    lo = hi = None
    for m in getattr(info, "metadata", ()):
        for attr, sym in (("gt", "("), ("ge", "[")):
            if getattr(m, attr, None) is not None:
                lo = (sym, getattr(m, attr))
        for attr, sym in (("lt", ")"), ("le", "]")):
            if getattr(m, attr, None) is not None:
                hi = (sym, getattr(m, attr))
    if lo and hi:
        return f" in {lo[0]}{lo[1]:g}, {hi[1]:g}{hi[0]}"
    if lo:
        return f" {'>' if lo[0] == '(' else '>='} {lo[1]:g}"
    if hi:
        return f" {'<' if hi[0] == ')' else '<='} {hi[1]:g}"
    return ""


_KIND = {"float": "a number", "int": "a whole number", "bool": "true or false",
         "str": "a string", "tuple": "a list", "list": "a list"}


def model_error(exc: Any, model: Any, name_of: Any = None) -> TTError:
    """One TTError line for the first error of a pydantic ``ValidationError`` on ``model``.

    ``name_of(field)`` is how the key is named in the file (e.g. ``"dm.coupling"``); the line says
    the key, what it must be (kind, allowed range, unit) and the value given.
    """
    err = exc.errors(include_url=False)[0]
    loc = tuple(err.get("loc", ()))
    field = str(loc[0]) if loc else ""
    cause = (err.get("ctx") or {}).get("error")
    if isinstance(cause, TTError):  # a physical-range check raised inside a validator
        return cause
    name = name_of(field) if (name_of and field in model.model_fields) else field
    if err["type"] == "extra_forbidden":
        if field in model.model_fields:  # given under its name and under an alias
            alias = model.model_fields[field].validation_alias
            return TTError(f"{name} is given twice, as {field!r} and as "
                           f"{' or '.join(map(repr, getattr(alias, 'choices', ())))}; keep one")
        return unknown_key_error(field, "the arguments" if name_of is None else name_of(None),
                                 allowed_keys(model))
    if err["type"] == "missing":
        return TTError(f"{name} is required")
    info = model.model_fields.get(field)
    if info is None:
        return TTError(f"{name}: {err['msg']}")
    import typing

    ann = info.annotation
    args = [a for a in typing.get_args(ann) if a is not type(None)]
    if typing.get_origin(ann) is not typing.Annotated and args:  # Optional[X] -> X
        ann = args[0]
    while typing.get_origin(ann) is typing.Annotated:
        ann = typing.get_args(ann)[0]
    kind = _KIND.get(getattr(typing.get_origin(ann) or ann, "__name__", ""), "valid")
    unit = f" ({info.description})" if info.description else ""
    return TTError(f"{name} must be {kind}{_bounds(info)}{unit}, got {err.get('input')!r}")


def allowed_keys(model: Any) -> tuple[str, ...]:
    """The keys a model accepts: field names and their TOML aliases."""
    keys: list[str] = []
    for name, info in model.model_fields.items():
        if (info.json_schema_extra or {}).get("internal"):
            continue
        keys.append(name)
        alias = info.validation_alias
        keys += [a for a in getattr(alias, "choices", ()) if isinstance(a, str) and a != name]
    return tuple(keys)


def unknown_key_error(key: str, where: str, allowed: tuple[str, ...]) -> TTError:
    """Like :func:`unknown_key` without the file label (the loader adds it)."""
    near = difflib.get_close_matches(key, allowed, n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    return TTError(f"unknown key {key!r} in {where}{hint}; allowed keys: {', '.join(allowed)}")


def build(model: Any, data: dict[str, Any], name_of: Any = None) -> Any:
    """``model(**data)`` with its ValidationError as one TTError line (see :func:`model_error`)."""
    from pydantic import ValidationError

    try:
        return model(**data)
    except ValidationError as exc:
        raise model_error(exc, model, name_of) from None


def as_layers(value: Any, where: str) -> tuple[Any, ...]:
    """Layers from Layer objects or TOML tables; a table's unknown key gets a did-you-mean."""
    import dataclasses

    from telemetry_tools.optics.turbulence import Layer

    if isinstance(value, Layer):
        value = (value,)
    if not isinstance(value, (list, tuple)):
        raise TTError(f"layers must be an array of tables, written {where}, got {value!r}")
    keys = tuple(f.name for f in dataclasses.fields(Layer))
    out = []
    for i, item in enumerate(value, start=1):
        if isinstance(item, Layer):
            out.append(item)
            continue
        if not isinstance(item, dict):
            raise TTError(f"layers must be an array of tables, written {where}, got {item!r}")
        for key in item:
            if key not in keys:
                raise unknown_key_error(key, f"{where} #{i}", keys)
        try:
            out.append(Layer(**item))
        except TTError as exc:
            raise TTError(f"{where} #{i}: {exc}") from None
    return tuple(out)
