"""Progress reporting: the core takes an optional callback; the bar (tqdm) lives at the edge.

A core function that does long work takes ``progress=None`` and reports through :func:`track`:

* ``None``: nothing is reported (the default; the core never draws);
* a callable ``f(k)``: called with each increment of work done (the increments add up to the
  total work: frames, cells, runs...);
* a :class:`Reporter` (``start(total, label, unit)``, ``update(k)``, ``close()``): told the total
  and label first, e.g. :class:`Bar`, the command line's tqdm bar on stderr.

``import telemetry_tools.progress`` does not import tqdm; :class:`Bar` imports it when it starts.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, Protocol, TextIO, runtime_checkable


@runtime_checkable
class Reporter(Protocol):
    """Something that shows progress over a known total (the command line's bar)."""

    def start(self, total: int, label: str, unit: str) -> None: ...

    def update(self, k: int) -> None: ...

    def close(self) -> None: ...


#: What a core function's ``progress`` argument may be.
ProgressArg = Reporter | Callable[[int], None] | None


class _Step:
    """What :func:`track` yields: ``update(k)`` reports ``k`` more units of work."""

    __slots__ = ("_f",)

    def __init__(self, update: Callable[[int], None]) -> None:
        self._f = update

    def update(self, k: int = 1) -> None:
        self._f(int(k))


def _ignore(k: int) -> None:
    pass


@contextmanager
def track(progress: ProgressArg, total: int, label: str = "",
          unit: str = "frames") -> Iterator[_Step]:
    """Report work on ``progress`` (see the module docstring) for the ``with`` block."""
    if progress is None:
        yield _Step(_ignore)
        return
    start = getattr(progress, "start", None)
    if start is None:
        if not callable(progress):
            raise TypeError(f"progress must be None, a callable f(k) or a Reporter, got "
                            f"{type(progress).__name__}")
        yield _Step(progress)
        return
    start(max(int(total), 0), label, unit)
    try:
        yield _Step(progress.update)
    finally:
        progress.close()


def updater(progress: ProgressArg) -> Callable[[int], None]:
    """``f(k)`` reporting ``k`` more units on a started ``progress`` (the caller owns start/close)."""
    if progress is None:
        return _ignore
    update = getattr(progress, "update", None)
    return update if update is not None else progress  # type: ignore[return-value]


def _forced() -> bool | None:
    """``TT_PROGRESS=1`` draws the bar even when stderr is not a terminal; ``0`` never draws."""
    value = os.environ.get("TT_PROGRESS", "").strip().lower()
    if value in ("1", "true", "yes", "always", "on"):
        return True
    if value in ("0", "false", "no", "never", "off"):
        return False
    return None


class Bar:
    """The command line's progress bar: tqdm on stderr, one bar per :meth:`start`.

    Draws nothing with ``quiet`` (``--quiet``), nor when the stream is not a terminal unless
    forced (``force=True`` or ``TT_PROGRESS=1`` in the environment).
    """

    def __init__(self, quiet: bool = False, force: bool | None = None,
                 stream: TextIO | None = None) -> None:
        self.quiet = quiet
        self.force = _forced() if force is None else force
        self.stream = stream
        self._bar: Any = None

    @property
    def enabled(self) -> bool:
        """Whether a bar is drawn (decided now: the stream may change under tests)."""
        if self.quiet or self.force is False:
            return False
        if self.force:
            return True
        stream = self.stream if self.stream is not None else sys.stderr
        isatty = getattr(stream, "isatty", None)
        return bool(isatty and isatty())

    def start(self, total: int, label: str, unit: str) -> None:
        self.close()
        if not self.enabled:
            return
        from tqdm import tqdm

        self._bar = tqdm(total=total, desc=label, unit=unit, unit_scale=False,
                         file=self.stream if self.stream is not None else sys.stderr,
                         mininterval=0.1, dynamic_ncols=True, leave=True)

    def update(self, k: int = 1) -> None:
        if self._bar is not None:
            self._bar.update(int(k))

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


class Progress(Bar):
    """A :class:`Bar` started at once, for work the command line does itself.

    ``with Progress(total, label, quiet=args.quiet) as bar: bar.update(k)``.
    """

    def __init__(self, total: int, label: str = "", quiet: bool = False,
                 stream: TextIO | None = None, unit: str = "frames",
                 force: bool | None = None) -> None:
        super().__init__(quiet=quiet, force=force, stream=stream)
        self.start(max(int(total), 0), label, unit)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
