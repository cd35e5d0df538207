"""Gradient projection: its share of a continual-learning step, D-GSM vs GSM cost on the same
stream, the cost of a constrained step against a plain one, the paper's GSM epoch, and the peak
resident memory of a GSM run with M_cl = 3,500.

Step costs are measured on steps taken in turns (a constrained step, then a plain one; a D-GSM
step, then a GSM one), so load from other processes hits both sides alike:

- ``constrained_step_efficiency``: a GSM step (the batch of 128, then each past scenario's
  memory, M_cl = 3,500 over 3 scenarios, a pass each, and the projection) over a plain step on
  as many samples (one pass over the batch and the memories pooled): 1.0 would mean the
  constraints cost nothing beyond their samples;
- ``dgsm_gsm_step_time_ratio``: a step with D-GSM's last allocation over one with GSM's,
  beside ``dgsm_gsm_sample_ratio``, the samples each step passes (batch plus memory);
- ``gsm_epoch_seconds``: one GSM epoch of the paper's size, 7,000 samples in batches of 128
  with M_cl = 3,500 over 3 past scenarios, in fp32 and in bf16 (the paper reports about 900 s
  on a GPU).
"""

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
from dgsm.model import ModelConfig, SocialSTGCNN
from dgsm.precision import DTYPES, autocast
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


BATCH = 128
"""Samples of the current scenario per step (the paper's batch size)."""
M_CL = 3_500
EPOCH_SAMPLES = 7_000
"""The paper's GSM epoch: 7,000 training samples of the current scenario."""


def _memories(sizes: list[int]) -> list[Scenes]:
    """A memory of ``sizes[r]`` windows of past scenario r (the stream's turning kinds)."""
    kinds = [(0.0, 12.0), (0.15, 8.0), (0.6, 5.0)]
    return [
        motion_scenes(n, rate, speed, 100 + r)
        for r, (n, (rate, speed)) in enumerate(zip(sizes, kinds, strict=False))
    ]


def _step(
    model,
    optimizer,
    strategy: strategies.Strategy,
    batch: Scenes,
    memories,
    dtype: torch.dtype = torch.float32,
) -> float:
    """Seconds of one optimiser step of ``strategy`` (SGD) on ``batch`` under ``memories``,
    matrix products in ``dtype`` (``dgsm.precision.autocast``)."""
    ctx = strategies.StepContext(
        memories, gem.GemConfig(), gem.ProjectionCounters(), torch.Generator(), len(batch)
    )
    started = time.perf_counter()
    optimizer.zero_grad(set_to_none=True)
    with autocast(dtype, model.device):
        strategy.backward(model, batch, ctx)
    optimizer.step()
    return time.perf_counter() - started


def step_costs(
    repeats: int = 10,
    dgsm_memory: list[int] | None = None,
    m_cl: int = M_CL,
    epoch_samples: int = EPOCH_SAMPLES,
) -> dict:
    """The step figures of the module docstring (``repeats`` turns each, medians);
    ``dgsm_memory``: D-GSM's allocation to compare with GSM's equal one (None: skipped)."""
    model = SocialSTGCNN(ModelConfig(), seed=0)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.001)
    equal = [m_cl // 3] * 3
    memories = _memories(equal)
    batch = motion_scenes(BATCH, 0.3, 6.0, 7)
    pooled = strategies.concat_scenes([batch, *memories])
    gsm, plain = strategies.Gsm(), strategies.Strategy()
    pairs = {"constrained": [], "plain": []}
    for _ in range(repeats + 1):  # the first turn warms up
        pairs["constrained"].append(_step(model, optimizer, gsm, batch, memories))
        pairs["plain"].append(_step(model, optimizer, plain, pooled, []))
    figures = {
        "constrained_step_seconds": round(float(np.median(pairs["constrained"][1:])), 4),
        "plain_step_seconds": round(float(np.median(pairs["plain"][1:])), 4),
    }
    figures["constrained_step_efficiency"] = round(
        figures["constrained_step_seconds"] / figures["plain_step_seconds"], 3
    )
    if dgsm_memory:
        dgsm_memories = [m for m in _memories(dgsm_memory) if len(m)]
        times = {"dgsm": [], "gsm": []}
        for _ in range(repeats + 1):
            times["dgsm"].append(_step(model, optimizer, gsm, batch, dgsm_memories))
            times["gsm"].append(_step(model, optimizer, gsm, batch, memories))
        ratio = np.median(times["dgsm"][1:]) / np.median(times["gsm"][1:])
        figures["dgsm_gsm_step_time_ratio"] = round(float(ratio), 4)
        samples = (BATCH + sum(dgsm_memory)) / (BATCH + sum(equal))
        figures["dgsm_gsm_sample_ratio"] = round(samples, 4)
    current = motion_scenes(epoch_samples, 0.3, 6.0, 8)
    figures["gsm_epoch_seconds"] = {}
    for name, dtype in DTYPES.items():
        started = time.perf_counter()
        for part in current.minibatches(BATCH, 0):
            _step(model, optimizer, gsm, part, memories, dtype)
        figures["gsm_epoch_seconds"][name] = round(time.perf_counter() - started, 2)
    return figures


def run(args: argparse.Namespace) -> dict:
    """``python -m bench gem``: projection share, D-GSM/GSM time and memory, step costs, the
    paper's GSM epoch, peak RSS."""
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
        **step_costs(dgsm_memory=[int(m) for m in dgsm["allocation"][-1]]),
    }
