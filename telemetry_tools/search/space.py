"""The search space: cells on an l x n x alpha grid."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from telemetry_tools.errors import TTError

AXES = ("l", "n", "alpha")


@dataclass(frozen=True, order=True)
class Cell:
    """One point of the search space: training length ``l`` (histories), history length ``n``
    (frames), regularisation ``alpha`` (data units squared, nm²)."""

    l: int  # noqa: E741 - the paper's name
    n: int
    alpha: float = 1.0

    def as_dict(self) -> dict[str, Any]:
        return {"l": int(self.l), "n": int(self.n), "alpha": float(self.alpha)}


def _strictly_increasing(name: str, values: Sequence[float]) -> None:
    if len(values) == 0:
        raise TTError(f"the {name} axis is empty; give at least one value (e.g. --{name} 5)")
    if any(b <= a for a, b in zip(values, values[1:], strict=False)):
        raise TTError(f"the {name} axis {list(values)} is not strictly increasing; "
                      "list the values in increasing order without repeats")


@dataclass(frozen=True)
class SearchSpace:
    """A discrete grid ``l × n × alpha``; every axis strictly increasing.

    Cells are indexed by integer triples ``(i_l, i_n, i_alpha)``; the order of :meth:`cells`
    is C order (``l`` slowest, ``alpha`` fastest).
    """

    l: tuple[int, ...]  # noqa: E741
    n: tuple[int, ...]
    alpha: tuple[float, ...] = (1.0,)

    def __post_init__(self) -> None:
        ls = tuple(int(v) for v in self.l)
        ns = tuple(int(v) for v in self.n)
        als = tuple(float(v) for v in self.alpha)
        object.__setattr__(self, "l", ls)
        object.__setattr__(self, "n", ns)
        object.__setattr__(self, "alpha", als)
        for name, vals in (("l", ls), ("n", ns), ("alpha", als)):
            _strictly_increasing(name, vals)
        if ls[0] < 1 or ns[0] < 1:
            raise TTError(f"l and n must be at least 1 (got l from {ls[0]}, n from {ns[0]})")
        if als[0] < 0 or not all(math.isfinite(a) for a in als):
            raise TTError(f"alpha must be finite and >= 0 (got {list(als)})")

    # -- shape and indexing -------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        return (len(self.l), len(self.n), len(self.alpha))

    @property
    def size(self) -> int:
        return len(self.l) * len(self.n) * len(self.alpha)

    def values(self, axis: str) -> tuple:
        """The values of axis ``"l"``, ``"n"`` or ``"alpha"``."""
        if axis not in AXES:
            raise KeyError(axis)
        return getattr(self, axis)

    @property
    def free_axes(self) -> tuple[int, ...]:
        """Indices (into :data:`AXES`) of the axes with more than one value: where moves happen."""
        return tuple(k for k, s in enumerate(self.shape) if s > 1)

    def cell_at(self, index: Sequence[int]) -> Cell:
        i, j, k = (int(v) for v in index)
        return Cell(self.l[i], self.n[j], self.alpha[k])

    def index_of(self, cell: Cell) -> tuple[int, int, int]:
        """The integer index of ``cell``; TTError if it is not on the grid."""
        try:
            return (self.l.index(int(cell.l)), self.n.index(int(cell.n)),
                    _float_index(self.alpha, cell.alpha))
        except ValueError:
            raise TTError(f"cell l={cell.l}, n={cell.n}, alpha={cell.alpha:g} is not on the grid "
                          f"(l in {list(self.l)}, n in {list(self.n)}, alpha in "
                          f"{list(self.alpha)}); choose grid values") from None

    def cells(self) -> list[Cell]:
        return [Cell(a, b, c) for a in self.l for b in self.n for c in self.alpha]

    def contains(self, cell: Cell) -> bool:
        try:
            self.index_of(cell)
        except TTError:
            return False
        return True

    def as_dict(self) -> dict[str, list]:
        return {"l": list(self.l), "n": list(self.n), "alpha": list(self.alpha)}


def _float_index(values: tuple[float, ...], x: float) -> int:
    for k, v in enumerate(values):
        if v == x or abs(v - x) <= 1e-12 * max(abs(v), abs(x)):
            return k
    raise ValueError(x)
