"""The one exception type that the command line turns into a one-line message and exit code 1."""

from __future__ import annotations


class TTError(ValueError):
    """A user error: bad input, a missing file, an output that exists without ``--force``.

    The message is one line that says what is wrong and how to fix it. Library functions name
    their arguments by their Python names (``eval_frames``, ``step_size``) and list them in
    ``params``; the command line renders those names as its flags (``--eval``, ``--step-size``).
    """

    def __init__(self, message: str = "", *, params: tuple[str, ...] | list[str] = ()) -> None:
        super().__init__(message)
        self.params = tuple(params)
