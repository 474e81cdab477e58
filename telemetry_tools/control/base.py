"""``get_params`` / ``set_params`` for the estimators, read from their ``__init__`` signatures.

The scikit-learn convention without depending on scikit-learn: every ``__init__`` parameter is
stored unchanged under its own name (no checks there; ``fit`` checks), so the parameters of a
model are exactly its constructor's arguments and ``type(m)(**m.get_params())`` is a fresh,
unfitted copy (:func:`clone`).
"""

from __future__ import annotations

import inspect
from typing import Any, TypeVar

from telemetry_tools.errors import NotFittedError, TTError

E = TypeVar("E", bound="ParamsMixin")


class ParamsMixin:
    """``get_params`` / ``set_params`` from the ``__init__`` signature (no ``*args``)."""

    @classmethod
    def _param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        return sorted(p.name for p in sig.parameters.values()
                      if p.name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD))

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """The constructor's parameters as stored (``deep`` also lists those of nested
        estimators as ``name__param``, as scikit-learn does)."""
        out: dict[str, Any] = {}
        for name in self._param_names():
            value = getattr(self, name)
            out[name] = value
            if deep and isinstance(value, ParamsMixin):
                out.update((f"{name}__{k}", v) for k, v in value.get_params(deep=True).items())
        return out

    def set_params(self: E, **params: Any) -> E:
        """Set constructor parameters (checked at the next ``fit``); returns ``self``.

        Fitted attributes are kept until the next ``fit``, as in scikit-learn.
        """
        valid = self._param_names()
        nested: dict[str, dict[str, Any]] = {}
        for key, value in params.items():
            name, _, sub = key.partition("__")
            if name not in valid:
                raise TTError(f"{type(self).__name__} has no parameter {name!r}; valid "
                              f"parameters are {', '.join(valid)}")
            if sub:
                nested.setdefault(name, {})[sub] = value
            else:
                setattr(self, name, value)
        for name, sub_params in nested.items():
            getattr(self, name).set_params(**sub_params)
        return self

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params(deep=False).items())
        return f"{type(self).__name__}({args})"


def clone(estimator: E) -> E:
    """A new, unfitted estimator with the same parameters."""
    return type(estimator)(**estimator.get_params(deep=False))


def not_fitted(estimator: object, what: str = "fit") -> NotFittedError:
    """The error for using ``estimator`` before it was fitted."""
    return NotFittedError(f"this {type(estimator).__name__} is not fitted yet: call {what} "
                          "before predicting or reading fitted attributes")
