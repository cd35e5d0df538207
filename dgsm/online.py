"""The learner online: windows arrive one by one while the ego drives; it predicts, trains a step
now and then under the strategy's constraints, and consolidates each scenario at its end.

Differences from the offline runner, on purpose:
- memory is allocated at each scenario's start with the equal-split fallback (the new scenario
  has no cases yet) and re-allocated from the measured weighted CKLD as soon as the scenario
  holds ``min_cases`` divergence cases, then again every ``reallocate_every`` new windows;
  past scenarios' MDNs are cached and refitted only if they change; nothing is fitted while a
  past scenario holds fewer than ``min_cases`` cases (no measurement with it can be reliable);
- a measurement asked for at tick t (``add_traffic`` is the learner's clock: once a tick) takes
  effect at tick t + ``divergence_delay``, whoever measures it: a ``DivergencePlanner`` in this
  process (``InlinePlanner``) or beside it, while the loop goes on; at that tick the learner
  waits for it if it is not done (``plan_waits`` counts those ticks), so the run gives the same
  bytes however long the fits take;
- the divergence cases come from the traffic (``add_traffic``): every tick, every agent the
  simulation runs whose last window is complete is a case, not only the few the ego perceives
  and predicts (2-4 per tick in the demo's scenarios, which would need 25-50 simulated minutes
  per scenario to reach the paper's 6,000 cases); a seeded reservoir keeps ``max_cases``;
- a constrained step uses a seeded minibatch of ``memory_batch`` samples of each past
  scenario's allocated memory (not the whole memory) so a step costs the same at any M_cl;
- Joint keeps every ended scenario's training windows (all visits, at most ``recent_windows``
  per scenario) and adds ``memory_batch`` of each past scenario's to every step's minibatch;
- forgetting is tested on held-out windows (a bounded seeded reservoir per scenario).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np
import torch

from dgsm import divergence as div
from dgsm import seeds
from dgsm.data import Scenes
from dgsm.errors import DgsmError
from dgsm.gem import GemConfig, ProjectionCounters
from dgsm.memory import (
    DivergenceMeasurement,
    DivergenceRequest,
    MemoryPlan,
    divergence_request,
    measure_request,
    plan_from,
)
from dgsm.metrics import agent_errors, constant_velocity
from dgsm.model import Prediction
from dgsm.predictor import (
    Constraints,
    Predictor,
    PredictorSetup,
    StgcnnPredictor,
    checked_predictor,
    make_predictor,
)
from dgsm.repository import ScenarioRepository
from dgsm.seeds import derived_seed
from dgsm.strategies import StepContext, concat_scenes, make_strategy
from dgsm.trainer import TrainConfig


@dataclass(frozen=True)
class OnlineConfig:
    """Tunables of online learning (window counts are per scenario). ``recent_windows`` is the
    current scenario's training buffer: at least ``min_cases`` (6,000) so the divergence can
    ever become reliable."""

    batch_size: int = 32
    warmup_windows: int = 64
    """No optimiser step until the current scenario holds this many training windows: a few
    overlapping first windows are one moment of traffic, and fitting them pulls the model
    away from what it knows (constant velocity, or its pretrained weights)."""
    recent_windows: int = 6_000
    memory_batch: int = 64
    holdout_windows: int = 300
    reallocate_every: int = 500
    max_agents: int = 16
    """Agents per window at most: the online loop predicts the ego's nearest this many."""
    divergence_delay: int = 100
    """Ticks from asking for a divergence measurement to the allocation it gives: the time a
    planner beside the loop has for the MDN fits (0: measured and allocated at once). Measured
    on ``simloop demo`` (2-core CPU, 2026-12-25; a measurement's fits take 20-40 s there):
    0 -> loop 151 s, 3 waits of 115 s in all; 100 -> 132 s, 2 waits of 80 s; 300 -> 45 s but
    no measurement in time for the 50-s scenarios it was asked in (it is dropped at the
    change). 100 (10 simulated s) takes effect within the scenario it measures."""

    def __post_init__(self) -> None:
        for name in (
            "batch_size",
            "warmup_windows",
            "recent_windows",
            "memory_batch",
            "holdout_windows",
            "reallocate_every",
            "max_agents",
        ):
            if getattr(self, name) < 1:
                raise DgsmError(f"online option {name.replace('_', '-')} must be at least 1")
        if self.divergence_delay < 0:
            raise DgsmError("online option divergence-delay must be at least 0")


ONLINE_TRAINING = TrainConfig(
    epochs=1,
    learning_rate=0.01,
    optimizer="adam",
    clip_norm=1.0,
    model="cv-residual",
    precision="fp32",
)
"""The learner's defaults online (``simloop run``, ``demo``, ``stress``), where they differ
from the paper's offline ones: a model that starts at constant velocity, and Adam, whose
per-parameter step sizes move the mean residual within a few hundred steps where SGD (at 0.05
with the gradient clipped to 1, or 0.5) stayed at constant velocity; ``ProjectedAdam``
projects Adam's own step, so GEM's guarantee holds for the step taken. Adam at 0.01: from
constant velocity, the few hundred steps of a scenario at 0.001 left the model at or above CV
(the README's table: 2026-12-25, online ADE over CV 1.06 -> 0.97 on ``sumo:roundabout``, 0.96
-> 0.76 on a dense one, 1.23 -> 1.10 on ``highway:intersection``); 0.03 diverged. Fine-tuning
pretrained weights wants less (``simloop.demo``: SGD at 0.01). fp32: online steps are
small (32 windows), where bf16's casts cost more than its matrix units give (``simloop run``
over highway merge and roundabout: realtime factor 6.2x in fp32, 5.2x in bf16)."""


def planner_seed(cfg: TrainConfig) -> int:
    """The seed of a run's divergence planner (its MDN fits derive theirs from it)."""
    return derived_seed(cfg.seed, seeds.ESTIMATES)


def online_predictor(cfg: TrainConfig, obs_frames: int, fut_frames: int) -> Predictor:
    """The predictor ``cfg.predictor`` names, made for windows of these lengths."""
    setup = PredictorSetup(obs_frames, fut_frames, cfg.seed, cfg.device, cfg)
    return make_predictor(cfg.predictor, setup)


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


class _CaseReservoir:
    """A seeded uniform reservoir of at most ``capacity`` divergence cases (rows)."""

    def __init__(self, capacity: int, condition_size: int, future_size: int, seed: int):
        self.condition = np.zeros((capacity, condition_size), dtype=np.float32)
        self.future = np.zeros((capacity, future_size), dtype=np.float32)
        self.seen = 0
        self.rng = np.random.default_rng(seed)

    def clear(self) -> None:
        """Forget every case."""
        self.seen = 0

    def add(self, cases: div.DivergenceCases) -> None:
        """Offer every case; each of the ``seen`` so far stays with the same probability."""
        capacity, n = len(self.condition), len(cases)
        index = self.seen + np.arange(n)
        slot = np.where(index < capacity, index, self.rng.integers(0, index + 1))
        keep = slot < capacity  # assigned in order: a later case in one slot replaces an earlier
        self.condition[slot[keep]] = cases.condition.numpy()[keep]
        self.future[slot[keep]] = cases.future.numpy()[keep]
        self.seen += n

    def cases(self) -> div.DivergenceCases:
        """The kept cases."""
        n = min(self.seen, len(self.condition))
        return div.DivergenceCases(self.condition[:n].copy(), self.future[:n].copy())


class DivergencePlanner(Protocol):
    """Measures the divergence requests of one online run, one at a time, in order."""

    def submit(self, request: DivergenceRequest) -> None:
        """Start measuring ``request`` (any earlier one is no longer wanted)."""

    def warm(self, name: str, cases: div.DivergenceCases, config: div.DivergenceConfig) -> None:
        """A scenario that later requests will hold as it is now: fit its MDNs ahead if that
        costs the caller nothing (the results are the same either way)."""

    def ready(self) -> bool:
        """Whether the last submitted request's measurement is done."""

    def result(self) -> DivergenceMeasurement:
        """The last submitted request's measurement, waiting for it if needed."""

    def close(self) -> None:
        """Stop measuring; nothing is submitted after."""


class InlinePlanner:
    """Measures in this process, when the result is asked for, with torch on every core for the
    fits (``_all_cpu_threads``) and the MDNs of unchanged cases cached."""

    def __init__(self, seed: int) -> None:
        self.estimates = div.EstimateCache(seed)
        self._request: DivergenceRequest | None = None

    def submit(self, request: DivergenceRequest) -> None:
        self._request = request

    def warm(self, name: str, cases: div.DivergenceCases, config: div.DivergenceConfig) -> None:
        """Nothing: a fit here would hold up the loop as much now as later."""

    def ready(self) -> bool:
        return True

    def result(self) -> DivergenceMeasurement:
        if self._request is None:
            raise DgsmError("divergence planner: no request submitted")
        with _all_cpu_threads():
            return measure_request(self._request, self.estimates)

    def close(self) -> None:
        self._request = None


class OnlineLearner:
    """Model, strategy, repository and buffers of one online run (see the module docstring)."""

    def __init__(
        self,
        cfg: TrainConfig,
        online: OnlineConfig,
        obs_frames: int = 20,
        fut_frames: int = 40,
        log: Callable[[str], None] | None = None,
        predictor: Predictor | None = None,
        planner: DivergencePlanner | None = None,
    ) -> None:
        self.cfg, self.online = cfg, online
        self.obs_frames, self.fut_frames = obs_frames, fut_frames
        self.log = log or (lambda message: None)
        self.strategy = make_strategy(cfg.strategy)
        self.predictor = (
            online_predictor(cfg, obs_frames, fut_frames)
            if predictor is None
            else checked_predictor(predictor, type(predictor).__name__)
        )
        self.repository = ScenarioRepository(cfg.memory, derived_seed(cfg.seed, seeds.REPOSITORY))
        self.div_cfg = cfg.divergence.for_windows(obs_frames, fut_frames)
        self.gem = GemConfig(cfg.margin, cfg.eps, cfg.solver)
        self.counters = ProjectionCounters()
        self.generator = torch.Generator().manual_seed(derived_seed(cfg.seed, seeds.TRAIN_DRAWS))
        self.current: str | None = None
        self.scenario_index = -1
        self.plan = MemoryPlan([], [])
        self.memories: list[Scenes] = []
        self.recent = _WindowBuffer(
            online.recent_windows, online.max_agents, self.frames, 0, reservoir=False
        )
        self.holdout: dict[str, _WindowBuffer] = {}
        self.traffic = _CaseReservoir(
            self.div_cfg.max_cases,
            self.div_cfg.condition_size,
            self.div_cfg.future_size,
            derived_seed(cfg.seed, seeds.TRAFFIC_RESERVOIR),
        )
        self.planner = planner or InlinePlanner(planner_seed(cfg))
        self.windows_since_plan = 0
        self.measured = False
        self.ticks = -1
        """The current tick: ``add_traffic`` calls so far, less one."""
        self.pending: int | None = None
        """The tick the measurement the planner is working on was asked for."""
        self.plan_tick: int | None = None
        """The tick the plan in effect was asked for (None: not from a measurement)."""
        self.plan_waits = 0
        self.plan_wait_seconds = 0.0
        self.train_steps = 0
        self.skipped_steps = 0
        self.last_loss = float("nan")

    @property
    def frames(self) -> int:
        """Frames per window."""
        return self.obs_frames + self.fut_frames

    def begin_scenario(self, name: str) -> None:
        """Consolidate the previous scenario (its MDNs then fitted ahead where the planner can,
        ``DivergencePlanner.warm``) and start ``name`` with the fallback allocation."""
        previous = self.current
        self.end_scenario()
        if (
            self.strategy.uses_divergence
            and previous in self.repository.names
            and self.repository.kept(previous, "cases") >= self.div_cfg.min_cases
        ):
            stored = div.DivergenceCases(**self.repository.cases(previous))
            self.planner.warm(previous, stored, self.div_cfg)
        self.scenario_index += 1
        self.current = name
        self.recent.clear()
        self.traffic.clear()
        self.pending = None
        self.plan_tick = None
        self.measured = False
        self.windows_since_plan = 0
        if name not in self.holdout:
            self.holdout[name] = _WindowBuffer(
                self.online.holdout_windows,
                self.online.max_agents,
                self.frames,
                derived_seed(self.cfg.seed, seeds.HOLDOUT_BUFFER, len(self.holdout)),
                reservoir=True,
            )
        self._replan()

    def end_scenario(self) -> None:
        """Store the current scenario's training windows and cases in the repository (and,
        for Joint, keep its training windows whole)."""
        if self.current is None or len(self.recent) == 0:
            return
        positions, mask = self.recent.arrays()
        samples = {
            "obs": positions[:, :, : self.obs_frames],
            "fut": positions[:, :, self.obs_frames :],
            "mask": mask,
        }
        self.repository.add(self.current, samples, self._current_cases().as_arrays())
        if self.strategy.trains_on_past:
            self._keep_training_windows(_scenes(positions, mask, self.obs_frames, self.cfg.device))
        self.recent.clear()

    @cached_property
    def past_training(self) -> dict[str, Scenes]:
        """Joint only: every ended scenario's training windows, all visits, by name."""
        return {}

    def _keep_training_windows(self, scenes: Scenes) -> None:
        """Add the ended visit's windows to its scenario's; a seeded uniform subset of at most
        ``recent_windows`` windows when its visits hold more."""
        earlier = self.past_training.get(self.current)
        if earlier is not None:
            scenes = concat_scenes([earlier, scenes])
        bound = self.online.recent_windows
        if len(scenes) > bound:
            rng = np.random.default_rng(
                derived_seed(self.cfg.seed, seeds.RECENT_WINDOWS, self.scenario_index)
            )
            pick = torch.from_numpy(np.sort(rng.choice(len(scenes), bound, replace=False)))
            scenes = scenes[pick].trimmed()
        self.past_training[self.current] = scenes

    def _past_training_minibatches(self) -> list[Scenes]:
        """A seeded minibatch of ``memory_batch`` kept training windows of each past scenario
        (Joint only: no other strategy keeps any)."""
        return [self._minibatch(scenes) for scenes in self.past_training.values()]

    def _current_cases(self) -> div.DivergenceCases:
        """The current scenario's divergence cases (a seeded reservoir of ``max_cases``)."""
        return self.traffic.cases()

    def add_traffic(self, positions: np.ndarray) -> None:
        """One tick (the learner's clock: a measurement asked for earlier may take effect now)
        and its divergence cases: one per agent of the traffic [n, T, 2] complete over a window
        ending now, each with its nearest among them. Only strategies that measure the
        divergence keep them."""
        self.ticks += 1
        self._apply_when_due()
        if not self.strategy.uses_divergence or len(positions) == 0:
            return
        mask = np.ones((1, len(positions)), dtype=bool)
        self.traffic.add(div.build_cases(positions[None], mask, self.div_cfg))
        self._reallocate_when_due()

    def _replan(self, measurement: DivergenceMeasurement | None = None) -> None:
        """Allocate memory to the past scenarios, from ``measurement`` when given."""
        self.plan = plan_from(
            self.strategy, self.repository, self.current or "", measurement, self.cfg, self.log
        )
        short = self._past_short_of_cases() if self.plan.fallback else []
        if short and measurement is None:
            self.plan.reason = "; ".join(short)
        self.memories = [
            _scenes(*_window_arrays(self.repository.memory(r, m)), self.obs_frames, self.cfg.device)
            for r, m in zip(self.plan.past, self.plan.allocation, strict=True)
            if m > 0
        ]

    def _request_measurement(self) -> None:
        """Ask the planner for the divergence of the current scenario's cases now; it takes
        effect ``divergence_delay`` ticks later."""
        seed = derived_seed(self.cfg.seed, seeds.MEMORY_PLAN, self.scenario_index, self.recent.seen)
        request = divergence_request(
            self.repository, self.current or "", self._current_cases(), self.div_cfg, seed
        )
        self.planner.submit(request)
        self.pending = self.ticks
        self.measured = True
        self.windows_since_plan = 0
        self._apply_when_due()

    def _apply_when_due(self) -> None:
        """Allocate from the pending measurement once ``divergence_delay`` ticks have passed
        since it was asked for, waiting for the planner if it is not done."""
        if self.pending is None or self.ticks < self.pending + self.online.divergence_delay:
            return
        waits, started = not self.planner.ready(), time.perf_counter()
        measurement = self.planner.result()
        if waits:
            self.plan_waits += 1
            self.plan_wait_seconds += time.perf_counter() - started
        self.plan_tick, self.pending = self.pending, None
        self._replan(measurement)
        if not self.plan.fallback:
            self.log(f"    memory re-allocated from the weighted CKLD: {self.plan.allocation}")

    def add_window(self, positions: np.ndarray, mask: np.ndarray, holdout: bool) -> None:
        """One finished window [A, T, 2] (focal first) of the current scenario, at most
        ``OnlineConfig.max_agents`` agents (DgsmError otherwise: none is dropped unseen)."""
        if len(positions) > self.online.max_agents:
            raise DgsmError(
                f"online window of {len(positions)} agents: more than OnlineConfig.max_agents="
                f"{self.online.max_agents}"
            )
        if holdout:
            self.holdout[self.current].add(positions, mask)
            return
        self.recent.add(positions, mask)
        self.windows_since_plan += 1
        self._reallocate_when_due()

    def _reallocate_when_due(self) -> None:
        """Ask for a divergence measurement as soon as the scenario holds ``min_cases`` cases,
        then again every ``reallocate_every`` training windows (never while one is pending, and
        never while a past scenario holds too few cases for any measurement to be reliable)."""
        due = not self.measured or self.windows_since_plan >= self.online.reallocate_every
        if (
            self.strategy.uses_divergence
            and self.plan.past
            and due
            and self.pending is None
            and self.traffic.seen >= self.div_cfg.min_cases
            and not self._past_short_of_cases()
        ):
            self._request_measurement()

    def _past_short_of_cases(self) -> list[str]:
        """Why each past scenario of the plan that kept fewer than ``min_cases`` divergence
        cases cannot have a reliable estimate (``ScenarioEstimate.problem``'s words). A
        measurement with one of them is unreliable whatever its MDNs give, so none is fitted."""
        kept = {self.repository.names[r]: self.repository.kept(r, "cases") for r in self.plan.past}
        return [
            div.too_few_cases(name, count, self.div_cfg)
            for name, count in kept.items()
            if count < self.div_cfg.min_cases
        ]

    def train_step(self) -> float | None:
        """One optimiser step on a seeded minibatch of recent windows; the loss or None."""
        if len(self.recent) < max(2, self.online.warmup_windows):
            return None
        positions, mask = self.recent.arrays()
        pick = torch.randint(
            len(positions), (min(self.online.batch_size, len(positions)),), generator=self.generator
        ).numpy()
        batch = _scenes(positions[pick], mask[pick], self.obs_frames, self.cfg.device)
        memories = [self._minibatch(m) for m in self.memories]
        past_train = self._past_training_minibatches()
        batch = self.strategy.training_set(batch, past_train)
        ctx = StepContext(memories, self.gem, self.counters, self.generator, len(batch))
        loss = self.predictor.update(batch, Constraints(self.strategy, ctx))
        if loss is None:
            return None
        if not math.isfinite(loss):
            self.skipped_steps += 1
            return None
        self.train_steps += 1
        self.last_loss = float(loss)
        return self.last_loss

    def _minibatch(self, memory: Scenes) -> Scenes:
        n = min(len(memory), self.online.memory_batch)
        pick = torch.randperm(len(memory), generator=self.generator)[:n]
        return memory[pick.to(memory.device)].trimmed()

    @torch.no_grad()
    def predict(self, obs: np.ndarray) -> Prediction:
        """The predictor's future of every agent of one scene obs [A, To, 2] (metres)."""
        scenes = Scenes.from_arrays(
            obs[None],
            np.zeros((1, len(obs), self.fut_frames, 2), dtype=np.float32),
            np.ones((1, len(obs)), dtype=bool),
            self.cfg.device,
        )
        return self.predictor.predict(scenes)

    @torch.no_grad()
    def evaluate_holdout(self) -> dict[str, dict[str, float]]:
        """Held-out ADE (m) of the predictor's mean paths (``ade``) and of constant velocity
        (``cv_ade``) on every scenario's held-out windows seen so far: figure -> scenario -> m."""
        result: dict[str, dict[str, float]] = {"ade": {}, "cv_ade": {}}
        for name, buffer in self.holdout.items():
            if len(buffer) == 0:
                continue
            positions, mask = buffer.arrays()
            scenes = _scenes(positions, mask, self.obs_frames, self.cfg.device)
            totals = np.zeros(2)
            for batch in scenes.minibatches(self.cfg.eval_batch, 0, shuffle=False):
                paths = (
                    self.predictor.predict(batch).mean,
                    constant_velocity(batch.obs, batch.fut_frames),
                )
                for i, path in enumerate(paths):
                    ade, _ = agent_errors(path.to(batch.device), batch.fut)
                    totals[i] += float(ade[batch.mask].sum())
            agents = int(scenes.mask.sum())
            for key, total in zip(result, totals, strict=True):
                result[key][name] = round(total / agents, 4)
        return result

    def memory_per_past(self) -> dict[str, int]:
        """Memory samples allocated to each past scenario now."""
        return {
            self.repository.names[r]: m
            for r, m in zip(self.plan.past, self.plan.allocation, strict=True)
        }

    def weighted_ckld_per_past(self) -> dict[str, float]:
        """The last measured weighted CKLD (nats, mean over the repeats) to each past scenario."""
        return {
            self.repository.names[r]: w
            for r, w in zip(self.plan.past, self.plan.weighted_ckld, strict=False)
        }

    def weighted_ckld_interval_per_past(self) -> dict[str, list[float]]:
        """[low, high] of the last measured weighted CKLD (nats) to each past scenario."""
        return {
            self.repository.names[r]: interval
            for r, interval in zip(self.plan.past, self.plan.weighted_interval, strict=False)
        }

    def state_dict(self) -> dict:
        """Repository, scenario and predictor name for a checkpoint, the predictor's state as
        ``model`` when it has one (and the Social-STGCNN's ``variant``)."""
        state = {
            "repository": self.repository.state_dict(),
            "current": self.current,
            "predictor": self.cfg.predictor,
        }
        saved = getattr(self.predictor, "state_dict", None)
        if callable(saved):
            state["model"] = saved()
        if isinstance(self.predictor, StgcnnPredictor):
            state["variant"] = self.predictor.model.config.variant
        return state


_fits_on_every_core = [True]
"""Whether ``_all_cpu_threads`` raises torch's threads (False inside ``fits_on_torch_threads``)."""


def fits_take_every_core() -> bool:
    """Whether an online run's MDN fits take every core (False inside ``fits_on_torch_threads``,
    as in the jobs of a sweep, which fill the cores themselves)."""
    return _fits_on_every_core[-1]


def fit_threads() -> int:
    """The torch threads an online run's MDN fits take: every core, or inside
    ``fits_on_torch_threads`` the thread count torch has now."""
    threads = torch.get_num_threads()
    return max(threads, os.cpu_count() or 1) if fits_take_every_core() else threads


@contextmanager
def _all_cpu_threads() -> Iterator[None]:
    """Torch on ``fit_threads()`` threads for a while: fits in the loop's process block it, so
    the simulator that the per-tick work leaves a core to (``--threads``) is idle meanwhile."""
    previous = torch.get_num_threads()
    torch.set_num_threads(fit_threads())
    try:
        yield
    finally:
        torch.set_num_threads(previous)


@contextmanager
def fits_on_torch_threads() -> Iterator[None]:
    """Inside, the MDN fits of an online run keep torch's thread count instead of taking every
    core: for the jobs of a sweep, which fill the cores with jobs (a fit on every core in each
    of N jobs at once runs N x the cores' threads, slower than one job after another)."""
    _fits_on_every_core.append(False)
    try:
        yield
    finally:
        _fits_on_every_core.pop()


def _window_arrays(arrays: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Whole windows [n, A, T, 2] and masks from repository sample arrays."""
    return np.concatenate([arrays["obs"], arrays["fut"]], axis=2), arrays["mask"]


def _scenes(positions: np.ndarray, mask: np.ndarray, obs_frames: int, device: str) -> Scenes:
    """Scenes from windows with any mask layout: present agents moved first, padding trimmed."""
    order = np.argsort(~mask, axis=1, kind="stable")
    positions = np.take_along_axis(positions, order[:, :, None, None], axis=1)
    mask = np.take_along_axis(mask, order, axis=1)
    return Scenes.from_positions(positions, mask, obs_frames, device).trimmed()
