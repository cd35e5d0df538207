"""Benchmark: vehicle records per CPU-second of the SUMO source against a raw libsumo loop.

Both sides run the same dense grid variant with the same seed (run 0) over the same steps
after the same warm-up, so they read exactly the same records. The harness side counts the
CPU time of this process and of its worker; the raw side steps libsumo in this process and
reads x, y, angle and speed of every vehicle with plain getters.

Run: ``.venv/bin/python bench/raw_sumo.py [seconds]`` prints the JSON of ``measure``.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass

import psutil

from scenarios.spec import Spec
from scenarios.sumo import SOURCE
from scenarios.sumo.worker import import_libsumo, sumo_command


@dataclass(frozen=True)
class BenchSetup:
    """The scenario both loops run: a dense grid with plenty of vehicles."""

    scenario: str = "grid"
    seed: int = 7
    chunk_frames: int = 100
    given: tuple[tuple[str, float | int | str], ...] = (
        ("size", 5),
        ("block", 100.0),
        ("lanes", 2),
        ("control", "traffic_light"),
        ("flow", 6000.0),
    )


def _process_cpu_s(process: psutil.Process) -> float:
    times = process.cpu_times()
    return times.user + times.system


def measure(seconds: float = 5.0, setup: BenchSetup | None = None) -> dict:
    """Records per CPU-second of the harness and of the raw loop, and their ratio."""
    setup = setup or BenchSetup()
    params = Spec(SOURCE.name, setup.scenario, setup.given).resolve(setup.seed)
    options: dict[str, str] = {}
    plan = SOURCE.plan(setup.scenario, params, setup.seed, options, setup.chunk_frames)

    with SOURCE.open(setup.scenario, params, setup.seed, options, setup.chunk_frames) as stream:
        next(stream)
        worker = psutil.Process(stream.worker_pid)
        cpu_start = time.process_time() + _process_cpu_s(worker)
        wall_start = time.perf_counter()
        harness_records = chunks = 0
        while time.process_time() + _process_cpu_s(worker) - cpu_start < seconds:
            harness_records += len(next(stream))
            chunks += 1
        harness_cpu = time.process_time() + _process_cpu_s(worker) - cpu_start
        harness_wall = time.perf_counter() - wall_start

    libsumo = import_libsumo()
    request = plan.request(0, 0, 0)
    libsumo.start(sumo_command(request))
    vehicle = libsumo.vehicle
    for _ in range(request.warmup_steps + setup.chunk_frames):
        libsumo.simulationStep()
    raw_records = 0
    cpu_start = time.process_time()
    wall_start = time.perf_counter()
    for _ in range(chunks * setup.chunk_frames):
        libsumo.simulationStep()
        for vehicle_id in vehicle.getIDList():
            vehicle.getPosition(vehicle_id)
            vehicle.getAngle(vehicle_id)
            vehicle.getSpeed(vehicle_id)
            raw_records += 1
    raw_cpu = time.process_time() - cpu_start
    raw_wall = time.perf_counter() - wall_start
    libsumo.close()

    harness_rate = harness_records / harness_cpu
    raw_rate = raw_records / raw_cpu
    return {
        "sumo_records_per_s": harness_rate,
        "sumo_raw_records_per_s": raw_rate,
        "sumo_ratio": harness_rate / raw_rate,
        "sumo_wall_records_per_s": harness_records / harness_wall,
        "sumo_raw_wall_records_per_s": raw_records / raw_wall,
        "sumo_records": harness_records,
        "sumo_raw_records": raw_records,
        "sumo_vehicles_per_frame": harness_records / (chunks * setup.chunk_frames),
    }


if __name__ == "__main__":
    print(json.dumps(measure(float(sys.argv[1]) if len(sys.argv) > 1 else 5.0), indent=2))
