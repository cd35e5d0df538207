"""Gradient projection: its share of a continual-learning step, D-GSM vs GSM cost on the same
stream, and the peak resident memory of a GSM run with M_cl = 3,500."""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from dgsm import gem, strategies
from dgsm.data import Scenes
from dgsm.divergence import DivergenceConfig
from dgsm.trainer import ContinualRunner, ScenarioData, TrainConfig

SAMPLES = 5_000
"""Training windows per synthetic scenario (more than M_cl / (c - 1) for three scenarios)."""


def motion_scenes(n: int, turn_rate: float, speed: float, seed: int, agents: int = 5) -> Scenes:
    """Windows of agents moving on arcs (``turn_rate`` rad/s) at about ``speed`` m/s."""
    rng = np.random.default_rng(seed)
    t = np.arange(60) * 0.1
    heading = rng.uniform(-np.pi, np.pi, size=(n, agents, 1)) + turn_rate * t
    v = speed * rng.uniform(0.7, 1.3, size=(n, agents, 1))
    step = np.stack([np.cos(heading), np.sin(heading)], axis=-1) * (v * 0.1)[..., None]
    positions = rng.uniform(-30, 30, size=(n, agents, 1, 2)) + np.cumsum(step, axis=2)
    return Scenes.from_positions(positions.astype(np.float32), np.ones((n, agents), bool), 20)


def stream() -> list[ScenarioData]:
    """Three synthetic scenarios of growing difference: straight, gently and sharply turning."""
    kinds = [(0.0, 12.0), (0.15, 8.0), (0.6, 5.0)]
    return [
        ScenarioData(
            f"s{i}",
            motion_scenes(SAMPLES, rate, speed, 10 * i),
            motion_scenes(200, rate, speed, 10 * i + 1),
            motion_scenes(200, rate, speed, 10 * i + 2),
        )
        for i, (rate, speed) in enumerate(kinds)
    ]


class _Timed:
    """Wraps ``project_gradient`` to add up the seconds spent in it."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self.original = gem.project_gradient

    def __call__(self, *args, **kwargs):
        started = time.perf_counter()
        try:
            return self.original(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - started


def run_strategy(name: str, data: list[ScenarioData], out: Path) -> tuple[dict, float]:
    """One epoch per scenario with ``name``; returns the metrics and the projection seconds."""
    timed = _Timed()
    strategies.project_gradient = timed
    try:
        cfg = TrainConfig(
            strategy=name,
            epochs=1,
            memory=3 * SAMPLES,
            memory_cl=3_500,
            k_samples=2,
            divergence=DivergenceConfig(min_cases=1_000, epochs=20),
        )
        metrics = ContinualRunner(data, cfg).run(out)
    finally:
        strategies.project_gradient = timed.original
    return metrics, timed.seconds


def run(args: argparse.Namespace) -> dict:
    """``python -m bench gem``: projection share, D-GSM/GSM time and memory, peak RSS."""
    torch.manual_seed(0)
    data = stream()
    with tempfile.TemporaryDirectory() as tmp:
        gsm, gsm_projection = run_strategy("gsm", data, Path(tmp) / "gsm")
        peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        dgsm, _ = run_strategy("dgsm", data, Path(tmp) / "dgsm")
    gsm_train = sum(gsm["train_seconds"][1:])
    time_ratio = dgsm["seconds_per_epoch"][-1] / gsm["seconds_per_epoch"][-1]
    memory_ratio = dgsm["memory_samples_used"][-1] / gsm["memory_samples_used"][-1]
    return {
        "projection_share": round(gsm_projection / gsm_train, 4),
        "gsm_seconds_per_epoch": gsm["seconds_per_epoch"],
        "dgsm_seconds_per_epoch": dgsm["seconds_per_epoch"],
        "gsm_memory": gsm["allocation"],
        "dgsm_memory": dgsm["allocation"],
        "dgsm_weighted_ckld": dgsm["weighted_ckld"],
        "dgsm_gsm_time_ratio": round(time_ratio, 4),
        "dgsm_gsm_memory_ratio": round(memory_ratio, 4),
        "time_follows_memory_within": round(abs(time_ratio / memory_ratio - 1), 4),
        "projections": gsm["projections"],
        "qp_failures": gsm["qp_failures"],
        "peak_rss_mb": round(peak_rss_mb, 1),
    }
