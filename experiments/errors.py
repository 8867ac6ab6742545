"""The exceptions the library raises for what the user asked and the `ofjax` command turns
into one line each (never a traceback): a leaf module, so any module may raise them without
importing the command."""
from __future__ import annotations


class UsageError(Exception):
    """Bad user input: reported as one line and exit status 2, never as a traceback."""


class CommandFailed(Exception):
    """A command that could not finish its work (a training run that diverged, say): reported
    as one line and exit status 1."""
