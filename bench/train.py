"""Training throughput: batched Social-STGCNN vs the reference's one-scene-per-forward loop.

Run: ``python -m bench train [--seconds 20] [--json]``.
Both trainers start from the same weights and see the same sequence of batches of the same
synthetic scenes; their steps are interleaved (each gets about half the wall time), so load
from other processes hits both alike. The per-scene loop gets its inputs (graph kernels)
precomputed, as the reference's data loader does; the batched trainer builds them inside its
timed steps. ``loss_max_abs_diff`` compares the two trainers' losses step by step over the
steps both ran, so it also checks that one batched step moves the weights as 128 one-scene
forward passes do.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from dgsm.data import Scenes
from dgsm.model import (
    ModelConfig,
    SocialSTGCNN,
    future_displacements,
    model_inputs,
    scene_nll,
)


@dataclass(frozen=True)
class BenchConfig:
    """Synthetic data and schedule of the benchmark."""

    n_scenes: int = 2048
    n_agents: int = 5
    speed_range: tuple[float, float] = (3.0, 15.0)
    yaw_rate_std: float = 0.05
    position_noise: float = 0.05
    spread: float = 30.0
    dt: float = 0.1
    warmup_steps: int = 2
    seed: int = 0


def synthetic_scenes(config: BenchConfig, model: ModelConfig) -> Scenes:
    """Seeded scenes of vehicles on gently curving paths with position noise, metres."""
    rng = np.random.default_rng(config.seed)
    shape = (config.n_scenes, config.n_agents)
    frames = model.obs_frames + model.fut_frames
    start = rng.uniform(-config.spread, config.spread, (*shape, 1, 2))
    heading0 = rng.uniform(-np.pi, np.pi, (*shape, 1))
    yaw_rate = rng.normal(0.0, config.yaw_rate_std, (*shape, 1))
    speed = rng.uniform(*config.speed_range, (*shape, 1))
    heading = heading0 + yaw_rate * np.arange(frames)
    step = speed[..., None] * config.dt * np.stack((np.cos(heading), np.sin(heading)), -1)
    positions = start + np.cumsum(step, axis=2)
    positions += rng.normal(0.0, config.position_noise, positions.shape)
    mask = np.ones(shape, dtype=bool)
    return Scenes.from_positions(positions.astype(np.float32), mask, model.obs_frames)


class _TimedTrainer:
    """One trainer's step function with its losses and the time spent in timed steps."""

    def __init__(self, step: Callable[[int], float]) -> None:
        self.step = step
        self.losses: list[float] = []
        self.seconds = 0.0
        self.timed_steps = 0

    def run(self, timed: bool) -> None:
        start = time.perf_counter()
        self.losses.append(self.step(len(self.losses)))
        if timed:
            self.seconds += time.perf_counter() - start
            self.timed_steps += 1

    def samples_per_s(self, batch_size: int) -> float:
        return self.timed_steps * batch_size / self.seconds


def measure(seconds: float = 20.0, threads: int | None = None) -> dict:
    """Speedup of batched over per-scene training (samples/s ratio) and their loss difference.

    ``threads`` sets torch's intra-op threads for the run (None keeps the current setting).
    """
    previous_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        return _measure(seconds)
    finally:
        torch.set_num_threads(previous_threads)


def _measure(seconds: float) -> dict:
    load_before = os.getloadavg()[0]
    bench, config = BenchConfig(), ModelConfig()
    scenes = synthetic_scenes(bench, config)
    batch_size = config.batch_size
    batches = list(scenes.minibatches(batch_size, bench.seed, drop_last=True))

    batched = SocialSTGCNN(config, seed=bench.seed)
    per_scene = SocialSTGCNN(config, seed=bench.seed)
    batched_opt = torch.optim.SGD(batched.parameters(), lr=config.learning_rate)
    per_scene_opt = torch.optim.SGD(per_scene.parameters(), lr=config.learning_rate)

    def batched_step(i: int) -> float:
        batched_opt.zero_grad()
        loss = batched.loss(batches[i % len(batches)])
        loss.backward()
        batched_opt.step()
        return loss.item()

    one_scene_inputs = [
        [
            (*model_inputs(scene), future_displacements(scene), scene.mask)
            for scene in (batch[s].trimmed() for s in range(len(batch)))
        ]
        for batch in batches
    ]

    def per_scene_step(i: int) -> float:
        items = one_scene_inputs[i % len(batches)]
        per_scene_opt.zero_grad()
        total = torch.zeros(())
        for features, kernel, target, mask in items:
            params = per_scene(features, kernel)
            total = total + scene_nll(params, target, mask, config.probability_floor).sum()
        loss = total / len(items)
        loss.backward()
        per_scene_opt.step()
        return loss.item()

    per_scene_trainer = _TimedTrainer(per_scene_step)
    batched_trainer = _TimedTrainer(batched_step)
    for _ in range(bench.warmup_steps):
        per_scene_trainer.run(timed=False)
        batched_trainer.run(timed=False)
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        per_scene_trainer.run(timed=True)
        while batched_trainer.seconds < per_scene_trainer.seconds:
            batched_trainer.run(timed=True)
    per_scene_rate = per_scene_trainer.samples_per_s(batch_size)
    batched_rate = batched_trainer.samples_per_s(batch_size)
    common = min(len(per_scene_trainer.losses), len(batched_trainer.losses))
    diff = np.abs(np.subtract(batched_trainer.losses[:common], per_scene_trainer.losses[:common]))
    return {
        "speedup_vs_per_scene": batched_rate / per_scene_rate,
        "loss_max_abs_diff": float(diff.max()),
        "batched_samples_per_s": batched_rate,
        "per_scene_samples_per_s": per_scene_rate,
        "compared_steps": common,
        "torch_threads": torch.get_num_threads(),
        "load_average_1min": [load_before, os.getloadavg()[0]],
    }


def run(args: argparse.Namespace) -> dict:
    """``python -m bench train``: the figures of ``measure`` with the given time budget."""
    return measure(args.seconds if args.seconds is not None else 20.0)
