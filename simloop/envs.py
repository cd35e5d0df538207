"""The online loop as a gymnasium environment: ``simloop/Prediction-v0``.

An episode drives the ego through a stream of scenarios, as ``simloop run`` does (the same
perception, the same simulators, faults survived and counted); the agent is the predictor::

    import gymnasium
    import simloop.envs  # registers simloop/Prediction-v0

    env = gymnasium.make("simloop/Prediction-v0", stream="highway:merge", seconds_per_scenario=20)
    observation, info = env.reset(seed=0)
    while True:
        action = info["cv_prediction"]  # constant velocity: replace with your predictor's
        observation, reward, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break

- observation: ``history`` [max_agents, obs_frames, 2], the observed positions (m, world
  axes, 0.1 s apart, the last one now) of the perceived agents, nearest the ego first, zeros
  past ``mask`` (``mask`` [max_agents], 1 for an agent); ``map`` [max_map_segments, 2, 2], the
  road and lane lines of the scenario in force as segments (m), zeros past ``map_mask``;
- action: the predicted future positions [max_agents, fut_frames, 2] (m) of the observed
  agents, row by row (rows past the mask are ignored);
- reward: minus the prequential ADE (m) of the prediction whose future has just become
  known (made ``fut_frames`` steps ago), over its agents still there; 0 while none is due;
- ``info``: ``scenario`` (``source:name``), ``scenario_changed`` (a new scenario starts at
  this observation), ``track_ids`` [max_agents] (-1 past the mask), ``cv_prediction`` (the
  constant-velocity action for this observation), ``ground_truth`` (``track_ids`` [m] and
  ``future`` [m, fut_frames, 2] of the prediction just scored), ``ade`` and ``cv_ade`` (m, of
  that prediction and of constant velocity on the same agents; None when none is due),
  ``simulator_restarts`` (faults survived so far), ``map_segments`` (the scenario's segment
  count: more than ``max_map_segments`` are cut, and said here);
- an episode terminates after the stream's last scenario (an endless stream never does).
"""

from __future__ import annotations

import contextlib
from collections import deque
from collections.abc import Iterator
from dataclasses import fields
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from dgsm.metrics import constant_velocity
from dgsm.online import OnlineConfig
from scenarios.spec import Spec
from scenarios.stream import parse_stream
from scenarios.tracks import Tracks
from simloop.errors import SimloopError
from simloop.loop import (
    History,
    LoopConfig,
    Pending,
    due_futures,
    perceive,
    scenario_frames,
    ticks_of,
)

ENV_ID = "simloop/Prediction-v0"
MAX_MAP_SEGMENTS = 4096
"""Map segments an observation holds at most."""
BOUND = 1e6
"""Largest coordinate (m) a position may have: the bound of every space."""


class PredictionEnv(gymnasium.Env):
    """The online loop, stepped by a predictor (module docstring). ``stream``: specs or a
    stream TOML; ``loop``: ``LoopConfig`` fields (``seconds_per_scenario=20``)."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        stream: str = "highway:merge,highway:roundabout",
        max_agents: int = OnlineConfig.max_agents,
        max_map_segments: int = MAX_MAP_SEGMENTS,
        options: dict[str, str] | None = None,
        **loop: Any,
    ) -> None:
        unknown = sorted(set(loop) - {f.name for f in fields(LoopConfig)})
        if unknown:
            raise SimloopError(f"{ENV_ID}: unknown setting {unknown[0]!r}: not a LoopConfig field")
        if max_agents < 1 or max_map_segments < 1:
            raise SimloopError(f"{ENV_ID}: max_agents and max_map_segments must be at least 1")
        self.cfg = LoopConfig(**loop)
        self.stream = parse_stream(stream, options)
        self.options = dict(options or {})
        self.max_agents, self.max_map_segments = max_agents, max_map_segments
        cfg = self.cfg
        paths = spaces.Box(-BOUND, BOUND, (max_agents, cfg.fut_frames, 2), np.float32)
        self.action_space = paths
        self.observation_space = spaces.Dict(
            {
                "history": spaces.Box(-BOUND, BOUND, (max_agents, cfg.obs_frames, 2), np.float32),
                "mask": spaces.MultiBinary(max_agents),
                "map": spaces.Box(-BOUND, BOUND, (max_map_segments, 2, 2), np.float32),
                "map_mask": spaces.MultiBinary(max_map_segments),
            }
        )
        self._variants: Iterator[tuple[Spec, int]] = iter(())
        self._frames: Iterator[tuple[Tracks, np.ndarray, bool]] | None = None
        self.restarts = 0

    def _count_faults(self, n: int) -> None:
        self.restarts += n

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start the stream again (stream seed ``seed``, 0 when None) at its first scenario."""
        super().reset(seed=seed)
        self._close_scenario()
        self._variants = self.stream.variants(0 if seed is None else seed)
        self.tick, self.restarts = 0, 0
        if not self._next_scenario():
            raise SimloopError(f"{ENV_ID}: the stream gave no frame")
        return self._observe(), self._info(None, scenario_changed=True)

    def step(self, action):
        """Take ``action`` as the prediction of the current observation, advance one frame."""
        paths = np.asarray(action, dtype=np.float32)
        if paths.shape != self.action_space.shape:
            raise SimloopError(
                f"{ENV_ID}: action of shape {paths.shape}, want {self.action_space.shape}"
            )
        order = self._seen.order
        if len(order):
            item = Pending(
                self._seen.ids[order], self._seen.slots[order], paths[: len(order)], self._cv
            )
            self._pending.append((self.tick, item))
        self.tick += 1
        changed = False
        if self._done >= self._ticks or not self._advance():
            changed = True
            if not self._next_scenario():
                return self._observation, 0.0, True, False, self._info(None, False)
        scored = next(iter(due_futures(self._pending, self._history, self.tick, self.cfg)), None)
        info = self._info(scored, changed)
        reward = 0.0 if info["ade"] is None else -float(info["ade"])
        return self._observe(), reward, False, False, info

    def close(self) -> None:
        """Close the scenario's simulator."""
        self._close_scenario()
        super().close()

    def _close_scenario(self) -> None:
        if self._frames is not None:
            self._frames.close()
            self._frames = None

    def _next_scenario(self) -> bool:
        """Open the next scenario with a frame; False when the stream has ended."""
        self._close_scenario()
        for spec, seed in self._variants:
            params = spec.resolve(seed, self.options)
            self.scenario = spec.task
            self._frames = scenario_frames(
                spec, params, seed, self.options, self.cfg, self._count_faults, lambda _: None
            )
            self._ticks = ticks_of(self.cfg.seconds_per_scenario)
            self._done = 0
            self._map: np.ndarray | None = None
            if self._advance():
                return True
        return False

    def _advance(self) -> bool:
        """Read the scenario's next frame and perceive it; False when the scenario has ended."""
        with contextlib.suppress(StopIteration):
            chunk, rows, fresh = next(self._frames)
            if self._map is None:
                self._map = _segments(chunk.map_lines)
            if fresh:
                self._history, self._ego = History(self.cfg.window), None
                self._pending: deque[tuple[int, Pending]] = deque()
            self._seen = perceive(
                chunk, rows, self._history, self.tick, self._ego, self.cfg, self.max_agents
            )
            self._ego = int(self._seen.ids[self._seen.ego])
            obs = torch.from_numpy(self._seen.observed[self._seen.order].astype(np.float32))
            self._cv = constant_velocity(obs[None], self.cfg.fut_frames)[0].numpy()
            self._done += 1
            return True
        return False

    def _observe(self) -> dict[str, np.ndarray]:
        n, m = len(self._seen.order), min(len(self._map), self.max_map_segments)
        history = np.zeros(self.observation_space["history"].shape, dtype=np.float32)
        history[:n] = self._seen.observed[self._seen.order]
        segments = np.zeros(self.observation_space["map"].shape, dtype=np.float32)
        segments[:m] = self._map[:m]
        self._observation = {
            "history": history,
            "mask": (np.arange(self.max_agents) < n).astype(np.int8),
            "map": segments,
            "map_mask": (np.arange(self.max_map_segments) < m).astype(np.int8),
        }
        return self._observation

    def _info(self, scored, scenario_changed: bool) -> dict[str, Any]:
        n = len(self._seen.order)
        track_ids = np.full(self.max_agents, -1, dtype=np.int64)
        track_ids[:n] = self._seen.ids[self._seen.order]
        cv = np.zeros(self.action_space.shape, dtype=np.float32)
        cv[:n] = self._cv
        info: dict[str, Any] = {
            "scenario": self.scenario,
            "scenario_changed": scenario_changed,
            "track_ids": track_ids,
            "cv_prediction": cv,
            "ground_truth": None,
            "ade": None,
            "cv_ade": None,
            "simulator_restarts": self.restarts,
            "map_segments": len(self._map),
        }
        if scored is not None:
            _, item, complete, window = scored
            future = window[complete, self.cfg.obs_frames :]
            errors = np.linalg.norm(np.stack([item.mean, item.cv])[:, complete] - future, axis=-1)
            ade, cv_ade = errors.mean(axis=(1, 2))
            info |= {
                "ground_truth": {"track_ids": item.track_ids[complete], "future": future},
                "ade": float(ade),
                "cv_ade": float(cv_ade),
            }
        return info


def _segments(lines: tuple[np.ndarray, ...]) -> np.ndarray:
    """The map's polylines as segments [n, 2, 2] (m)."""
    parts = [np.stack([line[:-1], line[1:]], axis=1) for line in lines if len(line) > 1]
    return np.concatenate(parts).astype(np.float32) if parts else np.zeros((0, 2, 2), np.float32)


if ENV_ID not in gymnasium.registry:
    gymnasium.register(ENV_ID, entry_point=PredictionEnv)
