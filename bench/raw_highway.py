"""Benchmark: vehicle records per CPU-second of the highway source against the raw highway-env loop.

The raw loop steps the same road the source builds (``road.act(); road.step(1 / sim_hz)`` for
``sim_hz / 10`` sub-steps per frame) and copies every vehicle's position each 0.1 s frame, with
no resets, ids or Tracks. The source adds ego-episode checks, resets, id tagging and Tracks
chunks. Both run on the same scenario and parameters, one after the other, in this process.

Run: ``python -m bench.raw_highway [seconds] [out.json]``; prints the JSON it writes.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from scenarios.highway import SOURCE


@dataclass(frozen=True)
class BenchSettings:
    """What both loops run: scenario, seed and chunk size of the source."""

    scenario: str = "merge"
    seed: int = 0
    chunk_frames: int = 100


def raw_records_per_s(seconds: float, settings: BenchSettings) -> float:
    """Vehicle records per CPU-second of stepping the source's road directly (records/s)."""
    run = SOURCE.open(settings.scenario, {}, settings.seed, {}, settings.chunk_frames)
    try:
        road = run.env.road
        sim_hz = int(SOURCE.scenarios({})[settings.scenario].param("sim_hz").default)
        substeps = round(sim_hz * SOURCE.settings.frame_dt_s)
        dt = 1.0 / sim_hz
        records = 0
        start = time.process_time()
        while time.process_time() - start < seconds:
            for _ in range(substeps):
                road.act()
                road.step(dt)
            records += len([vehicle.position.copy() for vehicle in road.vehicles])
        return records / (time.process_time() - start)
    finally:
        run.close()


def harness_records_per_s(seconds: float, settings: BenchSettings) -> float:
    """Vehicle records per CPU-second of the highway source's Tracks chunks (records/s)."""
    start = time.process_time()
    run = SOURCE.open(settings.scenario, {}, settings.seed, {}, settings.chunk_frames)
    try:
        records = 0
        while time.process_time() - start < seconds:
            records += len(next(run))
        return records / (time.process_time() - start)
    finally:
        run.close()


def measure(seconds: float = 5.0) -> dict:
    """Harness and raw vehicle records per CPU-second (records/s) on merge, and their ratio."""
    settings = BenchSettings()
    raw = raw_records_per_s(seconds, settings)
    harness = harness_records_per_s(seconds, settings)
    return {
        "highway_records_per_s": harness,
        "highway_raw_records_per_s": raw,
        "highway_ratio": harness / raw,
    }


def main(argv: list[str]) -> None:
    """Measure, print the figures as JSON and write them to the optional output path."""
    seconds = float(argv[0]) if argv else 5.0
    text = json.dumps(measure(seconds), indent=2)
    print(text)
    if len(argv) > 1:
        Path(argv[1]).write_text(text + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
