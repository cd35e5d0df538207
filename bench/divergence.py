"""Benchmark: weighted CKLD between two synthetic scenarios of 6,000 windows each, MDNs included.

Every complete agent of a window is a divergence case (up to 8 here, 4.5 on average), so each
scenario holds about 27,000 cases and is subsampled to ``DivergenceConfig.max_cases``: the
figure is the cost of one weighted CKLD at the default cap.

Run ``python -m bench divergence`` (or ``python bench/divergence.py`` for JSON); ``measure()``
returns the figures as a dict.
The two scenarios are kinematic traffic of different character: a fast, nearly straight
multi-lane road and a slow, curving one (roundabout-like), each vehicle driving at constant
acceleration and yaw rate with a little noise, neighbours in adjacent lanes.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import dataclass

import numpy as np
import torch

from dgsm.divergence import (
    DivergenceConfig,
    build_cases,
    fit_scenario,
    weighted_ckld,
)


@dataclass(frozen=True)
class SyntheticTraffic:
    """One synthetic scenario: speed (m/s) and yaw-rate (rad/s) ranges, lanes, agents per scene."""

    speed: tuple[float, float]
    yaw_rate: tuple[float, float]
    headings: tuple[float, ...]
    """Travel directions (rad) of the lanes; each scene picks one, plus a little noise."""
    lane_width: float = 3.5
    n_agents: int = 8
    gap: float = 30.0
    """Longitudinal half-range of neighbour offsets, metres."""
    dt: float = 0.1


HIGHWAY = SyntheticTraffic(speed=(20.0, 30.0), yaw_rate=(-0.01, 0.01), headings=(0.0, np.pi))
ROUNDABOUT = SyntheticTraffic(
    speed=(5.0, 10.0), yaw_rate=(-0.3, 0.3), headings=(0.0, np.pi / 2, np.pi, -np.pi / 2)
)


def synthetic_windows(
    traffic: SyntheticTraffic, n_scenes: int, frames: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Positions [S, A, frames, 2] float32 (metres) and agent mask [S, A], agent 0 in the middle."""
    rng = np.random.default_rng(seed)
    shape = (n_scenes, traffic.n_agents)
    lane = rng.choice(np.asarray(traffic.headings), (n_scenes, 1))
    heading0 = (lane + rng.normal(0.0, 0.05, (n_scenes, 1))).repeat(traffic.n_agents, 1)
    speed0 = rng.uniform(*traffic.speed, shape)
    accel = rng.normal(0.0, 0.5, shape)
    yaw_rate = rng.uniform(*traffic.yaw_rate, (n_scenes, 1)) + rng.normal(0.0, 0.01, shape)
    along = rng.uniform(-traffic.gap, traffic.gap, shape)
    across = traffic.lane_width * rng.integers(-1, 2, shape)
    along[:, 0] = 0.0
    across[:, 0] = 0.0
    t = np.arange(frames) * traffic.dt
    heading = heading0[..., None] + yaw_rate[..., None] * t
    speed = np.maximum(speed0[..., None] + accel[..., None] * t, 0.0)
    step = speed[..., None] * np.stack([np.cos(heading), np.sin(heading)], -1) * traffic.dt
    path = np.cumsum(step, axis=2) + rng.normal(0.0, 0.05, (*shape, frames, 2))
    forward = np.stack([np.cos(heading0), np.sin(heading0)], -1)
    left = np.stack([-np.sin(heading0), np.cos(heading0)], -1)
    start = along[..., None] * forward + across[..., None] * left
    positions = path + start[:, :, None] + rng.uniform(-500, 500, (n_scenes, 1, 1, 2))
    n_present = rng.integers(1, traffic.n_agents + 1, n_scenes)
    mask = np.arange(traffic.n_agents) < n_present[:, None]
    return positions.astype(np.float32), mask


def measure(n_windows: int = 6000, seed: int = 0, config: DivergenceConfig | None = None) -> dict:
    """Wall seconds for one weighted CKLD (both MDNs trained), its parts, settings and value.

    ``n_cases`` are the cases each scenario's MDN is fitted on (after the ``max_cases`` cap).

    The machine is shared: ``load_average`` (1 min, at the start) and ``torch_threads`` say
    under what conditions the seconds were measured.
    """
    config = config or DivergenceConfig()
    frames = config.obs_frames + config.fut_frames
    cases = [
        build_cases(*synthetic_windows(traffic, n_windows, frames, seed + i), config, seed + i)
        for i, traffic in enumerate((HIGHWAY, ROUNDABOUT))
    ]
    load_average = os.getloadavg()[0]
    started = time.perf_counter()
    current = fit_scenario(cases[0], config, seed, "highway")
    past = fit_scenario(cases[1], config, seed + 1, "roundabout")
    fitted = time.perf_counter()
    value = weighted_ckld(current, past, config, seed)
    finished = time.perf_counter()
    return {
        "seconds": finished - started,
        "fit_seconds": fitted - started,
        "monte_carlo_seconds": finished - fitted,
        "weighted_ckld_nats": value,
        "n_windows": n_windows,
        "n_cases": [len(c) for c in cases],
        "max_cases": config.max_cases,
        "epochs": config.epochs,
        "batch_size": config.batch_size,
        "n_mc": config.n_mc,
        "torch_threads": torch.get_num_threads(),
        "load_average": load_average,
    }


def run(args: argparse.Namespace) -> dict:
    """``python -m bench divergence``: the figures of ``measure()`` with its defaults."""
    return measure()


if __name__ == "__main__":
    print(json.dumps(measure(), indent=2))
