"""Scale-out: the same jobs serially, on 2 local worker processes and as Ray tasks on 2 CPUs.

Measured in one run: the generation of 8 highway-env and SUMO variants (``sample_set_bytes``,
the job of ``simloop generate``; their SUMO networks built beforehand) and a stress sweep
(``simloop stress``'s runs: 2 perturbations x ``STRESS_STRATEGIES``, 4 runs), each serially,
with ``--workers 2`` and with ``--ray local`` (2 CPUs); Ray's cost per task on empty tasks and
on payloads the size of a generated sample set, beside the local processes' cost; and from
these figures the projected time of a 500-variant generation and a 120-run sweep on 1, 8 and
64 machines like this one (assumptions in ``PROJECTION_ASSUMPTIONS``). Each mode's start-up,
paid once a command (a local Ray, the local workers' server importing the jobs' modules), is
measured apart (``start_seconds``).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

from dgsm.online import ONLINE_TRAINING, OnlineConfig
from scenarios.spec import SOURCES, parse_spec
from scenarios.stream import Stream, StreamItem, sample_set_bytes
from scenarios.windows import WindowConfig
from simloop.executor import ExecutorConfig, connect_ray, run_jobs
from simloop.loop import LoopConfig
from simloop.metrics import reproducible
from simloop.report import METRICS_FILE
from simloop.stress import stress_sweep

GENERATION = (
    "highway:merge",
    "highway:roundabout",
    "highway:intersection",
    "highway:highway",
    "sumo:merge",
    "sumo:roundabout",
    "sumo:intersection",
    "sumo:grid",
)
STRESS_STREAM = ("highway:merge", "highway:roundabout")
STRESS_STRATEGIES = ("vanilla", "dgsm")
MACHINES = (1, 8, 64)
CORES = 2
PROJECTION_ASSUMPTIONS = (
    "machines like this one (2 cores, one job per core); jobs as long as the measured mean; "
    "the measured 2-CPU Ray efficiency holds on every machine (no shared-disk or network "
    "bottleneck: results travel through Ray's object store to one driver, which writes them); "
    "a job slot takes per job the measured time of a job on Ray with 2 CPUs (its scheduling and "
    "transfer included); the last wave of jobs may be partly empty"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--samples", type=int, default=1000, help="samples per generated variant")
    parser.add_argument(
        "--variants", type=int, default=len(GENERATION), help="variants generated (at most 8)"
    )
    parser.add_argument(
        "--stress-seconds", type=float, default=30.0, help="simulated seconds per scenario"
    )
    parser.add_argument(
        "--stress-strategies",
        default=",".join(STRESS_STRATEGIES),
        help="the sweep's strategies, comma-separated (with 2 perturbations, 2 runs each)",
    )


def _empty() -> None:
    return None


def _payload(size: int) -> bytes:
    return bytes(size)


class _Stamps:
    """A progress callback that notes when each job finished (serial runs: each job's time)."""

    def __init__(self) -> None:
        self.started = time.perf_counter()
        self.stamps: list[float] = []

    def __call__(self, done: int, total: int, note: str = "") -> None:
        while len(self.stamps) < done:
            self.stamps.append(time.perf_counter())

    def close(self) -> None:
        return None

    @property
    def job_seconds(self) -> list[float]:
        return list(np.diff([self.started, *self.stamps]))


def _spin(n: int) -> int:
    total = 0
    for i in range(n):
        total += i * i
    return total


def machine_parallel_speedup(n: int = 10_000_000) -> float:
    """The machine's own limit: a CPU-bound loop twice in one process over once in each of
    ``CORES`` processes of a plain multiprocessing pool."""
    started = time.perf_counter()
    for _ in range(CORES):
        _spin(n)
    serial = time.perf_counter() - started
    with multiprocessing.get_context("forkserver").Pool(CORES) as pool:
        pool.map(_spin, [1] * CORES)  # the pool's processes started
        started = time.perf_counter()
        pool.map(_spin, [n] * CORES)
        return serial / (time.perf_counter() - started)


def _busy_cpu_seconds() -> float:
    """CPU seconds every core of the machine spent busy so far."""
    times = psutil.cpu_times()
    return times.user + times.system + getattr(times, "nice", 0.0)


def _measured(work) -> tuple[float, float, list[float], object]:
    """Run ``work(progress)``: wall seconds, cores in use on average, seconds of each job (as
    the progress callback saw them finish), and what ``work`` returned."""
    stamps = _Stamps()
    busy = _busy_cpu_seconds()
    result = work(stamps)
    wall = time.perf_counter() - stamps.started
    return wall, (_busy_cpu_seconds() - busy) / wall, stamps.job_seconds, result


def _limits(job_seconds: list[float], cores_used: float) -> dict:
    """What bounds the speedup on ``CORES`` slots of jobs that took ``job_seconds`` serially
    while the machine used ``cores_used`` cores: the best schedule of those jobs, and the cores
    the serial run left idle (a SUMO job runs its simulator in a process beside the windowing;
    a job's D-GSM fits keep its one thread, ``simloop.executor.JOB_THREADS``)."""
    total = sum(job_seconds)
    schedule = total / max(total / CORES, max(job_seconds))
    cores = CORES / max(cores_used, 1.0)
    return {
        "serial_cores_used": round(cores_used, 3),
        "schedule_bound": round(schedule, 3),
        "cores_bound": round(cores, 3),
        "limit": round(min(schedule, cores), 3),
    }


def _generation_jobs(samples: int, variants: int) -> list[tuple]:
    cfg = WindowConfig(samples_per_scenario=samples)
    specs = [parse_spec(text) for text in GENERATION[:variants]]
    return [(spec, 1000 + i, cfg, {}, SOURCES[spec.source]) for i, spec in enumerate(specs)]


def _stress_jobs(seconds: float, strategies: list[str]):
    stream = Stream(tuple(StreamItem(parse_spec(text)) for text in STRESS_STREAM))
    loop = LoopConfig(seconds_per_scenario=seconds)
    sweep = stress_sweep(
        stream,
        ["abrupt", "recurring"],
        strategies,
        0,
        loop,
        ONLINE_TRAINING,
        OnlineConfig(),
    )
    return sweep


def _run_figures(files: dict[str, bytes]) -> dict:
    return reproducible(json.loads(files[METRICS_FILE]))


def _sweep(sweep, cfg: ExecutorConfig, progress) -> list:
    with tempfile.TemporaryDirectory() as folder:
        return sweep.run(Path(folder), cfg, use_cache=False, progress=progress)


def _overhead(fn, jobs, cfg: ExecutorConfig, slots: int) -> float:
    """Seconds a job slot spends per task beyond the task's own work (the tasks do none)."""
    started = time.perf_counter()
    run_jobs(fn, jobs, [str(i) for i in range(len(jobs))], cfg)
    return (time.perf_counter() - started) * slots / len(jobs)


def _projection(jobs: int, slot_seconds: float) -> dict:
    """Projected seconds of ``jobs`` jobs taking ``slot_seconds`` of a job slot each, on each
    of ``MACHINES``."""
    return {
        str(machines): round(math.ceil(jobs / (machines * CORES)) * slot_seconds, 1)
        for machines in MACHINES
    }


def _mode_figures(what: str, seconds: dict[str, float], limit: dict) -> dict:
    """Seconds per mode, the speedups over serial, and the fraction of ``limit`` reached."""
    speedup = {mode: seconds["serial"] / seconds[mode] for mode in ("workers2", "ray2")}
    return {
        f"{what}_seconds": {mode: round(value, 2) for mode, value in seconds.items()},
        f"speedup_workers2_{what}": round(speedup["workers2"], 3),
        f"speedup_ray2_{what}": round(speedup["ray2"], 3),
        f"{what}_limits": limit,
        f"fraction_of_limit_workers2_{what}": round(speedup["workers2"] / limit["limit"], 3),
    }


def run(args: argparse.Namespace) -> dict:
    samples = getattr(args, "samples", 1000)
    stress_seconds = getattr(args, "stress_seconds", 30.0)
    strategies = getattr(args, "stress_strategies", ",".join(STRESS_STRATEGIES)).split(",")
    serial, workers2 = ExecutorConfig(1), ExecutorConfig(CORES)
    ray2 = ExecutorConfig(CORES, ray="local")
    started = time.perf_counter()  # each mode's fixed start-up, once a command: apart
    connect_ray(ray2)
    ray_start = time.perf_counter() - started
    started = time.perf_counter()
    run_jobs(_empty, [()] * CORES, ["start"] * CORES, workers2)
    pool_start = time.perf_counter() - started
    variants = getattr(args, "variants", len(GENERATION))
    jobs = _generation_jobs(samples, variants)
    names = [f"{spec} (seed {seed})" for spec, seed, *_ in jobs]
    # SUMO networks are built once per variant and cached: built here, before any timing
    sumo = [i for i, (spec, *_) in enumerate(jobs) if spec.source == "sumo"]
    if sumo:
        small = _generation_jobs(20, variants)
        run_jobs(sample_set_bytes, [small[i] for i in sumo], [names[i] for i in sumo], serial)
    machine = machine_parallel_speedup()
    modes = (("serial", serial), ("workers2", workers2), ("ray2", ray2))
    generation, outputs, limits, cores_used = {}, {}, {}, {"generation": {}, "stress": {}}
    for label, cfg in modes:
        wall, cores, job_seconds, outputs[label] = _measured(
            lambda bar, cfg=cfg: run_jobs(sample_set_bytes, jobs, names, cfg, progress=bar)
        )
        generation[label] = wall
        cores_used["generation"][label] = round(cores, 3)
        if label == "serial":
            limits["generation"] = _limits(job_seconds, cores)
    sweep = _stress_jobs(stress_seconds, strategies)
    stress, runs = {}, {}
    for label, cfg in modes:
        wall, cores, job_seconds, runs[label] = _measured(
            lambda bar, cfg=cfg: _sweep(sweep, cfg, bar)
        )
        stress[label] = wall
        cores_used["stress"][label] = round(cores, 3)
        if label == "serial":
            limits["stress"] = _limits(job_seconds, cores)
    payload = max(len(data) for data in outputs["serial"])
    empty = [() for _ in range(40)]
    overhead = {
        "ray_empty": _overhead(_empty, empty, ray2, CORES),
        "ray_payload": _overhead(_payload, [(payload,)] * 40, ray2, CORES),
        "process_empty": _overhead(_empty, empty, workers2, CORES),
        "process_payload": _overhead(_payload, [(payload,)] * 40, workers2, CORES),
    }
    same_runs = all(
        _run_figures(files) == _run_figures(serial_files)
        for label in ("workers2", "ray2")
        for files, serial_files in zip(runs[label], runs["serial"], strict=True)
    )
    return {
        "machine_parallel_speedup": round(machine, 3),
        "generation_variants": len(jobs),
        "generation_samples_per_variant": samples,
        **_mode_figures("generation", generation, limits["generation"]),
        "generation_identical_bytes": outputs["workers2"] == outputs["serial"] == outputs["ray2"],
        "stress_runs": len(sweep.jobs),
        "stress_strategies": strategies,
        "stress_seconds_per_scenario": stress_seconds,
        **_mode_figures("stress", stress, limits["stress"]),
        "stress_runs_identical": same_runs,
        "cores_used": cores_used,
        "cpu_seconds_per_job_vs_serial": {
            what: {
                label: round(
                    seconds[label]
                    * cores_used[what][label]
                    / (seconds["serial"] * cores_used[what]["serial"]),
                    3,
                )
                for label in ("workers2", "ray2")
            }
            for what, seconds in (("generation", generation), ("stress", stress))
        },
        "start_seconds": {"ray": round(ray_start, 2), "workers2": round(pool_start, 2)},
        "payload_bytes": payload,
        "ray_overhead_per_task_s": {
            "empty": round(overhead["ray_empty"], 4),
            "payload": round(overhead["ray_payload"], 4),
        },
        "process_overhead_per_task_s": {
            "empty": round(overhead["process_empty"], 4),
            "payload": round(overhead["process_payload"], 4),
        },
        "projected_seconds": {
            "generation_500_variants": _projection(500, generation["ray2"] * CORES / len(jobs)),
            "stress_120_runs": _projection(120, stress["ray2"] * CORES / len(sweep.jobs)),
        },
        "projection_assumptions": PROJECTION_ASSUMPTIONS,
    }
