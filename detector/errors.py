"""The one error type of the model layer: the CLI turns it into a single line and exit code 2."""


class ModelError(RuntimeError):
    """A model directory or checkpoint that cannot be used (missing part, wrong shape or version)."""
