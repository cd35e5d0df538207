"""The divergence of an online run measured beside the loop: a ``DivergencePlanner`` whose MDN
fits and CKLDs run in a worker process, so that the simulation, the predictions and the
viewer go on meanwhile.

The learner decides when a measurement takes effect (``OnlineConfig.divergence_delay`` ticks
after it was asked for) and waits there if the worker is not done, so a run gives the same
bytes with this planner as with ``dgsm.online.InlinePlanner``: the worker fits on as many
torch threads as the inline fits would, and its MDN cache, like the inline one, only saves
refits. A worker that dies is a fault: the pending measurement is made in this process
instead (the same result), ``faults`` counts it, and the next request starts a new worker.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing
import signal
import warnings
import weakref
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess

import torch

from dgsm import divergence as div
from dgsm.memory import DivergenceMeasurement, DivergenceRequest, measure_request
from dgsm.online import InlinePlanner, fit_threads
from scenarios.sumo.stream import caller_hidden, stop_worker
from simloop.errors import SimloopError
from simloop.executor import WORKER_SIGNALS
from simloop.interrupts import ignore_stop_signals

PRELOAD = [WORKER_SIGNALS, "dgsm.memory"]
"""The forkserver's imports before it forks a worker (when this planner starts it)."""


def _serve(conn: Connection, seed: int, threads: int) -> None:
    """The worker: measure each (id, request) received, in order; answer (id, measurement) or
    (id, None) when the measurement raised (the driver then makes it itself, and gets the
    error there). A ("warm", name, cases, config) message fits that scenario's MDNs into the
    cache, unanswered. Ctrl-C and SIGHUP to the process group are the driver's to answer; it ends
    the worker with SIGTERM when done, or by closing the pipe."""
    ignore_stop_signals((signal.SIGINT, signal.SIGHUP))
    torch.set_num_threads(threads)
    estimates = div.EstimateCache(seed)
    held: list[str] = []  # warnings of the warm fits, told with the next measurement
    while True:
        try:
            ident, *message = conn.recv()
        except EOFError:
            return
        if ident == "warm":
            name, cases, config = message
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", div.DivergenceWarning)
                with contextlib.suppress(Exception):  # a request that needs it raises it again
                    estimates.estimates([name], [cases], config)
            held += [str(warning.message) for warning in caught]
            continue
        try:
            measurement = measure_request(message[0], estimates)
        except Exception:  # noqa: BLE001 - made again in the driver, which reports it
            measurement = None
        else:
            measurement = dataclasses.replace(measurement, warnings=[*held, *measurement.warnings])
            held = []
        try:
            conn.send((ident, measurement))
        except OSError:  # the driver closed the pipe: it wants no more
            return


class WorkerPlanner:
    """A ``DivergencePlanner`` whose measurements run in one worker process (module docstring);
    ``faults`` counts the workers that died."""

    def __init__(self, seed: int) -> None:
        self.seed = int(seed)
        self.threads = fit_threads()
        self.faults = 0
        self._inline = InlinePlanner(seed)
        self._conn: Connection | None = None
        self._process: BaseProcess | None = None
        self._stop_worker = None
        self._sent = 0
        self._request: DivergenceRequest | None = None
        self._measurement: DivergenceMeasurement | None = None

    def _start(self) -> Connection:
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(PRELOAD)
        conn, child = context.Pipe()
        process = context.Process(
            target=_serve, args=(child, self.seed, self.threads), name="divergence", daemon=True
        )
        with caller_hidden():
            process.start()
        child.close()
        self._conn, self._process = conn, process
        self._stop_worker = weakref.finalize(self, stop_worker, process, conn)
        return conn

    def worker_pid(self) -> int | None:
        """Process id of the worker (None before the first request and after a fault)."""
        return None if self._process is None else self._process.pid

    def submit(self, request: DivergenceRequest) -> None:
        self._sent += 1
        self._request, self._measurement = request, None
        try:
            (self._conn or self._start()).send((self._sent, request))
        except OSError:
            self._fault()

    def _fault(self) -> None:
        """The worker is gone: the pending request is measured here, a new worker comes next."""
        self.faults += 1
        self.close()
        self._inline.submit(self._request)
        self._measurement = self._inline.result()

    def _receive(self, wait: bool) -> None:
        """Take the worker's answers off the pipe until the latest request's (or, unless
        ``wait``, until none is waiting)."""
        while self._measurement is None and self._conn is not None:
            try:
                if not wait and not self._conn.poll():
                    return
                ident, measurement = self._conn.recv()
            except (EOFError, OSError):
                self._fault()
                return
            if ident != self._sent:
                continue  # asked for before the latest request, no longer wanted
            if measurement is None:  # it raised there: raise it here
                self._inline.submit(self._request)
                measurement = self._inline.result()
            self._measurement = measurement

    def warm(self, name: str, cases: div.DivergenceCases, config: div.DivergenceConfig) -> None:
        """Fit ``name``'s MDNs in the worker now, before a request needs them."""
        with contextlib.suppress(OSError):  # a dead worker is found by the next request
            (self._conn or self._start()).send(("warm", name, cases, config))

    def ready(self) -> bool:
        self._receive(wait=False)
        return self._measurement is not None

    def result(self) -> DivergenceMeasurement:
        self._receive(wait=True)
        if self._measurement is None:
            raise SimloopError("divergence worker: no request submitted")
        return self._measurement

    def close(self) -> None:
        if self._stop_worker is not None:
            self._stop_worker()
        self._conn = self._process = self._stop_worker = None
