"""Independent jobs fanned out: one after another in this process, on local worker processes,
or as tasks on a Ray cluster.

The only module that knows about worker processes and Ray: ``scenarios`` and ``dgsm`` expose
pure functions of their arguments (``scenarios.stream.sample_set_bytes``, the sweeps' run
functions in ``simloop.sweep``), which ``run_jobs`` calls with each job's arguments. Results
come back to the driver (through a pipe, or Ray's object store), which writes the files and the
cache as a serial run does, so the results are the same bytes and a cluster needs no shared
disk.

Locally the jobs run on ``workers`` worker processes (forkserver, the caller's script not
re-imported), one job at a time each, kept from job to job; on Ray each job is a task of one
CPU. A job whose process dies
(killed, out of memory, a crash below Python, a lost node) is known, retried up to ``retries``
times and then reported by name while the other jobs finish; the job's own error (bad input: a
``ScenarioError``) comes back and is raised in the driver as a serial run raises it. Ctrl-C
cancels the outstanding jobs and raises KeyboardInterrupt; the results that came back before it
have been handed to ``on_result``.
"""

from __future__ import annotations

import atexit
import contextlib
import multiprocessing
import os
import warnings
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any

import psutil
import torch

from dgsm.online import fits_on_torch_threads
from scenarios.spec import SOURCES
from scenarios.stream import BuildMany, SampleJob, sample_set_bytes
from scenarios.sumo.stream import caller_hidden
from simloop.errors import SimloopError
from simloop.interrupts import ignore_stop_signals, kept_stop_handlers
from simloop.progress import ProgressBar

Log = Callable[[str], None]
OnResult = Callable[[int, Any], None]
JOB_THREADS = 1
"""torch threads of every job, wherever it runs, its online runs' MDN fits included: a job's
floating-point results depend on how many threads share its matrix products, so a fixed count
gives the same bytes serially, on local workers and on Ray; a sweep fills the cores with jobs
instead."""
RAY_EXTRA = "pip install -e '.[ray]'"
JOB_MODULES = ("scenarios.stream", "simloop.sweep", "simloop.stress", "simloop.learn")
"""Where the commands' job functions live: sample sets, stress runs, experiment runs."""
WORKER_SIGNALS = "simloop.forkserver_signals"
"""The forkserver's first import: its workers start with Ctrl-C and SIGHUP ignored."""
"""How to install the optional Ray dependency, named by the error of ``--ray`` without it."""


@dataclass(frozen=True)
class ExecutorConfig:
    """How jobs run: ``workers`` processes at a time (None: the machine's cores; 1: one after
    another in this process), ``retries`` of a job whose process died, and ``ray``: None for
    local processes, ``local`` for a Ray started for the run with ``workers`` CPUs, ``auto`` for
    the running cluster this machine belongs to, or a cluster's address."""

    workers: int | None = None
    retries: int = 2
    ray: str | None = None

    def __post_init__(self) -> None:
        if self.workers is not None and self.workers < 1:
            raise SimloopError(f"--workers {self.workers}: must be at least 1")
        if self.retries < 0:
            raise SimloopError(f"--retries {self.retries}: must be at least 0")
        if self.ray is not None and not self.ray.strip():
            raise SimloopError("--ray: give local, auto or a cluster's address")

    @property
    def processes(self) -> int:
        """The number of worker processes in force on this machine."""
        return self.workers if self.workers is not None else os.cpu_count() or 1

    @property
    def serial(self) -> bool:
        """Jobs run one after another in this process."""
        return self.ray is None and self.processes == 1


def run_jobs(
    fn: Callable[..., Any],
    jobs: Sequence[tuple],
    names: Sequence[str],
    cfg: ExecutorConfig,
    log: Log | None = None,
    on_result: OnResult | None = None,
    progress: ProgressBar | None = None,
) -> list[Any]:
    """``fn(*job)`` of every job, in job order (module docstring); ``names`` say which job is
    which in the log and in errors; ``on_result(index, result)`` is called as each job's result
    comes back; ``progress`` shows done of total jobs with the running and failed ones. ``fn``
    must be importable (a module-level function)."""
    log = log or (lambda message: None)
    if cfg.serial or (cfg.ray is None and len(jobs) == 1):  # one job gains nothing from a process
        results = []
        for index, job in enumerate(jobs):
            with _job_threads():
                results.append(fn(*job))
            if on_result:
                on_result(index, results[-1])
            if progress:
                progress(index + 1, len(jobs))
        return results
    backend = _RayTasks(cfg) if cfg.ray is not None else _Processes(cfg, _modules(fn, jobs))
    return _Scheduler(backend, fn, jobs, names, cfg, log, on_result, progress).run()


def sample_set_builder(cfg: ExecutorConfig, log: Log | None = None) -> BuildMany | None:
    """The ``build_many`` of ``scenarios.stream.stream_samples`` on ``cfg``'s workers (None
    when jobs run in this process). Jobs whose source lives in the caller's script
    (``__main__``, which a worker process cannot import) run one after another here."""
    if cfg.serial:
        return None

    def build_many(jobs: list[SampleJob]) -> list[bytes]:
        in_script = any(source_module == "__main__" for *_, source_module in jobs)
        names = [f"{spec} (seed {seed})" for spec, seed, *_ in jobs]
        return run_jobs(sample_set_bytes, jobs, names, ExecutorConfig(1) if in_script else cfg, log)

    return build_many


@contextlib.contextmanager
def _job_threads() -> Iterator[None]:
    """A job's torch threads, ``JOB_THREADS``, also while an online run fits its MDNs."""
    previous = torch.get_num_threads()
    torch.set_num_threads(JOB_THREADS)
    try:
        with fits_on_torch_threads():
            yield
    finally:
        torch.set_num_threads(previous)


def _outcome(fn: Callable[..., Any], job: tuple) -> tuple[str, Any, list]:
    """Run one job in a worker: ("ok", result) or ("error", exception), with the warnings it
    raised (the driver warns them, each once)."""
    with warnings.catch_warnings(record=True) as caught, _job_threads():
        warnings.simplefilter("always")
        try:
            result = ("ok", fn(*job))
        except BaseException as exc:  # noqa: BLE001 - the driver raises it, as a serial run would
            result = ("error", exc)
    return (*result, [(w.category, str(w.message)) for w in caught])


def _modules(fn: Callable[..., Any], jobs: Sequence[tuple]) -> list[str]:
    """The modules a job process needs: this one's, the commands' jobs' (``JOB_MODULES``: the
    first call of a process decides what its workers' server holds), ``fn``'s, those of
    functions in the jobs' arguments (a user's sweep) and the scenario sources'."""
    functions = [fn, *(arg for job in jobs[:1] for arg in job if callable(arg))]
    names = [WORKER_SIGNALS, __name__, *JOB_MODULES]
    names += [getattr(f, "__module__", None) for f in functions]
    names += SOURCES.values()
    return list(dict.fromkeys(n for n in names if n and n != "__main__"))


def _worker_main(conn: Connection) -> None:
    """A local worker process: run the jobs the driver sends, one at a time, and send each
    outcome back, until the driver sends None or goes away. Ctrl-C at a terminal (and SIGTERM
    or SIGHUP sent to the process group) reaches every process; the driver alone answers it, by
    cancelling the jobs."""
    ignore_stop_signals()
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        outcome = _outcome(*message)
        try:
            conn.send(outcome)
        except OSError:  # the driver went away (it was stopped): nobody waits for the outcome
            return


class _Processes:
    """Local jobs on at most ``cfg.processes`` worker processes, each running one job at a
    time and kept for the next (a job pays no process start or imports). Workers fork from a
    server that imported the jobs' modules once (``preload``; a server started earlier in this
    process keeps its own). A worker that dies takes only its job with it; the next job gets a
    new worker."""

    def __init__(self, cfg: ExecutorConfig, preload: list[str]) -> None:
        self.capacity = cfg.processes
        self.context = multiprocessing.get_context("forkserver")
        self.context.set_forkserver_preload(preload)
        self.idle: list[tuple[Connection, multiprocessing.Process]] = []
        self.running: dict[Connection, multiprocessing.Process] = {}

    def start(self, fn: Callable[..., Any], job: tuple) -> Connection:
        conn, process = self.idle.pop() if self.idle else self._new_worker()
        conn.send((fn, job))
        self.running[conn] = process
        return conn

    def _new_worker(self) -> tuple[Connection, multiprocessing.Process]:
        parent, child = self.context.Pipe(duplex=True)
        process = self.context.Process(target=_worker_main, args=(child,), name="simloop-worker")
        with caller_hidden():
            process.start()
        child.close()
        return parent, process

    def finished(self, handles: list[Connection]) -> list[Connection]:
        return list(wait(handles))

    def outcome(self, handle: Connection) -> tuple[str, Any, list] | str:
        """The job's outcome, or why its worker process died. The worker counts as running
        until its outcome is in: a stop signal during the receive leaves it to ``cancel``."""
        process = self.running[handle]
        try:
            outcome = handle.recv()
        except (EOFError, OSError):
            del self.running[handle]
            handle.close()
            process.join()
            return f"its process died (exit code {process.exitcode})"
        del self.running[handle]
        self.idle.append((handle, process))
        return outcome

    def cancel(self) -> None:
        """Kill the workers of the jobs still running (with their own processes)."""
        for handle, process in self.running.items():
            _kill_tree(process.pid)
            process.join()
            handle.close()
        self.running.clear()

    def close(self) -> None:
        """Let the idle workers go."""
        for conn, process in self.idle:
            with contextlib.suppress(OSError):
                conn.send(None)
            process.join(timeout=10)
            if process.is_alive():
                _kill_tree(process.pid)
                process.join()
            conn.close()
        self.idle.clear()


def _kill_tree(pid: int) -> None:
    """Kill process ``pid`` and every process below it (a job's simulator workers)."""
    try:
        root = psutil.Process(pid)
        tree = [*root.children(recursive=True), root]
    except psutil.NoSuchProcess:
        return
    for process in tree:
        with contextlib.suppress(psutil.NoSuchProcess):
            process.kill()


def ray_module():
    """The ``ray`` package, or a one-line SimloopError naming the extra that installs it."""
    try:
        import ray
    except ImportError:
        raise SimloopError(f"--ray: Ray is not installed; install it with {RAY_EXTRA}") from None
    return ray


def connect_ray(cfg: ExecutorConfig):
    """This process's connection to ``cfg.ray`` (started or joined once, shut down at exit)."""
    ray = ray_module()
    if ray.is_initialized():
        return ray
    quiet = {"include_dashboard": False, "log_to_driver": False, "logging_level": "ERROR"}
    try:
        with kept_stop_handlers():
            if cfg.ray == "local":  # a new one, even beside a cluster that `ray start` runs
                ray.init(address="local", num_cpus=cfg.processes, **quiet)
            else:
                ray.init(address=cfg.ray, **quiet)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise SimloopError(
            f"--ray {cfg.ray}: cannot reach a Ray cluster ({reason}); start one with "
            f"`ray start --head`, or run with --ray local"
        ) from None
    atexit.register(ray.shutdown)
    return ray


class _RayTasks:
    """Jobs as Ray tasks of one CPU each; a task whose worker dies is failed, not retried, by
    Ray (the scheduler retries it, so retries are counted the same way as locally)."""

    def __init__(self, cfg: ExecutorConfig) -> None:
        self.ray = connect_ray(cfg)
        self.capacity = max(1, int(self.ray.cluster_resources().get("CPU", 1)))
        self.task = self.ray.remote(num_cpus=1, max_retries=0)(_outcome)
        self.running: set = set()

    def start(self, fn: Callable[..., Any], job: tuple):
        handle = self.task.remote(fn, job)
        self.running.add(handle)
        return handle

    def finished(self, handles: list) -> list:
        ready, _ = self.ray.wait(handles, num_returns=1)
        return ready

    def outcome(self, handle) -> tuple[str, Any, list] | str:
        try:
            outcome = self.ray.get(handle)
        except self.ray.exceptions.RayTaskError as exc:  # the task could not even start
            raise SimloopError(f"a Ray task failed before its job ran: {exc}") from None
        except self.ray.exceptions.RayError as exc:
            outcome = f"its Ray worker died ({type(exc).__name__})"
        self.running.discard(handle)
        return outcome

    def cancel(self) -> None:
        """Cancel the tasks still running (their workers are killed)."""
        for handle in self.running:
            self.ray.cancel(handle, force=True)
        self.running.clear()

    def close(self) -> None:
        """Nothing to let go: Ray keeps its workers."""


class _Scheduler:
    """Runs jobs on a backend, at most its capacity at a time: retries, warnings, progress."""

    def __init__(self, backend, fn, jobs, names, cfg, log, on_result, progress) -> None:
        self.backend, self.fn, self.jobs, self.names = backend, fn, jobs, names
        self.cfg, self.log, self.on_result, self.progress = cfg, log, on_result, progress
        self.results: list[Any] = [None] * len(jobs)
        self.attempts = [0] * len(jobs)
        self.running: dict[Any, int] = {}
        self.failed: list[str] = []
        self.done = 0
        self.warned: set[tuple[type, str]] = set()

    def run(self) -> list[Any]:
        queue = deque(range(len(self.jobs)))
        try:
            while queue or self.running:
                while queue and len(self.running) < self.backend.capacity:
                    index = queue.popleft()
                    self.running[self.backend.start(self.fn, self.jobs[index])] = index
                self._show()
                for handle in self.backend.finished(list(self.running)):
                    index = self.running.pop(handle)
                    failure = self._collect(index, self.backend.outcome(handle))
                    if failure is None:
                        continue
                    self.attempts[index] += 1
                    if self.attempts[index] <= self.cfg.retries:
                        self.log(
                            f"    {self.names[index]}: {failure}; retry {self.attempts[index]}"
                        )
                        queue.append(index)
                    else:
                        self.failed.append(f"{self.names[index]} ({failure})")
                self._show()
        finally:
            self.backend.cancel()
            self.backend.close()
            self.running.clear()
            if self.progress:
                self.progress.close()
        retried = sum(1 for attempts in self.attempts if attempts)
        if retried:
            self.log(f"    {retried} of {len(self.jobs)} jobs ran again after their process died")
        if self.failed:
            raise SimloopError(
                f"{len(self.failed)} of {len(self.jobs)} jobs failed after {self.cfg.retries} "
                f"retries: {'; '.join(self.failed)}"
            )
        return self.results

    def _collect(self, index: int, outcome: tuple[str, Any, list] | str) -> str | None:
        """Take a finished job's outcome; None, or why its process died."""
        if isinstance(outcome, str):
            return outcome
        kind, payload, caught = outcome
        for category, message in caught:
            if (category, message) not in self.warned:
                self.warned.add((category, message))
                warnings.warn(message, category, stacklevel=2)
        if kind == "error":
            raise payload
        self.results[index] = payload
        self.done += 1
        if self.on_result:
            self.on_result(index, payload)
        self.log(
            f"    {self.names[index]}: done ({self.done} of {len(self.jobs)}, "
            f"{len(self.running)} running)"
        )
        return None

    def _show(self) -> None:
        if self.progress:
            failed = f", {len(self.failed)} failed" if self.failed else ""
            self.progress(self.done, len(self.jobs), f"{len(self.running)} running{failed}")
