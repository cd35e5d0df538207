"""The command's errors and the one-line forms of what reaches its top level.

Light on purpose (no torch, no simulators): the entry point imports it before anything else.
"""

import os
from pathlib import Path

from scenarios.errors import SHOWN_CHARACTERS, os_reason, shown

__all__ = ["INTERRUPTED", "SHOWN_CHARACTERS", "SimloopError", "os_error_line", "shown"]

INTERRUPTED = "simloop: interrupted"
"""What Ctrl-C prints, at any moment (start-up included); the exit status is then 130."""


class SimloopError(Exception):
    """Bad input to simloop; the message is one line naming what and where."""


def os_error_line(exc: OSError, roles: dict[str, Path | None], program: str = "simloop") -> str:
    """One line for an OSError that ended ``program``: what the path is (the first of
    ``roles``, e.g. {"output": --out, "cache": the cache folder}, that holds it; "file"
    otherwise), which path and why."""
    path = exc.filename
    reason = os_reason(exc)
    if path is None:
        return f"{program}: error: {reason}"
    role = next(
        (name for name, root in roles.items() if root is not None and _within(path, root)), "file"
    )
    return f"{program}: error: {role} {shown(os.fsdecode(path))}: {reason}"


def _within(path: str | bytes | int, root: Path) -> bool:
    """Whether ``path`` is ``root`` or lies below it (both made absolute, links not followed)."""
    if isinstance(path, int):  # a file descriptor
        return False
    here, top = Path(os.path.abspath(os.fsdecode(path))), Path(os.path.abspath(root))
    return here == top or top in here.parents
