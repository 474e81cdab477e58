"""The one exception type that the command line turns into a one-line message and exit code 1."""


class TTError(ValueError):
    """A user error: bad input, a missing file, an output that exists without ``--force``.

    The message is one line that says what is wrong and how to fix it. A subclass of
    :class:`ValueError`, so code that catches bad-argument errors the usual way catches it.
    """


class NotFittedError(TTError, AttributeError):
    """An estimator was asked for a fitted attribute or a prediction before ``fit``.

    Also an :class:`AttributeError` (as scikit-learn's is), so ``hasattr(model, "filter_")``
    is false before fitting.
    """
