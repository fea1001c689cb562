"""The one error base of nerflab.

Every error that a user can cause and fix (bad data, a bad scene file, a run directory that is not
one, poses that cannot be trusted, ...) derives from :class:`NerflabError`. Its message names the
file, the problem and, where there is one, the fix; it never quotes a command-line flag (the
library does not know which CLI called it). Every CLI catches ``NerflabError``, prints the message
and exits with status 2; any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations


class NerflabError(Exception):
    """A user-fixable problem; the message says what, where and how to fix it."""


class ConfigError(NerflabError, ValueError):
    """A configuration (or a file describing one) has unknown keys or values of the wrong type."""


EXIT_USER_ERROR = 2  # exit status of every CLI for a NerflabError


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped a command (``signum``: which); the message says what was kept.

    A ``KeyboardInterrupt``, so every cleanup that handles Ctrl-C handles SIGTERM too; the CLIs
    exit with status ``128 + signum`` (130, 143).
    """

    def __init__(self, signum: int, message: str = ""):
        super().__init__(message)
        self.signum = signum


class DatasetError(NerflabError, ValueError):
    """A dataset cannot be read; the message names the file and the problem."""
