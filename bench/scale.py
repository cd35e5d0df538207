"""Scale-out: the same jobs serially, on 2 local worker processes and as Ray tasks on 2 CPUs.

Measured in one run: the generation of 8 highway-env and SUMO variants (``sample_set_bytes``,
the job of ``simloop generate``) and a 4-run stress sweep (``simloop stress``'s runs), each
serially, with ``--workers 2`` and with ``--ray local`` (2 CPUs); Ray's cost per task on empty
tasks and on payloads the size of a generated sample set, beside the local processes' cost; and
from these figures the projected time of a 500-variant generation and a 120-run sweep on 1, 8
and 64 machines like this one (assumptions in ``PROJECTION_ASSUMPTIONS``).
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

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
        "--stress-seconds", type=float, default=20.0, help="simulated seconds per scenario"
    )


def _empty() -> None:
    return None


def _payload(size: int) -> bytes:
    return bytes(size)


def _timed(fn, jobs, names, cfg: ExecutorConfig) -> tuple[float, list]:
    started = time.perf_counter()
    results = run_jobs(fn, jobs, names, cfg)
    return time.perf_counter() - started, results


def _generation_jobs(samples: int) -> list[tuple]:
    cfg = WindowConfig(samples_per_scenario=samples)
    specs = [parse_spec(text) for text in GENERATION]
    return [(spec, 1000 + i, cfg, {}, SOURCES[spec.source]) for i, spec in enumerate(specs)]


def _stress_jobs(seconds: float):
    stream = Stream(tuple(StreamItem(parse_spec(text)) for text in STRESS_STREAM))
    loop = LoopConfig(seconds_per_scenario=seconds)
    sweep = stress_sweep(
        stream,
        ["abrupt", "recurring"],
        ["vanilla", "dgsm"],
        0,
        loop,
        ONLINE_TRAINING,
        OnlineConfig(),
    )
    return sweep


def _run_figures(files: dict[str, bytes]) -> dict:
    return reproducible(json.loads(files[METRICS_FILE]))


def _sweep_seconds(sweep, cfg: ExecutorConfig) -> tuple[float, list]:
    with tempfile.TemporaryDirectory() as folder:
        started = time.perf_counter()
        results = sweep.run(Path(folder), cfg, use_cache=False)
        return time.perf_counter() - started, results


def _overhead(fn, jobs, cfg: ExecutorConfig, slots: int) -> float:
    """Seconds a job slot spends per task beyond the task's own work (the tasks do none)."""
    seconds, _ = _timed(fn, jobs, [str(i) for i in range(len(jobs))], cfg)
    return seconds * slots / len(jobs)


def _projection(jobs: int, slot_seconds: float) -> dict:
    """Projected seconds of ``jobs`` jobs taking ``slot_seconds`` of a job slot each, on each
    of ``MACHINES``."""
    return {
        str(machines): round(math.ceil(jobs / (machines * CORES)) * slot_seconds, 1)
        for machines in MACHINES
    }


def run(args: argparse.Namespace) -> dict:
    samples = getattr(args, "samples", 1000)
    stress_seconds = getattr(args, "stress_seconds", 20.0)
    serial, workers2 = ExecutorConfig(1), ExecutorConfig(CORES)
    ray2 = ExecutorConfig(CORES, ray="local")
    connect_ray(ray2)
    jobs = _generation_jobs(samples)
    names = [f"{spec} (seed {seed})" for spec, seed, *_ in jobs]
    generation = {}
    outputs = {}
    for label, cfg in (("serial", serial), ("workers2", workers2), ("ray2", ray2)):
        generation[label], outputs[label] = _timed(sample_set_bytes, jobs, names, cfg)
    sweep = _stress_jobs(stress_seconds)
    stress = {}
    runs = {}
    for label, cfg in (("serial", serial), ("workers2", workers2), ("ray2", ray2)):
        stress[label], runs[label] = _sweep_seconds(sweep, cfg)
    payload = max(len(data) for data in outputs["serial"])
    empty = [() for _ in range(40)]
    overhead = {
        "ray_empty": _overhead(_empty, empty, ray2, CORES),
        "ray_payload": _overhead(_payload, [(payload,)] * 40, ray2, CORES),
        "process_empty": _overhead(_empty, empty, workers2, CORES),
        "process_payload": _overhead(_payload, [(payload,)] * 40, workers2, CORES),
    }
    gen_speedup = {k: generation["serial"] / generation[k] for k in ("workers2", "ray2")}
    stress_speedup = {k: stress["serial"] / stress[k] for k in ("workers2", "ray2")}
    same_runs = all(
        _run_figures(files) == _run_figures(serial_files)
        for label in ("workers2", "ray2")
        for files, serial_files in zip(runs[label], runs["serial"], strict=True)
    )
    return {
        "generation_variants": len(jobs),
        "generation_samples_per_variant": samples,
        "generation_seconds": {k: round(v, 2) for k, v in generation.items()},
        "speedup_workers2_generation": round(gen_speedup["workers2"], 3),
        "speedup_ray2_generation": round(gen_speedup["ray2"], 3),
        "generation_identical_bytes": outputs["workers2"] == outputs["serial"] == outputs["ray2"],
        "stress_runs": len(sweep.jobs),
        "stress_seconds_per_scenario": stress_seconds,
        "stress_seconds": {k: round(v, 2) for k, v in stress.items()},
        "speedup_workers2_stress": round(stress_speedup["workers2"], 3),
        "speedup_ray2_stress": round(stress_speedup["ray2"], 3),
        "stress_runs_identical": same_runs,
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
