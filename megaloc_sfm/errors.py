"""Errors meant for the user: the CLI prints their message, without a traceback."""

from __future__ import annotations


class UserError(Exception):
    """Bad input or environment, explained in the message. ``exit_code`` is the CLI's status."""

    exit_code: int = 1


class WeightsError(UserError, ValueError):
    """Weights that cannot be found, read or matched to the model (exit status 2)."""

    exit_code = 2
