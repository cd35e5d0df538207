"""Ctrl-C held off while something must finish: the command's imports, a run's results.

Light on purpose (stdlib only), like ``simloop.errors``: the entry point uses it before
anything else is imported.
"""

import contextlib
import os
import signal
import sys
import threading
from collections.abc import Iterator

from simloop.errors import INTERRUPTED


@contextlib.contextmanager
def held_interrupts(second_exits: bool = False) -> Iterator[list[int]]:
    """Hold SIGINT for the block: each press is recorded in the yielded list instead of raising
    KeyboardInterrupt inside the block, and the caller decides what to do once it is done. With
    ``second_exits`` a second press ends the process at once (the one line INTERRUPTED, status
    130). Outside the main thread, or where SIGINT is not Python's default (ignored by a
    background job, or a handler of the caller's), nothing changes."""
    pressed: list[int] = []
    held = (
        threading.current_thread() is threading.main_thread()
        and signal.getsignal(signal.SIGINT) is signal.default_int_handler
    )

    def hold(signum: int, frame: object) -> None:
        if pressed and second_exits:
            os.write(sys.stderr.fileno(), f"{INTERRUPTED}\n".encode())
            os._exit(130)
        pressed.append(signum)

    if held:
        signal.signal(signal.SIGINT, hold)
    try:
        yield pressed
    finally:
        if held:
            signal.signal(signal.SIGINT, signal.default_int_handler)
