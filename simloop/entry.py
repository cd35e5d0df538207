"""The ``simloop`` command's entry point.

Ctrl-C during start-up (``import torch`` and the simulators: a second or more) is held until
the imports are done, then ends the command as Ctrl-C at any later moment does: the one line
``INTERRUPTED`` on stderr, exit status 130, no traceback. Raised inside an import, the
KeyboardInterrupt would leave a half-imported module (numpy's, for one) that a library's own
fallback then trips over with an unrelated error. A second Ctrl-C ends the start-up at once.
"""

import os
import signal
import sys

from simloop.errors import INTERRUPTED


def main() -> int:
    """Import and run ``simloop.cli.main`` on the command line."""
    pressed: list[int] = []

    def hold(signum: int, frame: object) -> None:
        if pressed:
            os.write(sys.stderr.fileno(), f"{INTERRUPTED}\n".encode())
            os._exit(130)
        pressed.append(signum)

    previous = signal.getsignal(signal.SIGINT)
    if previous is signal.default_int_handler:  # not where SIGINT is ignored (a background job)
        signal.signal(signal.SIGINT, hold)
    try:
        from simloop import cli
    finally:
        if previous is signal.default_int_handler:
            signal.signal(signal.SIGINT, previous)
    if pressed:
        print(INTERRUPTED, file=sys.stderr)
        return 130
    return cli.main()


if __name__ == "__main__":
    sys.exit(main())
