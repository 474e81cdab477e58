"""Errors of the log layer: a damaged file names its damage and says how to rescue the rest."""

from __future__ import annotations

import os
import shlex

from telemetry_tools.errors import TTError


class LogError(TTError):
    """A file that is not a telemetry log, or a log that lacks what was asked for."""


class DamagedLog(TTError):
    """An MCAP log whose bytes are damaged (truncated, a flipped byte, a bad index).

    The message is one line: the file, what is wrong, and the ``tt recover`` command that keeps
    every intact chunk.
    """

    def __init__(self, path: str | os.PathLike[str], what: str, offset: int | None = None) -> None:
        self.path = str(path)
        self.what = what
        self.offset = offset
        name = os.path.basename(self.path) or self.path
        super().__init__(f"{name} is damaged: {what}; run `tt recover {shlex.quote(self.path)} -o FIXED.mcap` "
                         "to keep every intact chunk")
