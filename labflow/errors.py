"""Errors that reach the user as one line (or a few, when they must show what differs)."""


def tries(n: int) -> str:
    """``'1 try'``, ``'3 tries'``: how many tries a give-up message reports."""
    return f"{n} {'try' if n == 1 else 'tries'}"


def first_problem(exc: Exception, where: str = "") -> str:
    """``exc`` as one line: a pydantic ``ValidationError``'s first problem as ``field.path:
    message`` (``where`` standing in for an empty path), anything else's first line."""
    errors = getattr(exc, "errors", None)
    if not callable(errors):
        return str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    first = errors()[0]
    field = ".".join(str(part) for part in first.get("loc", ())) or where
    message = str(first.get("msg", "")).removeprefix("Value error, ")
    return f"{field}: {message}" if field else message


class UsageError(Exception):
    """A problem with what the user asked for (bad input, an unreachable device...).

    The CLI prints ``str(error)`` as one line and exits non-zero; plugins raise it from their
    commands and factories for anything the user can fix.
    """


class StopRunSetup(UsageError):
    """The run cannot start as asked (e.g. resuming a run whose recipe changed).

    Raised before any device is opened; the message says what to do instead.
    """


class RunAlreadyFinished(Exception):
    """``--resume`` of a run that already finished: nothing to do, and nothing was changed."""


class StageError(Exception):
    """A stage failed, or asked for something it cannot have; the message names the stage."""
