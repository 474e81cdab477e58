"""The one exception type that the command line turns into a one-line message and exit code 1."""

from __future__ import annotations


class TTError(ValueError):
    """A user error: bad input, a missing file, an output that exists without ``--force``.

    The message is one line that says what is wrong and how to fix it. A subclass of
    :class:`ValueError`, so code that catches bad-argument errors the usual way catches it.
    Library functions name their arguments by their Python names (``eval_frames``,
    ``step_size``) and list them in ``params``; the command line renders those names as its
    flags (``--eval``, ``--step-size``).
    """

    def __init__(self, message: str = "", *, params: tuple[str, ...] | list[str] = ()) -> None:
        super().__init__(message)
        self.params = tuple(params)


class NotFittedError(TTError, AttributeError):
    """An estimator was asked for a fitted attribute or a prediction before ``fit``.

    Also an :class:`AttributeError` (as scikit-learn's is), so ``hasattr(model, "filter_")``
    is false before fitting.
    """
