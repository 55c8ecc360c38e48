"""The base of every error a user causes (bad config, bad run folder, failed items, full disk).

Entry points print such an error as one line and exit non-zero; anything else is a bug and keeps
its traceback. Each layer raises its own subclass (``ConfigError``, ``StoreError``, ...), so
catching this one type never hides a genuine bug behind a ``ValueError``.
"""


class QgmgError(Exception):
    """A user-caused error: the message alone says what was wrong and what was expected."""
