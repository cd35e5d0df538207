"""Benchmark: wall time per tick of logging a realistic online-loop frame to a saved .rrd.

Run ``python bench/rerun_log.py`` (prints JSON); ``measure()`` returns the figures as a dict.
A frame is 30 agents (boxes, labels, 2 s of history) and 30 predictions (4 s mean paths with
1-sigma ellipses and constant-velocity paths), the ground truth of the prediction made 4 s
earlier and three scalars. The baseline logs the same per-agent entities the naive way, one
``log`` call per agent and entity each tick.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import rerun as rr

from scenarios.tracks import FRAME_SECONDS
from simloop.viz import (
    AgentsFrame,
    PredictionsFrame,
    RerunSink,
    VizConfig,
    footprint_outlines,
    sigma_ellipses,
)


@dataclass(frozen=True)
class FrameShape:
    """Sizes of one synthetic tick: agents, predicted agents, observed and future frames."""

    n_agents: int = 30
    n_predicted: int = 30
    obs_frames: int = 20
    fut_frames: int = 40
    dt: float = 0.1
    speed: tuple[float, float] = (5.0, 15.0)
    """Range of agent speeds, m/s."""
    spread: float = 60.0
    """Half-width of the square the agents start in, metres."""


def synthetic_tick(
    rng: np.random.Generator, shape: FrameShape | None = None
) -> tuple[AgentsFrame, np.ndarray, PredictionsFrame, np.ndarray]:
    """Agents (agent 0 the ego), NaN-padded histories [n, obs, 2], predictions, futures [m, fut, 2].

    Agents drive straight at constant speed; agent 1 was seen for only part of the history,
    and the predictions' spread grows with the horizon (metres).
    """
    shape = shape or FrameShape()
    n, m = shape.n_agents, shape.n_predicted
    ids = np.arange(1, n + 1)
    positions = rng.uniform(-shape.spread, shape.spread, (n, 2))
    headings = rng.uniform(-np.pi, np.pi, n)
    velocity = rng.uniform(*shape.speed, (n, 1)) * np.stack([np.cos(headings), np.sin(headings)], 1)
    agents = AgentsFrame(
        ids, positions, headings, np.full(n, 4.5), np.full(n, 1.8), np.arange(n) == 0
    )
    past = np.arange(-shape.obs_frames + 1, 1) * shape.dt
    future = np.arange(1, shape.fut_frames + 1) * shape.dt
    history = positions[:, None] + past[None, :, None] * velocity[:, None]
    history[1, : shape.obs_frames // 4] = np.nan
    futures = positions[:m, None] + future[None, :, None] * velocity[:m, None]
    mean = futures + rng.normal(0.0, 0.3, futures.shape).cumsum(axis=1) * shape.dt
    sigma = np.broadcast_to((0.2 + 0.5 * future)[None, :, None], mean.shape)
    rho = rng.uniform(-0.5, 0.5, (m, shape.fut_frames))
    cv = positions[:m, None] + future[None, :, None] * velocity[:m, None]
    return agents, history, PredictionsFrame(ids[:m], mean, sigma, rho, cv), futures


def _log_per_agent(
    stream: rr.RecordingStream,
    tick: int,
    frame: tuple[AgentsFrame, np.ndarray, PredictionsFrame, np.ndarray],
    shape: FrameShape,
    config: VizConfig,
) -> None:
    """The naive baseline: the same entities and scalars, one log call per agent and entity."""
    agents, history, predictions, futures = frame
    steps = np.rint(np.asarray(config.horizons_s) / FRAME_SECONDS).astype(int)
    horizon_index = steps[steps <= shape.fut_frames] - 1
    stream.set_time("tick", sequence=tick)
    stream.set_time("sim_time", duration=tick * shape.dt)
    outlines = footprint_outlines(agents.positions, agents.headings, agents.lengths, agents.widths)
    for i, track_id in enumerate(agents.track_ids):
        stream.log(
            f"world/agents/{track_id}",
            rr.Points2D(agents.positions[i : i + 1], labels=str(track_id)),
            rr.LineStrips2D(outlines[i : i + 1]),
        )
        path = history[i][np.isfinite(history[i]).all(axis=1)]
        stream.log(f"world/agents/{track_id}/history", rr.LineStrips2D([path]))
    for j, track_id in enumerate(predictions.track_ids):
        agent = f"world/agents/{track_id}"
        stream.log(f"{agent}/prediction", rr.LineStrips2D([predictions.mean[j]]))
        ellipses = sigma_ellipses(
            predictions.mean[j, horizon_index],
            predictions.sigma[j, horizon_index],
            predictions.rho[j, horizon_index],
            config.ellipse_vertices,
        )
        stream.log(f"{agent}/prediction/uncertainty", rr.LineStrips2D(ellipses))
        stream.log(f"world/cv/{track_id}", rr.LineStrips2D([predictions.cv[j]]))
        stream.log(f"{agent}/ground_truth", rr.LineStrips2D([]))
    for name, value in _scalars().items():
        stream.log(["metrics", *name.split("/")], rr.Scalars(value))
    made = tick - shape.fut_frames
    if made >= 0:
        stream.set_time("tick", sequence=made)
        stream.set_time("sim_time", duration=made * shape.dt)
        for j, track_id in enumerate(predictions.track_ids):
            stream.log(f"world/agents/{track_id}/ground_truth", rr.LineStrips2D([futures[j]]))


def _scalars() -> dict[str, float]:
    """The scalars logged each tick."""
    return {"online_ade/bench:rerun": 1.0, "loss": 0.5, "projections": 0.0}


def measure(seconds: float = 3.0, shape: FrameShape | None = None, seed: int = 0) -> dict:
    """Milliseconds and ticks per second of logging one tick, batched and per agent (baseline)."""
    shape = shape or FrameShape()
    rng = np.random.default_rng(seed)
    ticks = [synthetic_tick(rng, shape) for _ in range(8)]
    config = VizConfig(mode="save", seed=seed)
    with tempfile.TemporaryDirectory() as folder:
        sink = RerunSink(replace(config, out_dir=Path(folder)))
        sink.log_map(0, 0.0, "bench:rerun", [np.array([[-100.0, 0.0], [100.0, 0.0]])])
        started = time.perf_counter()
        n_ticks = 0
        while time.perf_counter() - started < seconds:
            agents, history, predictions, futures = ticks[n_ticks % len(ticks)]
            sim_time = n_ticks * shape.dt
            sink.log_tick(n_ticks, sim_time, agents, history, predictions)
            made = n_ticks - shape.fut_frames
            if made >= 0:
                sink.log_ground_truth(made, made * shape.dt, predictions.track_ids, futures)
            sink.log_scalars(n_ticks, sim_time, _scalars())
            n_ticks += 1
        sink.close()
        file_bytes = sink.path.stat().st_size if sink.path else 0

        stream = rr.RecordingStream("simloop-bench", recording_id=f"per-agent-{seed}")
        stream.save(Path(folder) / "per_agent.rrd")
        started = time.perf_counter()
        n_baseline = 0
        while time.perf_counter() - started < seconds:
            _log_per_agent(stream, n_baseline, ticks[n_baseline % len(ticks)], shape, config)
            n_baseline += 1
        stream.flush()
        stream.disconnect()
        baseline_seconds = time.perf_counter() - started
    batched_ms = 1000.0 * sink.seconds / n_ticks
    per_agent_ms = 1000.0 * baseline_seconds / n_baseline
    return {
        "rerun_ms_per_tick": batched_ms,
        "rerun_ticks_per_s": 1000.0 / batched_ms,
        "per_agent_ms_per_tick": per_agent_ms,
        "batched_speedup": per_agent_ms / batched_ms,
        "ticks": n_ticks,
        "kib_per_tick": file_bytes / 1024 / n_ticks,
        "agents": shape.n_agents,
        "predictions": shape.n_predicted,
        "failures": sink.failures,
    }


def run(args: argparse.Namespace) -> dict:
    """``python -m bench rerun``: the figures of ``measure`` with the given time budget."""
    return measure(args.seconds if args.seconds is not None else 3.0)


if __name__ == "__main__":
    print(json.dumps(measure(), indent=2))
