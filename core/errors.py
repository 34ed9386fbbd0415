"""The two kinds of failure every command maps to an exit code: bad input (a config key, a file,
a block id, a run folder held by another operator: exit 2) and a run that failed (exit 1).
Each stage raises its own subclass with a message that names the file, key or block, so the CLI
prints one line instead of a traceback."""

from __future__ import annotations


class InputError(Exception):
    """The user's input cannot be used as it is: exit 2, one line naming what to change."""


class StageError(Exception):
    """A stage failed on valid input (a merge with nothing to merge, a full disk): exit 1."""
