"""The one error type the scenarios package raises for bad input, and how its messages echo
what they were given."""

import errno

SHOWN_CHARACTERS = 80
"""Longest echo of a value (a path, a spec) in an error line; longer ones are cut in the
middle."""


class ScenarioError(Exception):
    """Bad input or an unrecoverable source fault; the message is one line naming what and where."""


def shown(value: object) -> str:
    """``value`` as an error line echoes it: control characters escaped, at most
    SHOWN_CHARACTERS characters (the middle cut)."""
    text = repr(str(value))[1:-1]
    if len(text) <= SHOWN_CHARACTERS:
        return text
    half = (SHOWN_CHARACTERS - 3) // 2
    return f"{text[:half]}...{text[-half:]}"


def quoted(value: object) -> str:
    """``value`` as an error line quotes it: a string in single quotes, escaped and shortened
    like ``shown``; anything else as its repr."""
    return f"'{shown(value)}'" if isinstance(value, str) else repr(value)


_OS_REASONS = {
    errno.EROFS: "read-only file system",
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.ENAMETOOLONG: "name too long",
    errno.EISDIR: "is a directory",
    errno.ENOTDIR: "a parent folder is a file",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.EEXIST: "exists and is not a folder",
    errno.ENOENT: "does not exist",
}


def os_reason(exc: OSError) -> str:
    """Why an OSError happened, in the words of an error line ("read-only file system"); one
    raised with a message but no errno (``OSError("...")``): its name and message."""
    if exc.errno in _OS_REASONS:
        return _OS_REASONS[exc.errno]
    if exc.strerror:
        return exc.strerror
    message = shown(" ".join(str(exc).split()))
    return f"{type(exc).__name__}: {message}" if message else type(exc).__name__


class SimulatorError(ScenarioError):
    """A simulator that keeps failing however often it is restarted: not bad input, so the
    command exits with status 1 rather than 2; the message is one line with the last cause."""
