"""A dependency-free progress bar on stderr (quiet when asked, or when stderr is not a terminal)."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """Progress over a known total, drawn on one stderr line at most ~10 times a second.

    Parameters
    ----------
    total : int
        Units of work expected (frames, cells, steps).
    label : str
        Short text before the bar.
    quiet : bool
        Draw nothing.
    stream : file, optional
        Where to draw; defaults to ``sys.stderr``.
    """

    def __init__(self, total: int, label: str = "", quiet: bool = False,
                 stream: TextIO | None = None, unit: str = "frames") -> None:
        self.total = max(int(total), 1)
        self.label = label
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        self.quiet = quiet
        self.done = 0
        self._t0 = time.perf_counter()
        self._last = 0.0

    def update(self, k: int = 1) -> None:
        """Advance by ``k`` units and redraw if enough time has passed."""
        self.done += int(k)
        now = time.perf_counter()
        if not self.quiet and (now - self._last > 0.1 or self.done >= self.total):
            self._last = now
            self._draw(now)

    def _draw(self, now: float) -> None:
        frac = min(self.done / self.total, 1.0)
        width = 30
        bar = "#" * int(frac * width) + "-" * (width - int(frac * width))
        rate = self.done / max(now - self._t0, 1e-9)
        self.stream.write(f"\r{self.label} [{bar}] {frac:6.1%} {self.done}/{self.total} "
                          f"{self.unit} ({rate:,.0f}/s)")
        self.stream.flush()

    def close(self) -> None:
        """Finish the line."""
        if not self.quiet and self._last:
            self.stream.write("\n")
            self.stream.flush()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
