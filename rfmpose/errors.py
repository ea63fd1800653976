"""Errors a user can fix: the CLI prints their one-line message and exits with code 2."""


class UserError(Exception):
    """Bad input, config or file: the message names the value or path and what was expected."""
