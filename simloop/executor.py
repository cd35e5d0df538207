"""Independent jobs fanned out: one after another in this process, or on local worker processes.

The only module that knows about worker processes: ``scenarios`` and ``dgsm`` expose pure
functions of their arguments (``scenarios.stream.sample_set_bytes``), which ``run_jobs`` calls
with each job's arguments and whose results come back to the driver in job order, so the driver
writes the files and the cache as a serial run does and the results are the same bytes.

Each job runs in a process of its own (forkserver, the caller's script not re-imported), at
most ``workers`` at a time, so a job whose process dies (killed, out of memory, a crash below
Python) is known, retried up to ``retries`` times and then reported by name; the job's own
error (bad input: a ``ScenarioError``) comes back and is raised in the driver as it would be in
a serial run. Ctrl-C stops the running jobs and raises KeyboardInterrupt.
"""

from __future__ import annotations

import multiprocessing
import os
import warnings
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any

from scenarios.stream import BuildMany, SampleJob, sample_set_bytes
from scenarios.sumo.stream import caller_hidden
from simloop.errors import SimloopError

Log = Callable[[str], None]


@dataclass(frozen=True)
class ExecutorConfig:
    """How jobs run: ``workers`` processes at a time (None: the machine's cores; 1: one after
    another in this process) and ``retries`` of a job whose process died."""

    workers: int | None = None
    retries: int = 2

    def __post_init__(self) -> None:
        if self.workers is not None and self.workers < 1:
            raise SimloopError(f"--workers {self.workers}: must be at least 1")
        if self.retries < 0:
            raise SimloopError(f"--retries {self.retries}: must be at least 0")

    @property
    def processes(self) -> int:
        """The number of worker processes in force."""
        return self.workers if self.workers is not None else os.cpu_count() or 1


def run_jobs(
    fn: Callable[..., Any],
    jobs: Sequence[tuple],
    names: Sequence[str],
    cfg: ExecutorConfig,
    log: Log | None = None,
) -> list[Any]:
    """``fn(*job)`` of every job, in job order (module docstring); ``names`` say which job is
    which in the log and in errors. ``fn`` must be importable (a module-level function)."""
    log = log or (lambda message: None)
    if cfg.processes == 1 or len(jobs) == 1:  # one job gains nothing from a process
        return [fn(*job) for job in jobs]
    return _Pool(fn, jobs, names, cfg, log).run()


def sample_set_builder(cfg: ExecutorConfig, log: Log | None = None) -> BuildMany | None:
    """The ``build_many`` of ``scenarios.stream.stream_samples`` on ``cfg``'s workers (None
    with one worker). Jobs whose source lives in the caller's script (``__main__``, which a
    worker process cannot import) run one after another here."""
    if cfg.processes == 1:
        return None

    def build_many(jobs: list[SampleJob]) -> list[bytes]:
        in_script = any(source_module == "__main__" for *_, source_module in jobs)
        names = [f"{spec} (seed {seed})" for spec, seed, *_ in jobs]
        return run_jobs(sample_set_bytes, jobs, names, ExecutorConfig(1) if in_script else cfg, log)

    return build_many


def _job_main(conn: Connection, fn: Callable[..., Any], job: tuple) -> None:
    """A worker process: run one job, send ("ok", result) or ("error", exception), with the
    warnings it raised (the driver warns them, each once)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            result = ("ok", fn(*job))
        except BaseException as exc:  # noqa: BLE001 - the driver raises it, as a serial run would
            result = ("error", exc)
    conn.send((*result, [(w.category, str(w.message)) for w in caught]))
    conn.close()


class _Pool:
    """At most ``cfg.processes`` job processes at a time, each job's process its own."""

    def __init__(self, fn, jobs, names, cfg: ExecutorConfig, log: Log) -> None:
        self.fn, self.jobs, self.names, self.cfg, self.log = fn, jobs, names, cfg, log
        self.context = multiprocessing.get_context("forkserver")
        self.results: list[Any] = [None] * len(jobs)
        self.attempts = [0] * len(jobs)
        self.running: dict[Connection, tuple[int, multiprocessing.Process]] = {}
        self.done = 0
        self.warned: set[tuple[type, str]] = set()

    def run(self) -> list[Any]:
        queue = deque(range(len(self.jobs)))
        failed: list[str] = []
        try:
            while queue or self.running:
                while queue and len(self.running) < self.cfg.processes:
                    self._start(queue.popleft())
                for conn in wait(list(self.running)):
                    index, failure = self._collect(conn)
                    if failure is None:
                        continue
                    self.attempts[index] += 1
                    if self.attempts[index] <= self.cfg.retries:
                        self.log(
                            f"    {self.names[index]}: {failure}; retry {self.attempts[index]}"
                        )
                        queue.append(index)
                    else:
                        failed.append(f"{self.names[index]} ({failure})")
        finally:
            self._stop_all()
        if failed:
            raise SimloopError(
                f"{len(failed)} of {len(self.jobs)} jobs failed after {self.cfg.retries} "
                f"retries: {'; '.join(failed)}"
            )
        return self.results

    def _start(self, index: int) -> None:
        parent, child = self.context.Pipe(duplex=False)
        process = self.context.Process(
            target=_job_main, args=(child, self.fn, self.jobs[index]), name="simloop-job"
        )
        with caller_hidden():
            process.start()
        child.close()
        self.running[parent] = (index, process)

    def _collect(self, conn: Connection) -> tuple[int, str | None]:
        """Take a finished job's result; (index, None), or (index, why its process died)."""
        index, process = self.running.pop(conn)
        try:
            kind, payload, caught = conn.recv()
        except (EOFError, OSError):
            process.join()
            return index, f"its process died (exit code {process.exitcode})"
        finally:
            conn.close()
        process.join()
        for category, message in caught:
            if (category, message) not in self.warned:
                self.warned.add((category, message))
                warnings.warn(message, category, stacklevel=2)
        if kind == "error":
            raise payload
        self.results[index] = payload
        self.done += 1
        self.log(
            f"    {self.names[index]}: done ({self.done} of {len(self.jobs)}, "
            f"{len(self.running)} running)"
        )
        return index, None

    def _stop_all(self) -> None:
        for conn, (_, process) in list(self.running.items()):
            if process.is_alive():
                process.kill()
            process.join()
            conn.close()
        self.running.clear()
