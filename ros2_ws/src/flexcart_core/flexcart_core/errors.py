"""The one error type the CLI turns into a one-line message and a non-zero exit."""


class FlexcartError(Exception):
    """A user-facing error: bad input, a missing file, a failed node. One line, no traceback."""

    exit_code = 2
