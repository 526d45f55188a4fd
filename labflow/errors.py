"""Errors that reach the user as one line."""


class UsageError(Exception):
    """A problem with what the user asked for (bad input, an unreachable device...).

    The CLI prints ``str(error)`` as one line and exits non-zero; plugins raise it from their
    commands and factories for anything the user can fix.
    """
