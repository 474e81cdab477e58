"""The one exception type that the command line turns into a one-line message and exit code 1."""


class TTError(Exception):
    """A user error: bad input, a missing file, an output that exists without ``--force``.

    The message is one line that says what is wrong and how to fix it.
    """
