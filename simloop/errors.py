"""The command's errors and the one-line forms of what reaches its top level.

Light on purpose (no torch, no simulators): the entry point imports it before anything else.
"""

import errno
import os
from pathlib import Path

from scenarios.errors import SHOWN_CHARACTERS, shown

__all__ = ["INTERRUPTED", "SHOWN_CHARACTERS", "SimloopError", "os_error_line", "shown"]

INTERRUPTED = "simloop: interrupted"
"""What Ctrl-C prints, at any moment (start-up included); the exit status is then 130."""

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


class SimloopError(Exception):
    """Bad input to simloop; the message is one line naming what and where."""


def os_error_line(exc: OSError, roles: dict[str, Path | None]) -> str:
    """One line for an OSError that ended a command: what the path is (the first of ``roles``,
    e.g. {"output": --out, "cache": the cache folder}, that holds it; "file" otherwise), which
    path and why."""
    path = exc.filename
    reason = _OS_REASONS.get(exc.errno, exc.strerror or type(exc).__name__)
    if path is None:
        return f"simloop: error: {reason}"
    role = next(
        (name for name, root in roles.items() if root is not None and _within(path, root)), "file"
    )
    return f"simloop: error: {role} {shown(os.fsdecode(path))}: {reason}"


def _within(path: str | bytes | int, root: Path) -> bool:
    """Whether ``path`` is ``root`` or lies below it (both made absolute, links not followed)."""
    if isinstance(path, int):  # a file descriptor
        return False
    here, top = Path(os.path.abspath(os.fsdecode(path))), Path(os.path.abspath(root))
    return here == top or top in here.parents
