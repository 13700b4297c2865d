"""Errors a user can fix: the CLI prints the message as one line and exits with code 2."""


class UsageError(Exception):
    """Bad input: an unknown name, a malformed or out-of-range value, a combination that cannot work."""
