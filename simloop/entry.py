"""The ``simloop`` command's entry point.

SIGTERM and SIGHUP stop the command as Ctrl-C does (``simloop.interrupts``). One of them during
start-up (``import torch`` and the simulators: a second or more) is held until the imports are
done, then ends the command as at any later moment: one line on stderr (``simloop:
interrupted``, ``... by SIGTERM``), exit status 128 + the signal's number, no traceback. Raised
inside an import, the KeyboardInterrupt would leave a half-imported module (numpy's, for one)
that a library's own fallback then trips over with an unrelated error. A second signal ends the
start-up at once. Once the command has returned, they are ignored while the interpreter shuts
down. Output to a terminal that has gone (after the hang-up that sent SIGHUP) is dropped, not an
error: the results are still written and the status is 129.
"""

import os
import signal
import sys

from simloop.interrupts import (
    STOP_SIGNALS,
    held_interrupts,
    report_stop,
    stop_on_signals,
    survive_terminal_loss,
)

QUIET_RUST_LOG = "off"
"""``RUST_LOG`` unless the user sets it: rerun's own logger prints a multi-line, coloured error
for each fault its sink meets, which the sink already reports as one ``simloop: warning:``
line (``RUST_LOG=warn simloop ...`` shows them again)."""


def main() -> int:
    """Import and run ``simloop.cli.main`` on the command line."""
    os.environ.setdefault("RUST_LOG", QUIET_RUST_LOG)
    stop_on_signals()
    survive_terminal_loss()
    with held_interrupts(second_exits=True) as pressed:
        from simloop import cli
    if pressed:
        return report_stop()
    status = cli.main()
    # The command is done (its results written): a signal while the interpreter shuts down
    # (torch and the simulators take a moment) would kill it and lose the status.
    for signum in STOP_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)
    return status


if __name__ == "__main__":
    sys.exit(main())
