"""A source of your own: vehicles circling a ring road, as a simulator simloop can stream.

Run: python docs/examples/my_source.py
"""

import numpy as np

import simloop
from scenarios.spec import Param, ScenarioDef, register_source
from scenarios.tracks import Tracks


class RingRun:
    """Endless chunks of one run: ``vehicles`` cars at their own speeds on a circle."""

    faults, last_fault = 0, None

    def __init__(self, params, seed, chunk_frames):
        rng = np.random.default_rng(seed)
        self.radius, self.chunk, self.frame = float(params["radius"]), chunk_frames, 0
        self.angle = rng.uniform(0, 2 * np.pi, int(params["vehicles"]))
        self.rate = rng.uniform(8.0, 12.0, len(self.angle)) / self.radius  # rad/s

    def __iter__(self):
        return self

    def __next__(self) -> Tracks:
        frames = self.frame + np.arange(self.chunk)
        angle = self.angle[:, None] + self.rate[:, None] * frames * 0.1  # [vehicles, frames]
        ids = np.repeat(np.arange(len(self.angle)), self.chunk)
        x, y = self.radius * np.cos(angle).ravel(), self.radius * np.sin(angle).ravel()
        speed = np.repeat(self.rate * self.radius, self.chunk)
        heading = angle.ravel() + np.pi / 2
        self.frame += self.chunk
        return Tracks(
            ids, np.tile(frames, len(self.angle)), x, y, speed * np.cos(heading),
            speed * np.sin(heading), heading, np.full(len(ids), 4.5), np.full(len(ids), 1.8),
            np.zeros(len(ids), dtype=np.int8), scenario="circle", source="ring",
            recording="run", ego=ids == 0,
        )  # fmt: skip

    def close(self):
        pass


class RingSource:
    name, simulated = "ring", True

    def scenarios(self, options):
        radius = Param("radius", 40.0, "ring radius, m", 10.0, 200.0, vary=(30.0, 60.0))
        vehicles = Param("vehicles", 8, "vehicles on the ring", 2, 50)
        return {"circle": ScenarioDef("circle", "cars circling a ring", (radius, vehicles))}

    def open(self, scenario, params, seed, options, chunk_frames):
        return RingRun(params, seed, chunk_frames)


SOURCE = RingSource()
register_source("ring", __name__)
# use_cache=False: the cache keys a sample set by spec and seed, not by your source's code
samples = simloop.generate("ring:circle?radius=25,ring:circle", samples=200, use_cache=False)
print(len(samples), "samples of", ", ".join(samples.scenarios))
