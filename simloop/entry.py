"""The ``simloop`` command's entry point.

It imports the command (torch, the simulators: a second or more) inside its own guard, so that
Ctrl-C during start-up ends the command as Ctrl-C at any later moment does: the one line
``INTERRUPTED`` on stderr, exit status 130, no traceback.
"""

import sys

from simloop.errors import INTERRUPTED


def main() -> int:
    """Import and run ``simloop.cli.main`` on the command line."""
    try:
        from simloop import cli
    except KeyboardInterrupt:
        print(INTERRUPTED, file=sys.stderr)
        return 130
    return cli.main()


if __name__ == "__main__":
    sys.exit(main())
