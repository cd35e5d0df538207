"""A tiny simulated source for tests of streams, caching and the CLI: straight-lane traffic.

Registered by tests with ``monkeypatch.setitem(scenarios.spec.SOURCES, "fake", __name__)``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import numpy as np

from scenarios.spec import Param, ScenarioDef, Value
from scenarios.tracks import Tracks


class _Run:
    """Endless chunks: a vehicle enters each frame with probability ``rate``, lives ``life``."""

    def __init__(self, params: Mapping[str, Value], seed: int, chunk_frames: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.rate, self.speed = float(params["rate"]), float(params["speed"])
        self.chunk_frames = chunk_frames
        self.frame = 0
        self.next_id = 0
        self.alive: list[tuple[int, int, float]] = []
        self.faults = 0
        self.closed = False

    def __iter__(self) -> Iterator[Tracks]:
        return self

    def __next__(self) -> Tracks:
        cols: dict[str, list] = {k: [] for k in ("track_id", "frame", "x", "y")}
        for _ in range(self.chunk_frames):
            if self.rng.random() < self.rate:
                self.alive.append((self.next_id, self.frame, self.speed * self.rng.uniform(0.8, 1.2)))
                self.next_id += 1
            self.alive = [v for v in self.alive if self.frame - v[1] < 150]
            for tid, born, speed in self.alive:
                cols["track_id"].append(tid)
                cols["frame"].append(self.frame)
                cols["x"].append(speed * 0.1 * (self.frame - born))
                cols["y"].append(3.5 * (tid % 3))
            self.frame += 1
        n = len(cols["track_id"])
        rows = {k: np.asarray(v) for k, v in cols.items()}
        zeros = np.zeros(n)
        rows |= {"vx": zeros, "vy": zeros, "heading": zeros, "length": zeros + 4.5,
                 "width": zeros + 1.8, "agent_type": np.zeros(n, dtype=int)}
        return Tracks.from_rows(rows, scenario="lanes", source="fake", recording="run")

    def close(self) -> None:
        self.closed = True


class FakeSource:
    name = "fake"
    simulated = True

    def scenarios(self, options: Mapping[str, str]) -> dict[str, ScenarioDef]:
        params = (
            Param("rate", 0.08, "vehicles entering per frame", 0.0, 1.0, vary=(0.05, 0.1)),
            Param("speed", 10.0, "mean speed, m/s", 1.0, 40.0),
            Param("mode", "a", "a label", choices=("a", "b")),
        )
        return {"lanes": ScenarioDef("lanes", "straight lanes", params)}

    def open(self, scenario, params, seed, options, chunk_frames) -> _Run:
        return _Run(params, seed, chunk_frames)


SOURCE = FakeSource()
