"""The one error type of the store: the CLI turns it into a single line and exit code 2."""


class StoreError(RuntimeError):
    """A store that cannot be used as asked (corrupt, too new, not SQLite, missing blob...)."""
