"""The store's error type: a ValueError whose message names the file or column at fault."""

from qgmg.errors import QgmgError


class StoreError(QgmgError, ValueError):
    """A run, shard or request is invalid; the message names the file or column at fault."""
