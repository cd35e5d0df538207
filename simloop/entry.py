"""The ``simloop`` command's entry point.

Ctrl-C during start-up (``import torch`` and the simulators: a second or more) is held until
the imports are done, then ends the command as Ctrl-C at any later moment does: the one line
``INTERRUPTED`` on stderr, exit status 130, no traceback. Raised inside an import, the
KeyboardInterrupt would leave a half-imported module (numpy's, for one) that a library's own
fallback then trips over with an unrelated error. A second Ctrl-C ends the start-up at once.
Once the command has returned, Ctrl-C is ignored while the interpreter shuts down.
"""

import os
import signal
import sys

from simloop.errors import INTERRUPTED
from simloop.interrupts import held_interrupts

QUIET_RUST_LOG = "off"
"""``RUST_LOG`` unless the user sets it: rerun's own logger prints a multi-line, coloured error
for each fault its sink meets, which the sink already reports as one ``simloop: warning:``
line (``RUST_LOG=warn simloop ...`` shows them again)."""


def main() -> int:
    """Import and run ``simloop.cli.main`` on the command line."""
    os.environ.setdefault("RUST_LOG", QUIET_RUST_LOG)
    with held_interrupts(second_exits=True) as pressed:
        from simloop import cli
    if pressed:
        print(INTERRUPTED, file=sys.stderr)
        return 130
    status = cli.main()
    # The command is done (its results written): a Ctrl-C while the interpreter shuts down
    # (torch and the simulators take a moment) would kill it with SIGINT and lose the status.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    return status


if __name__ == "__main__":
    sys.exit(main())
