"""Errors the service reports to a user as one line (file, line, field, what to do)."""


class UserError(Exception):
    """Bad input from the user: a file, an option, a config value. The message is the whole report."""
