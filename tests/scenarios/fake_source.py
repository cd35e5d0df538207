"""A tiny simulated source for tests of streams, caching and the CLI: straight-lane traffic.

Registered by tests with ``monkeypatch.setitem(scenarios.spec.SOURCES, "fake", __name__)``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import numpy as np

from scenarios.spec import Param, ScenarioDef, Value
from scenarios.tracks import Tracks


def car_tracks(cols: dict[str, list], **meta) -> Tracks:
    """Tracks of cars from columns track_id, frame, x, y, ego: 4.5 x 1.8 m, heading 0 and no
    velocities (nothing reads them in these tests)."""
    kinds = {"track_id": np.int64, "frame": np.int64, "ego": bool, "x": float, "y": float}
    rows = {k: np.asarray(cols[k], dtype=kind) for k, kind in kinds.items()}
    n = len(rows["track_id"])
    zeros = np.zeros(n)
    rows |= {
        "vx": zeros,
        "vy": zeros,
        "heading": zeros,
        "length": zeros + 4.5,
        "width": zeros + 1.8,
        "agent_type": np.zeros(n, dtype=int),
    }
    return Tracks.from_rows(rows, **meta)


class _Run:
    """Endless chunks: a vehicle enters each frame with probability ``rate``, lives ``life``."""

    faults = 0
    last_fault = None

    def __init__(
        self, params: Mapping[str, Value], seed: int, chunk_frames: int, weave: bool = False
    ) -> None:
        self.weave = weave
        self.rng = np.random.default_rng(seed)
        self.rate, self.speed = float(params["rate"]), float(params["speed"])
        self.fail_after = int(params["fail_after"])
        self.chunks = 0
        self.chunk_frames = chunk_frames
        self.frame = 0
        self.next_id = 0
        self.alive: list[tuple[int, int, float]] = []
        self.faults = 0
        self.closed = False

    def __iter__(self) -> Iterator[Tracks]:
        return self

    def __next__(self) -> Tracks:
        self.chunks += 1
        if self.fail_after and self.chunks > self.fail_after:
            raise RuntimeError("simulated simulator crash")
        cols: dict[str, list] = {k: [] for k in ("track_id", "frame", "x", "y", "ego")}
        for _ in range(self.chunk_frames):
            if self.rng.random() < self.rate:
                self.alive.append(
                    (self.next_id, self.frame, self.speed * self.rng.uniform(0.8, 1.2))
                )
                self.next_id += 1
            self.alive = [v for v in self.alive if self.frame - v[1] < 150]
            oldest = min((v[0] for v in self.alive), default=-1)
            for tid, born, speed in self.alive:
                cols["ego"].append(tid == oldest)
                cols["track_id"].append(tid)
                cols["frame"].append(self.frame)
                cols["x"].append(speed * 0.1 * (self.frame - born))
                age = self.frame - born
                cols["y"].append(3.5 * (tid % 3) + (2.0 * np.sin(0.05 * age) if self.weave else 0))
            self.frame += 1
        lanes = tuple(np.array([[0.0, 3.5 * k], [300.0, 3.5 * k]]) for k in range(3))
        return car_tracks(
            cols,
            scenario="weave" if self.weave else "lanes",
            source="fake",
            recording="run",
            map_lines=lanes,
        )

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
            Param("fail_after", 0, "raise after this many chunks (0: never)", 0, 1000),
        )
        return {
            "lanes": ScenarioDef("lanes", "straight lanes", params),
            "weave": ScenarioDef("weave", "lanes whose vehicles drift sideways", params),
        }

    def open(self, scenario, params, seed, options, chunk_frames) -> _Run:
        return _Run(params, seed, chunk_frames, weave=scenario == "weave")


SOURCE = FakeSource()
