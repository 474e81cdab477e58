"""The one train/eval rule (replay and grid), and gap handling for dropped frames."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from telemetry_tools.errors import TTError

if TYPE_CHECKING:  # only a type here: the split sits below the search
    from telemetry_tools.search.space import SearchSpace


@dataclass(frozen=True)
class GridSplit:
    """Where the data of a grid go (the replay split with ``start`` shared by every cell).

    Training prediction times of cell ``l`` are ``[start, start + l)``; its evaluation prediction
    times ``[start + l, start + l + eval)``, targets ``lag`` frames later.
    """

    frames: int
    start: int
    lag: int
    eval: int

    def last_frame(self, l: int) -> int:  # noqa: E741
        """One past the last frame a cell with training length ``l`` reads."""
        return self.start + l + self.lag + self.eval

    def largest_l(self) -> int:
        """The largest training length that fits the log with this start, lag and eval."""
        return self.frames - self.start - self.lag - self.eval


def grid_split(frames: int, space: SearchSpace, lag: int = 2, eval_frames: int | None = None,
               start: int | None = None) -> GridSplit:
    """Check that every cell of ``space`` fits ``frames`` frames and fix start and eval.

    ``start`` defaults to ``n_max - 1`` (so every ``n`` trains on the same prediction times);
    ``eval_frames`` defaults to what the largest ``l`` leaves, so every cell is scored on the same
    number of frames. Raises TTError naming the largest ``l`` that fits otherwise.
    """
    # The largest cell decides: it is the replay split of (l_max, n_max), whose start and
    # evaluation length every smaller cell then shares.
    sp = split(frames, max(space.l), max(space.n), lag, start, eval_frames)
    return GridSplit(frames, sp.start, sp.lag, sp.eval)


@dataclass(frozen=True)
class Split:
    """Where training and evaluation sit in a stream of ``total`` frames (positions)."""

    total: int
    l: int  # noqa: E741 - the paper's name
    n: int
    lag: int
    start: int
    eval: int

    @property
    def train_t(self) -> tuple[int, int]:
        """Training prediction times ``[a, b)``."""
        return self.start, self.start + self.l

    @property
    def eval_t(self) -> tuple[int, int]:
        """Evaluation prediction times ``[a, b)``."""
        a = self.start + self.l
        return a, a + self.eval

    @property
    def train_frames(self) -> tuple[int, int]:
        """Frames the training reads, ``[a, b)``."""
        return self.start - self.n + 1, self.start + self.l + self.lag

    @property
    def eval_frames(self) -> tuple[int, int]:
        """Scored (target) frames, ``[a, b)``."""
        a, b = self.eval_t
        return a + self.lag, b + self.lag


def split(total: int, l: int, n: int, lag: int, start: int | None = None,  # noqa: E741
          eval_frames: int | None = None) -> Split:
    """Validate hyper-parameters against the frames available and place the windows.

    The one train/eval rule: training prediction times ``[start, start + l)`` (``start``
    defaults to ``n − 1``), evaluation prediction times ``[start + l, start + l + eval_frames)``
    (``eval_frames`` defaults to every frame left), targets ``lag`` frames later. :func:`grid_split`
    and the closed-loop check place their windows with it.

    Raises
    ------
    TTError
        With one line that says what does not fit and what would.
    """
    if total < 1:
        raise TTError("the log has no frames; ingest some telemetry first (tt ingest)")
    if n < 1:
        raise TTError(f"history length n must be at least 1 (got {n})")
    if lag < 1:
        raise TTError(f"lag must be at least 1 frame (got {lag})")
    if l < 1:
        raise TTError(f"training length l must be at least 1 (got {l})")
    if start is None:
        start = n - 1
    if start < n - 1:
        raise TTError(f"--start {start} leaves no room for a history of n = {n} frames; "
                      f"use --start {n - 1} or more")
    room = total - (start + l + lag)
    if room < 1:
        largest = total - start - lag - (1 if eval_frames is None else max(int(eval_frames), 1))
        hint = f"the largest l that fits is {largest}" if largest >= 1 else "no l fits"
        raise TTError(f"l + n + lag = {l + n + lag} does not fit the {total} frames available "
                      f"(start {start}); {hint}")
    if eval_frames is None:
        eval_frames = room
    if eval_frames < 1:
        raise TTError(f"eval_frames must be at least 1 frame (got {eval_frames})",
                      params=("eval_frames",))
    if eval_frames > room:
        largest = total - start - lag - eval_frames
        hint = f"the largest l that fits is {largest}" if largest >= 1 else "no l fits"
        raise TTError(f"eval_frames {eval_frames} is more than the {room} frames after the training "
                      f"window; use eval_frames {room} or a smaller l ({hint})",
                      params=("eval_frames",))
    return Split(total, l, n, lag, start, eval_frames)


def contiguous_runs(frames: np.ndarray) -> list[tuple[int, int]]:
    """Positions ``[a, b)`` of the gap-free stretches of a frame-number sequence."""
    if len(frames) == 0:
        return []
    breaks = np.flatnonzero(np.diff(frames) != 1) + 1
    edges = np.concatenate([[0], breaks, [len(frames)]])
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def drop_gap_windows(frames: np.ndarray, n: int, lag: int) -> np.ndarray:
    """Boolean (T,) mask of prediction times whose history and target lie in one gap-free stretch."""
    ok = np.zeros(len(frames), dtype=bool)
    for a, b in contiguous_runs(frames):
        lo, hi = a + n - 1, b - lag
        if hi > lo:
            ok[lo:hi] = True
    return ok


def _true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[a, b)`` of the runs of True in a boolean array."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    edges = np.flatnonzero(np.diff(m.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]
