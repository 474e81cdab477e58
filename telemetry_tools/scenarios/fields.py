"""Field types shared by the scenario models (pydantic v2; imported only when a scenario is read).

One validator per concern: ``Number`` accepts any real number but not a bool or a string (TOML's
``diameter = "ten"`` or ``true`` is refused rather than coerced) and must be finite; ``Whole``
accepts integers and integral floats. Ranges and units are declared on each field with
:func:`field`, so the message of :func:`telemetry_tools.scenarios.loading.model_error` can say them.
"""

from __future__ import annotations

import numbers
from typing import Annotated, Any

from pydantic import BeforeValidator, ConfigDict, Field, Strict
from pydantic_core import PydanticCustomError


def _real(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise PydanticCustomError("number_type", "must be a number")
    return float(value)


def _whole(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or \
            not (isinstance(value, numbers.Integral) or float(value).is_integer()):
        raise PydanticCustomError("whole_type", "must be a whole number")
    return int(value)


Number = Annotated[float, BeforeValidator(_real), Field(allow_inf_nan=False)]
Whole = Annotated[int, BeforeValidator(_whole)]
Flag = Annotated[bool, Strict()]
Text = Annotated[str, Strict()]

#: Shared by every scenario model: unknown keys are errors, instances are immutable, a TOML alias
#: (``rate_hz``, ``pupil_pixels``) is accepted next to the field name.
MODEL_CONFIG = ConfigDict(extra="forbid", frozen=True, populate_by_name=True,
                          arbitrary_types_allowed=True)


def field(default: Any, unit: str = "", *, section: str = "", aliases: tuple[str, ...] = (),
          internal: bool = False, **constraints: Any) -> Any:
    """A model field with its unit (said in errors), TOML section, aliases and range."""
    from pydantic import AliasChoices

    extra: dict[str, Any] = {"section": section}
    if internal:
        extra["internal"] = True
    kw: dict[str, Any] = dict(description=unit or None, json_schema_extra=extra, **constraints)
    if aliases:
        kw["validation_alias"] = AliasChoices(*aliases)  # the name itself: populate_by_name
    if callable(default) and not isinstance(default, (int, float, str, bool, tuple)):
        return Field(default_factory=default, **kw)
    return Field(default, **kw)
