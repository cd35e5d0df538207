"""INTERACTION parsing throughput: rows of track files turned into Tracks per second.

Run: ``.venv/bin/python bench/raw_interaction.py [--seconds 3]``; prints JSON. Generates a
v1.0-layout fixture of about 1.2 M rows (one recording: a vehicle and a pedestrian file) in a
temporary folder, then opens it with the INTERACTION source repeatedly. The baseline, timed
in the same run, is a bare ``pyarrow.csv.read_csv`` of the same files (parsing only: no checks,
no id mapping, no Tracks).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import pyarrow.csv as pacsv

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from scenarios.interaction import SOURCE  # noqa: E402
from tests.scenarios.interaction_fixtures import FixtureSpec, write_v10  # noqa: E402


@dataclass(frozen=True)
class BenchConfig:
    """Size of the generated recording."""

    n_vehicles: int = 4000
    n_pedestrians: int = 200
    track_frames: int = 300
    scenario: str = "DR_BENCH_Roundabout"
    seed: int = 0


def _timed(run) -> float:
    """Seconds one ``run()`` call takes."""
    start = time.perf_counter()
    run()
    return time.perf_counter() - start


def _interleaved(runs: list, seconds: float) -> list[list[float]]:
    """Durations of each of ``runs``, called in turn for at least ``seconds`` (once at least)."""
    durations: list[list[float]] = [[] for _ in runs]
    deadline = time.perf_counter() + seconds
    while not durations[0] or time.perf_counter() < deadline:
        for run, spent in zip(runs, durations, strict=True):
            spent.append(_timed(run))
    return durations


def measure(seconds: float = 3.0, config: BenchConfig | None = None) -> dict:
    """Wall-clock rows/s (median run) of the source and of bare read_csv, and their ratio."""
    config = config or BenchConfig()
    spec = FixtureSpec(
        n_vehicles=config.n_vehicles,
        n_pedestrians=config.n_pedestrians,
        track_frames=config.track_frames,
        seed=config.seed,
    )
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        written = write_v10(root, config.scenario, n_recordings=1, spec=spec)
        rows = sum(len(r["x"]) for r in written.values())
        files = sorted((root / "recorded_trackfiles" / config.scenario).iterdir())
        options = {"interaction_root": folder}

        def parse() -> None:
            tracks = list(SOURCE.open(config.scenario, {"agents": "all"}, 0, options, 0))
            if sum(len(t) for t in tracks) != rows:
                raise RuntimeError("the source lost rows of the benchmark fixture")

        def read_only() -> None:
            for path in files:
                pacsv.read_csv(path)

        source, baseline = _interleaved([parse, read_only], seconds)
    return {
        "interaction_rows_per_s": rows / statistics.median(source),
        "interaction_raw_rows_per_s": rows / statistics.median(baseline),
        "interaction_ratio": statistics.median(baseline) / statistics.median(source),
    }


def main() -> None:
    """Print the measurement as one JSON object."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="time budget, seconds")
    args = parser.parse_args()
    print(json.dumps(measure(args.seconds)))


if __name__ == "__main__":
    main()
