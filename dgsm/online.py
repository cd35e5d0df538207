"""The learner online: windows arrive one by one while the ego drives; it predicts, trains a step
now and then under the strategy's constraints, and consolidates each scenario at its end.

Differences from the offline runner, on purpose:
- memory is allocated at each scenario's start with the equal-split fallback (the new scenario
  has no cases yet) and re-allocated from the measured weighted CKLD every
  ``reallocate_every`` new windows once the scenario holds ``min_cases`` divergence cases;
- a constrained step uses a seeded minibatch of ``memory_batch`` samples of each past
  scenario's allocated memory (not the whole memory) so a step costs the same at any M_cl;
- forgetting is tested on held-out windows (a bounded seeded reservoir per scenario).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from dgsm import divergence as div
from dgsm.data import Scenes
from dgsm.gem import GemConfig, ProjectionCounters
from dgsm.memory import DgsmError
from dgsm.metrics import EvalConfig, evaluate
from dgsm.model import ModelConfig, Prediction, SocialSTGCNN
from dgsm.repository import ScenarioRepository
from dgsm.strategies import StepContext, make_strategy
from dgsm.trainer import (
    MemoryPlan,
    TrainConfig,
    derived_seed,
    make_optimizer,
    optimizer_step,
    plan_memory,
)


@dataclass(frozen=True)
class OnlineConfig:
    """Tunables of online learning (window counts are per scenario). ``recent_windows`` is the
    current scenario's training buffer: at least ``min_cases`` (6,000) so the divergence can
    ever become reliable."""

    batch_size: int = 32
    recent_windows: int = 6_000
    memory_batch: int = 64
    holdout_windows: int = 300
    reallocate_every: int = 500
    max_agents: int = 16
    eval_samples: int = 5

    def __post_init__(self) -> None:
        for name in (
            "batch_size",
            "recent_windows",
            "memory_batch",
            "holdout_windows",
            "reallocate_every",
            "max_agents",
            "eval_samples",
        ):
            if getattr(self, name) < 1:
                raise DgsmError(f"online option {name.replace('_', '-')} must be at least 1")


class _WindowBuffer:
    """A bounded buffer of windows [n, A, T, 2] with masks: a ring, or a seeded reservoir."""

    def __init__(self, capacity: int, agents: int, frames: int, seed: int, reservoir: bool):
        self.positions = np.zeros((capacity, agents, frames, 2), dtype=np.float32)
        self.mask = np.zeros((capacity, agents), dtype=bool)
        self.seen = 0
        self.reservoir = reservoir
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return min(self.seen, len(self.mask))

    def clear(self) -> None:
        """Forget every window; the storage is kept (re-allocating it fragments the heap)."""
        self.seen = 0

    def add(self, positions: np.ndarray, mask: np.ndarray) -> None:
        """Store one window (agents beyond the buffer's width are dropped, focal first)."""
        capacity = len(self.mask)
        if self.seen < capacity:
            slot = self.seen
        elif self.reservoir:
            slot = int(self.rng.integers(self.seen + 1))
            if slot >= capacity:
                self.seen += 1
                return
        else:
            slot = self.seen % capacity
        width = min(len(mask), self.mask.shape[1])
        self.positions[slot] = 0.0
        self.mask[slot] = False
        self.positions[slot, :width] = positions[:width]
        self.mask[slot, :width] = mask[:width]
        self.seen += 1

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The stored windows and masks."""
        n = len(self)
        return self.positions[:n], self.mask[:n]


class OnlineLearner:
    """Model, strategy, repository and buffers of one online run (see the module docstring)."""

    def __init__(
        self,
        cfg: TrainConfig,
        online: OnlineConfig,
        obs_len: int = 20,
        fut_len: int = 40,
        log: Callable[[str], None] | None = None,
    ) -> None:
        self.cfg, self.online = cfg, online
        self.obs_len, self.fut_len = obs_len, fut_len
        self.log = log or (lambda message: None)
        self.strategy = make_strategy(cfg.strategy)
        torch.manual_seed(derived_seed(cfg.seed, 0))
        self.model = SocialSTGCNN(
            ModelConfig(obs_len=obs_len, pred_len=fut_len, learning_rate=cfg.learning_rate),
            device=cfg.device,
        )
        self.optimizer = make_optimizer(cfg, self.model)
        self.repository = ScenarioRepository(cfg.memory, derived_seed(cfg.seed, 1))
        self.div_cfg = div.DivergenceConfig(
            obs_len=obs_len, fut_len=fut_len, min_cases=cfg.min_cases, **cfg.divergence
        )
        self.gem = GemConfig(cfg.margin, cfg.eps, cfg.solver)
        self.counters = ProjectionCounters()
        self.generator = torch.Generator().manual_seed(derived_seed(cfg.seed, 4))
        self.current: str | None = None
        self.scenario_index = -1
        self.plan = MemoryPlan([], [])
        self.memories: list[Scenes] = []
        self.recent = _WindowBuffer(
            online.recent_windows, online.max_agents, self.frames, 0, reservoir=False
        )
        self.holdout: dict[str, _WindowBuffer] = {}
        self.windows_since_plan = 0
        self.train_steps = 0
        self.skipped_steps = 0
        self.last_loss = float("nan")

    @property
    def frames(self) -> int:
        """Frames per window."""
        return self.obs_len + self.fut_len

    def begin_scenario(self, name: str) -> None:
        """Consolidate the previous scenario and start ``name`` with the fallback allocation."""
        self.end_scenario()
        self.scenario_index += 1
        self.current = name
        self.recent.clear()
        if name not in self.holdout:
            self.holdout[name] = _WindowBuffer(
                self.online.holdout_windows,
                self.online.max_agents,
                self.frames,
                derived_seed(self.cfg.seed, 9, len(self.holdout)),
                reservoir=True,
            )
        self._replan(measure=False)

    def end_scenario(self) -> None:
        """Store the current scenario's training windows and cases in the repository."""
        if self.current is None or len(self.recent) == 0:
            return
        positions, mask = self.recent.arrays()
        samples = {
            "obs": positions[:, :, : self.obs_len],
            "fut": positions[:, :, self.obs_len :],
            "mask": mask,
        }
        cases = div.build_cases(positions, mask, self.div_cfg).as_arrays()
        self.repository.add(self.current, samples, cases)
        self.recent.clear()

    def _current_cases(self) -> div.DivergenceCases:
        positions, mask = self.recent.arrays()
        if len(positions) == 0:
            size = (0, self.div_cfg.condition_size), (0, self.div_cfg.future_size)
            return div.DivergenceCases(torch.zeros(size[0]), torch.zeros(size[1]))
        return div.build_cases(positions, mask, self.div_cfg)

    def _replan(self, measure: bool) -> None:
        """Allocate memory to the past scenarios; measure divergence only when asked."""
        seen = self.recent.seen
        self.plan = plan_memory(
            self.strategy,
            self.repository,
            self.current or "",
            self._current_cases() if measure else None,
            self.cfg,
            self.div_cfg,
            derived_seed(self.cfg.seed, 2, self.scenario_index, seen),
            self.log,
        )
        self.memories = [
            _scenes(*_window_arrays(self.repository.memory(r, m)), self.obs_len, self.cfg.device)
            for r, m in zip(self.plan.past, self.plan.allocation, strict=True)
            if m > 0
        ]
        self.windows_since_plan = 0

    def add_window(self, positions: np.ndarray, mask: np.ndarray, holdout: bool) -> None:
        """One finished window [A, T, 2] (focal first) of the current scenario."""
        if holdout:
            self.holdout[self.current].add(positions, mask)
            return
        self.recent.add(positions, mask)
        self.windows_since_plan += 1
        enough = len(self.recent) >= self.cfg.min_cases
        if (
            self.strategy.uses_divergence
            and self.plan.past
            and enough
            and self.windows_since_plan >= self.online.reallocate_every
        ):
            self._replan(measure=True)
            if not self.plan.fallback:
                self.log(f"    memory re-allocated from the weighted CKLD: {self.plan.allocation}")

    def train_step(self) -> float | None:
        """One optimiser step on a seeded minibatch of recent windows; the loss or None."""
        if len(self.recent) < 2:
            return None
        positions, mask = self.recent.arrays()
        pick = torch.randint(
            len(positions), (min(self.online.batch_size, len(positions)),), generator=self.generator
        ).numpy()
        batch = _scenes(positions[pick], mask[pick], self.obs_len, self.cfg.device)
        memories = [self._minibatch(m) for m in self.memories]
        past_train = memories if self.strategy.name == "joint" else []
        batch = self.strategy.training_set(batch, past_train)
        ctx = StepContext(memories, self.gem, self.counters, self.generator, len(batch))
        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        loss = self.strategy.backward(self.model, batch, ctx)
        grads_ok = all(
            p.grad is None or torch.isfinite(p.grad).all() for p in self.model.parameters()
        )
        if not torch.isfinite(loss) or not grads_ok:
            self.skipped_steps += 1
            return None
        optimizer_step(self.cfg, self.model, self.optimizer)
        self.train_steps += 1
        self.last_loss = float(loss.detach())
        return self.last_loss

    def _minibatch(self, memory: Scenes) -> Scenes:
        n = min(len(memory), self.online.memory_batch)
        pick = torch.randperm(len(memory), generator=self.generator)[:n]
        return memory[pick.to(memory.device)].trimmed()

    @torch.no_grad()
    def predict(self, obs: np.ndarray) -> Prediction:
        """The model's Gaussian future of every agent of one scene obs [A, To, 2] (metres)."""
        scenes = Scenes.from_arrays(
            obs[None],
            np.zeros((1, len(obs), self.fut_len, 2), dtype=np.float32),
            np.ones((1, len(obs)), dtype=bool),
            self.cfg.device,
        )
        return self.model.predict(scenes, k=0)

    def evaluate_holdout(self, seed: int) -> dict[str, float]:
        """ADE (m) of the mean prediction on every scenario's held-out windows seen so far."""
        result = {}
        for name, buffer in self.holdout.items():
            if len(buffer) == 0:
                continue
            positions, mask = buffer.arrays()
            scores = evaluate(
                self.model,
                _scenes(positions, mask, self.obs_len, self.cfg.device),
                EvalConfig(n_samples=self.online.eval_samples, seed=seed),
            )
            result[name] = round(float(scores["ade"]), 4)
        return result

    def memory_per_past(self) -> dict[str, int]:
        """Memory samples allocated to each past scenario now."""
        return {
            self.repository.names[r]: m
            for r, m in zip(self.plan.past, self.plan.allocation, strict=True)
        }

    def weighted_ckld_per_past(self) -> dict[str, float]:
        """The last measured weighted CKLD (nats) to each past scenario, if any."""
        return {
            self.repository.names[r]: w
            for r, w in zip(self.plan.past, self.plan.weighted_ckld, strict=False)
        }

    def state_dict(self) -> dict:
        """Model and repository state for a checkpoint."""
        return {
            "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "repository": self.repository.state_dict(),
            "current": self.current,
        }


def _window_arrays(arrays: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Whole windows [n, A, T, 2] and masks from repository sample arrays."""
    return np.concatenate([arrays["obs"], arrays["fut"]], axis=2), arrays["mask"]


def _scenes(positions: np.ndarray, mask: np.ndarray, obs_len: int, device: str) -> Scenes:
    """Scenes from windows with any mask layout: present agents moved first, padding trimmed."""
    order = np.argsort(~mask, axis=1, kind="stable")
    positions = np.take_along_axis(positions, order[:, :, None, None], axis=1)
    mask = np.take_along_axis(mask, order, axis=1)
    return Scenes.from_positions(positions, mask, obs_len, device).trimmed()
