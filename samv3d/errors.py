"""Exceptions that the CLI turns into exit code 2 with a one-line message."""

from __future__ import annotations

__all__ = ["InputError", "MissingWeightsError"]


class InputError(ValueError):
    """Bad user input: a missing or malformed file, a bad flag value, an unwritable output.

    The message names the file and the problem; the CLI prints it on one line and exits 2.
    """


class MissingWeightsError(InputError, FileNotFoundError):
    """A checkpoint file is not where samv3d looks for it; the message says where to get it."""
