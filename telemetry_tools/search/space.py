"""The search space: cells on an l x n x alpha grid (x every x blend for rolling EOF filters)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from telemetry_tools.errors import TTError

AXES = ("l", "n", "alpha")
ROLLING_AXES = ("every", "blend")


@dataclass(frozen=True, order=True)
class Cell:
    """One point of the search space: training length ``l`` (histories), history length ``n``
    (frames), regularisation ``alpha`` (data units squared, nm²)."""

    l: int  # noqa: E741 - the paper's name
    n: int
    alpha: float = 1.0
    every: int | None = None
    """Rolling EOF: frames between retrains ``K`` (None: the static filter)."""
    blend: float | None = None
    """Rolling EOF: weight ``b`` of the old filter at each retrain."""

    def as_dict(self) -> dict[str, Any]:
        out = {"l": int(self.l), "n": int(self.n), "alpha": float(self.alpha)}
        if self.every is not None:
            out.update(every=int(self.every), blend=float(self.blend or 0.0))
        return out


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
    is C order (``l`` slowest, ``alpha`` fastest). With ``every`` (rolling EOF retrain
    intervals ``K``, frames) the space has two more axes, ``every`` and ``blend`` (default
    ``(0.0,)``; each in [0, 1]), indices are 5-tuples and cells carry both.
    """

    l: tuple[int, ...]  # noqa: E741
    n: tuple[int, ...]
    alpha: tuple[float, ...] = (1.0,)
    every: tuple[int, ...] = ()
    blend: tuple[float, ...] = ()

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
        ks = tuple(int(v) for v in self.every)
        bs = tuple(float(v) for v in self.blend)
        if bs and not ks:
            raise TTError("a blend axis belongs to a rolling EOF search: give retrain_every too",
                          params=("blend", "retrain_every"))
        if ks:
            bs = bs or (0.0,)
            for name, vals in (("retrain_every", ks), ("blend", bs)):
                _strictly_increasing(name, vals)
            if ks[0] < 1:
                raise TTError(f"retrain_every must be at least 1 frame (got {ks[0]})",
                              params=("retrain_every",))
            if not (0.0 <= bs[0] and bs[-1] <= 1.0):
                raise TTError(f"blend must lie in [0, 1] (got {list(bs)})", params=("blend",))
        object.__setattr__(self, "every", ks)
        object.__setattr__(self, "blend", bs)

    @property
    def rolling(self) -> bool:
        """Whether cells are rolling EOF filters (the ``every`` and ``blend`` axes)."""
        return bool(self.every)

    @property
    def axes(self) -> tuple[str, ...]:
        """The axis names, in index order."""
        return AXES + ROLLING_AXES if self.rolling else AXES

    # -- shape and indexing -------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(getattr(self, a)) for a in self.axes)

    @property
    def size(self) -> int:
        return math.prod(self.shape)

    def values(self, axis: str) -> tuple:
        """The values of axis ``"l"``, ``"n"``, ``"alpha"`` (``"every"``, ``"blend"``)."""
        if axis not in self.axes:
            raise KeyError(axis)
        return getattr(self, axis)

    @property
    def free_axes(self) -> tuple[int, ...]:
        """Indices (into :data:`AXES`) of the axes with more than one value: where moves happen."""
        return tuple(k for k, s in enumerate(self.shape) if s > 1)

    def cell_at(self, index: Sequence[int]) -> Cell:
        if self.rolling:
            i, j, k, p, q = (int(v) for v in index)
            return Cell(self.l[i], self.n[j], self.alpha[k], self.every[p], self.blend[q])
        i, j, k = (int(v) for v in index)
        return Cell(self.l[i], self.n[j], self.alpha[k])

    def index_of(self, cell: Cell) -> tuple[int, ...]:
        """The integer index of ``cell``; TTError if it is not on the grid."""
        try:
            idx = (self.l.index(int(cell.l)), self.n.index(int(cell.n)),
                   _float_index(self.alpha, cell.alpha))
            if self.rolling:
                if cell.every is None:
                    raise ValueError(cell)
                idx += (self.every.index(int(cell.every)),
                        _float_index(self.blend, 0.0 if cell.blend is None else cell.blend))
            elif cell.every is not None:
                raise ValueError(cell)
        except ValueError:
            roll = (f", every in {list(self.every)}, blend in {list(self.blend)}"
                    if self.rolling else "")
            where = (f", every={cell.every}, blend={cell.blend}" if cell.every is not None
                     else "")
            raise TTError(f"cell l={cell.l}, n={cell.n}, alpha={cell.alpha:g}{where} is not on "
                          f"the grid (l in {list(self.l)}, n in {list(self.n)}, alpha in "
                          f"{list(self.alpha)}{roll}); choose grid values") from None
        return idx

    def cells(self) -> list[Cell]:
        if self.rolling:
            return [Cell(a, b, c, k, w) for a in self.l for b in self.n for c in self.alpha
                    for k in self.every for w in self.blend]
        return [Cell(a, b, c) for a in self.l for b in self.n for c in self.alpha]

    def contains(self, cell: Cell) -> bool:
        try:
            self.index_of(cell)
        except TTError:
            return False
        return True

    def as_dict(self) -> dict[str, list]:
        return {a: list(getattr(self, a)) for a in self.axes}


def _float_index(values: tuple[float, ...], x: float) -> int:
    for k, v in enumerate(values):
        if v == x or abs(v - x) <= 1e-12 * max(abs(v), abs(x)):
            return k
    raise ValueError(x)
