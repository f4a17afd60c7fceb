"""The one error type of the data layer: the CLI turns it into a single line and exit code 2."""


class DataError(ValueError):
    """Bad or unreadable input data (names the file at fault in its message)."""
