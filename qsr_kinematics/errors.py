"""The one exception type users see for bad input (files, specs, arrays)."""


class QSRKError(ValueError):
    """Bad input at the edge of the library: the message names the field, the expected and the actual value.

    The CLI prints the message on one line and exits with status 2.
    """
