"""SumoStream: the endless iterator of Tracks chunks fed by a SUMO worker process.

The stream keeps one chunk requested ahead, so the worker simulates while the caller works.
When a run dies (the worker crashes, hangs or libsumo raises) the stream counts a fault,
starts a fresh worker with the next derived seed, and goes on: frames continue where the
last delivered chunk ended, track ids start above every id delivered so far.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.util
import os
import sys
import tempfile
import weakref
from collections.abc import Callable, Iterator
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import Any

import numpy as np

from scenarios.errors import ScenarioError, SimulatorError
from scenarios.sumo.worker import RunRequest, serve
from scenarios.tracks import Tracks

PRELOAD_MODULE = "scenarios.sumo.preload"
STOP_GRACE_S = 2.0
"""Seconds a worker gets to exit after SIGTERM before it is killed."""


class WorkerFault(Exception):
    """A SUMO run that died or stopped answering; the stream restarts it."""


def stop_worker(process: BaseProcess, conn: Connection) -> None:
    """Close the pipe to a worker process and end it: SIGTERM, then SIGKILL after
    ``STOP_GRACE_S``."""
    conn.close()
    if process.is_alive():
        process.terminate()
        process.join(STOP_GRACE_S)
    if process.is_alive():
        process.kill()
    process.join()


SOCKET_PATH_MAX = 107
"""Longest path of a Unix socket (Linux: 108 bytes with the closing NUL)."""
SOCKET_FALLBACK_FOLDER = "/tmp"
"""Where multiprocessing's folder goes when the one below TMPDIR would be too long."""


def _short_socket_folder() -> None:
    """multiprocessing's forkserver listens on a Unix socket in its temporary folder
    (``pymp-XXXXXXXX``, made once a process below TMPDIR). Below a long TMPDIR (a test's, a
    batch job's) the socket's path passes ``SOCKET_PATH_MAX`` and every worker start failed
    with "AF_UNIX path too long": that folder is then made in ``SOCKET_FALLBACK_FOLDER``."""
    socket = os.path.join(tempfile.gettempdir(), "pymp-XXXXXXXX", "listener-XXXXXXXX")
    if len(os.fsencode(socket)) <= SOCKET_PATH_MAX:
        return
    if not os.access(SOCKET_FALLBACK_FOLDER, os.W_OK | os.X_OK):
        return
    saved = tempfile.tempdir
    tempfile.tempdir = SOCKET_FALLBACK_FOLDER
    try:
        multiprocessing.util.get_temp_dir()  # made now, kept for the process's life
    finally:
        tempfile.tempdir = saved


@contextlib.contextmanager
def caller_hidden() -> Iterator[None]:
    """Start processes without re-importing the caller's script in them (and with
    multiprocessing's socket folder short enough for a socket, ``_short_socket_folder``).

    multiprocessing's spawn and forkserver import the parent's ``__main__`` module in the new
    process (the forkserver on its first start) when it names a file or module; a script without
    an ``if __name__ == "__main__":`` guard would then run again there and start workers of its
    own, and every worker would die on start-up. The workers need nothing from ``__main__``
    (their target lives in ``scenarios.sumo.worker``), so for the start the main module names
    neither.
    """
    _short_socket_folder()
    main = sys.modules["__main__"].__dict__
    saved = {name: main[name] for name in ("__file__", "__spec__") if name in main}
    main.pop("__file__", None)
    main["__spec__"] = None
    try:
        yield
    finally:
        main.pop("__spec__", None)
        main.update(saved)


class Worker:
    """One worker process running one SUMO simulation, with a chunk always requested ahead."""

    def __init__(self, start_method: str, request: RunRequest, timeout_s: float) -> None:
        context = multiprocessing.get_context(start_method)
        if start_method == "forkserver":
            context.set_forkserver_preload([PRELOAD_MODULE])
        self._conn, child_end = context.Pipe()
        self.process = context.Process(
            target=serve, args=(child_end, request), name="sumo-worker", daemon=True
        )
        with caller_hidden():
            self.process.start()
        child_end.close()
        self._timeout_s = timeout_s
        self._stop = weakref.finalize(self, stop_worker, self.process, self._conn)
        self.lane_shapes: tuple[np.ndarray, ...] | None = None
        self._request_chunk()

    def _request_chunk(self) -> None:
        try:
            self._conn.send("chunk")
        except OSError:
            pass  # the worker is gone; the next receive reports the fault

    def _receive(self) -> tuple[str, Any]:
        try:
            if not self._conn.poll(self._timeout_s):
                raise WorkerFault(f"SUMO worker gave no answer within {self._timeout_s} s")
            return self._conn.recv()
        except (EOFError, OSError):
            self.process.join(STOP_GRACE_S)
            raise WorkerFault(f"SUMO worker exited (exit code {self.process.exitcode})") from None

    def next_chunk(self) -> dict[str, np.ndarray]:
        """The next chunk's columns (and asks for the one after); WorkerFault if the run died."""
        while True:
            kind, payload = self._receive()
            if kind == "ready":
                self.lane_shapes = payload
            elif kind == "chunk":
                self._request_chunk()
                return payload
            elif kind == "fatal":
                raise ScenarioError(payload)
            else:
                raise WorkerFault(payload)

    def stop(self) -> None:
        """Return None once the worker process has ended (terminated if still running)."""
        self._stop()


class SumoStream:
    """Endless iterator of Tracks chunks of one SUMO scenario; ``faults`` counts restarted runs,
    ``last_fault`` says why the latest one died.

    Close it with ``close()``, a ``with`` block, or by dropping it: the worker ends with it.
    """

    def __init__(
        self,
        make_request: Callable[[int, int, int], RunRequest],
        chunk_frames: int,
        start_method: str,
        timeout_s: float,
        max_consecutive_faults: int,
        meta: dict[str, Any],
    ) -> None:
        self.faults = 0
        self.last_fault: str | None = None
        self._make_request = make_request
        self._chunk_frames = chunk_frames
        self._start_method = start_method
        self._timeout_s = timeout_s
        self._max_consecutive_faults = max_consecutive_faults
        self._meta = meta
        self._run = 0
        self._next_frame = 0
        self._next_track_id = 0
        self._map_lines: tuple[np.ndarray, ...] | None = None
        self._closed = False
        self._worker = self._start_worker()

    def _start_worker(self) -> Worker:
        request = self._make_request(self._run, self._next_frame, self._next_track_id)
        return Worker(self._start_method, request, self._timeout_s)

    @property
    def worker_pid(self) -> int | None:
        """Process id of the worker running the current SUMO simulation."""
        return self._worker.process.pid

    def __iter__(self) -> SumoStream:
        return self

    def __next__(self) -> Tracks:
        if self._closed:
            raise StopIteration
        consecutive = 0
        while True:
            try:
                columns = self._worker.next_chunk()
                break
            except WorkerFault as fault:
                self.faults += 1
                self.last_fault = str(fault)
                consecutive += 1
                self._worker.stop()
                if consecutive >= self._max_consecutive_faults:
                    self.close()
                    raise SimulatorError(
                        f"sumo:{self._meta['scenario']}: {consecutive} SUMO runs in a row "
                        f"failed, last: {fault}"
                    ) from None
                self._run += 1
                self._worker = self._start_worker()
            except ScenarioError:
                self.close()
                raise
        first_chunk = self._map_lines is None
        if first_chunk:
            self._map_lines = self._worker.lane_shapes or ()
        self._next_frame += self._chunk_frames
        if len(columns["track_id"]):
            self._next_track_id = max(self._next_track_id, int(columns["track_id"].max()) + 1)
        return Tracks(**columns, **self._meta, map_lines=self._map_lines if first_chunk else ())

    def close(self) -> None:
        """Return None once the worker has stopped; the iterator then ends."""
        self._closed = True
        self._worker.stop()

    def __enter__(self) -> SumoStream:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
