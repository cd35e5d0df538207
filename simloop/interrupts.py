"""Stop signals: Ctrl-C (SIGINT), SIGTERM and SIGHUP end a command the same way, and are held
off while something must finish (the command's imports, a run's results).

SIGTERM is what ``timeout``, systemd, ``docker stop``, Slurm, Kubernetes and Ray send, SIGHUP
what a closed terminal or ssh session sends. Once ``stop_on_signals`` is installed each raises
``Stopped``, a KeyboardInterrupt, wherever Ctrl-C raises one, so every path that survives Ctrl-C
(results written, the recording finalised, the run folder whole, worker processes and Ray tasks
cancelled) survives them too. The command then ends with ``stop_line()`` on stderr and
``stop_status()``: 128 + the signal's number (130, 143, 129), as a shell reports it.

Light on purpose (stdlib only), like ``simloop.errors``: the entry point uses it before
anything else is imported.
"""

import contextlib
import errno
import os
import signal
import sys
import threading
from collections.abc import Iterator

from simloop.errors import INTERRUPTED

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""The signals that stop a command as Ctrl-C does."""
_received: list[int] = []
"""The stop signals this process has received, in order."""


class Stopped(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised where Ctrl-C raises KeyboardInterrupt."""


def _stop(signum: int, frame: object) -> None:
    _received.append(signum)
    raise Stopped(signal.Signals(signum).name)


def _interrupt(signum: int, frame: object) -> None:
    _received.append(signum)
    raise KeyboardInterrupt


_HANDLERS = {signal.SIGINT: _interrupt, signal.SIGTERM: _stop, signal.SIGHUP: _stop}
_LIVE = {signal.SIGINT: (signal.default_int_handler, _interrupt)} | {
    signum: (_stop,) for signum in (signal.SIGTERM, signal.SIGHUP)
}
"""Per signal, the handlers under which it stops the command (so ``held_interrupts`` holds it)."""


def stop_on_signals() -> None:
    """Make SIGINT, SIGTERM and SIGHUP stop the command (module docstring). A signal whose
    disposition is not the default one is left alone: SIGINT ignored by a background job,
    SIGHUP ignored under ``nohup``."""
    for signum, handler in _HANDLERS.items():
        current = signal.getsignal(signum)
        if current in (signal.SIG_DFL, signal.default_int_handler):
            signal.signal(signum, handler)


def stop_signal() -> int:
    """The first stop signal this process received (SIGINT when none was recorded)."""
    return _received[0] if _received else signal.SIGINT


def stop_line(signum: int | None = None) -> str:
    """The one stderr line of a command that stop signal ``signum`` (default: the first one
    received) ended."""
    signum = stop_signal() if signum is None else signum
    if signum == signal.SIGINT:
        return INTERRUPTED
    return f"{INTERRUPTED} by {signal.Signals(signum).name}"


def stop_status() -> int:
    """The exit status of a command that a stop signal ended: 128 + its number."""
    return 128 + stop_signal()


def report_stop() -> int:
    """Print ``stop_line()`` on stderr (a terminal already gone, as after SIGHUP, is no error)
    and return ``stop_status()``; the signals received so far are then forgotten, so that a
    later command in the same process (``simloop.cli.main`` from a script) reports its own."""
    with contextlib.suppress(OSError):
        print(stop_line(), file=sys.stderr, flush=True)
    status = stop_status()
    _received.clear()
    return status


class _TerminalOutput:
    """A terminal's output stream (stdout or stderr) that outlives the terminal: once a write or
    flush fails with EIO (the terminal hung up, as when a closed window or ssh session sends
    SIGHUP), its descriptor is pointed at /dev/null and the write is done again there, so the
    command finishes writing its results and exits with its status instead of an OSError."""

    def __init__(self, stream) -> None:
        self._stream = stream

    def _survive(self, action, *args):
        try:
            return action(*args)
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self._stream.fileno())
            os.close(devnull)
            return action(*args)

    def write(self, text: str) -> int:
        return self._survive(self._stream.write, text)

    def flush(self) -> None:
        self._survive(self._stream.flush)

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def survive_terminal_loss() -> None:
    """Make ``sys.stdout`` and ``sys.stderr``, where they are terminals, ``_TerminalOutput``s."""
    for name in ("stdout", "stderr"):
        stream = getattr(sys, name)
        with contextlib.suppress(AttributeError, OSError, ValueError):
            if os.isatty(stream.fileno()):
                setattr(sys, name, _TerminalOutput(stream))


def ignore_stop_signals(signals: tuple[int, ...] = STOP_SIGNALS) -> None:
    """In a worker process: the stop signals that reach the whole process group (Ctrl-C at a
    terminal, ``docker stop``, systemd) are left to the driver, which cancels its jobs."""
    for signum in signals:
        signal.signal(signum, signal.SIG_IGN)


@contextlib.contextmanager
def kept_stop_handlers() -> Iterator[None]:
    """The stop signals' handlers as they were before the block, set again after it, also at
    the C level: for a library that installs its own while it starts (``ray.init`` sets a
    SIGTERM handler that exits at once and, in its core worker, one that prints a C stack and
    aborts), so that SIGTERM still stops the command as Ctrl-C does. Main thread only."""
    main = threading.current_thread() is threading.main_thread()
    before = {signum: signal.getsignal(signum) for signum in STOP_SIGNALS} if main else {}
    try:
        yield
    finally:
        for signum, handler in before.items():
            if handler is not None:  # None: not set from Python, nothing to put back
                signal.signal(signum, handler)


@contextlib.contextmanager
def held_interrupts(second_exits: bool = False) -> Iterator[list[int]]:
    """Hold the stop signals for the block: each one is recorded in the yielded list instead of
    raising KeyboardInterrupt inside the block, and the caller decides what to do once it is
    done. With ``second_exits`` a second signal ends the process at once (``stop_line()``,
    ``stop_status()``). Outside the main thread, or for a signal whose handler is not one that
    stops the command (ignored by a background job, or a handler of the caller's), nothing
    changes."""
    pressed: list[int] = []
    main = threading.current_thread() is threading.main_thread()
    held = {
        signum: previous
        for signum in STOP_SIGNALS
        if main and (previous := signal.getsignal(signum)) in _LIVE[signum]
    }

    def hold(signum: int, frame: object) -> None:
        _received.append(signum)
        if pressed and second_exits:
            with contextlib.suppress(OSError):
                os.write(sys.stderr.fileno(), f"{stop_line()}\n".encode())
            os._exit(stop_status())
        pressed.append(signum)

    for signum in held:
        signal.signal(signum, hold)
    try:
        yield pressed
    finally:
        for signum, previous in held.items():
            signal.signal(signum, previous)
