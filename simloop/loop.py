"""The online loop: the ego drives through a stream of scenarios while the learner predicts,
is scored and trains, and Rerun shows predictions against ground truth.

Every tick (one frame, 0.1 s):
  1. read the frame's agents from the simulator (or the recording being replayed);
  2. perceive the agents within ``perception_radius`` of the ego;
  3. predict the next ``fut_frames`` of every perceived agent with ``obs_frames`` of history,
     in one batched forward pass (one scene: the ego's neighbourhood);
  4. score the prediction made ``fut_frames`` ticks ago against what happened (prequential
     ADE/FDE), and constant velocity (CV) on the same agents and future, and turn that window
     into a held-out sample (or, with ``train_agents="perceived"``, a training one);
  5. with ``train_agents="all"`` (the default), turn the window that has just ended of every
     agent of the simulation into training scenes (``traffic_scenes``): the simulator knows
     every agent's future, not only the perceived ones';
  6. every ``train_every`` ticks, ``updates_per_tick`` optimiser steps of the learner;
  7. every ``eval_every`` ticks and on each scenario's last tick, test on the held-out windows
     of every scenario seen so far (model and CV).
Held-out windows come from blocks counted from each scenario's start, the second block of every
``holdout_every`` (so each scenario is tested from its second block on). A block is
``block_ticks`` long, or half the scenario where that is shorter, but never shorter than one
window plus ``min_holdout_windows - 1`` ticks; a scenario must hold two such blocks. A window
touching both a held-out and a training block is used for neither, so training never sees
held-out frames.
"""

from __future__ import annotations

import contextlib
import io
import math
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import psutil
import torch

from dgsm.metrics import constant_velocity
from dgsm.online import (
    DivergencePlanner,
    OnlineConfig,
    OnlineLearner,
    fits_take_every_core,
    online_predictor,
    planner_seed,
)
from dgsm.predictor import Predictor
from dgsm.strategies import make_strategy
from dgsm.trainer import CHECKPOINT, TrainConfig
from scenarios.cache import write_atomic, write_json
from scenarios.errors import ScenarioError, SimulatorError
from scenarios.seeds import derive_seed
from scenarios.spec import Spec, open_spec
from scenarios.tracks import FRAME_SECONDS, Tracks
from simloop import report
from simloop.divergence_worker import WorkerPlanner
from simloop.errors import SimloopError
from simloop.interrupts import held_interrupts
from simloop.metrics import (
    HoldoutPoint,
    OnlineMetrics,
    OnlinePoint,
    OnlineRunConfig,
    OnlineScore,
    Segment,
)
from simloop.progress import clock
from simloop.viz import AgentsFrame, PredictionsFrame, RerunSink, VizConfig

Log = Callable[[str], None]


def ticks_of(seconds: float) -> int:
    """Whole ticks in ``seconds`` of simulated time (at least 1)."""
    return max(1, int(round(seconds / FRAME_SECONDS)))


TRAIN_AGENTS = ("all", "perceived")
"""Whose windows the online learner trains on (``LoopConfig.train_agents``)."""


@dataclass(frozen=True)
class LoopConfig:
    """Tunables of the online loop; times in seconds of simulated time, counts in ticks."""

    perception_radius: float = 50.0
    obs_frames: int = 20
    fut_frames: int = 40
    train_every: int = 2
    updates_per_tick: int = 1
    """Optimiser steps at each training tick (every ``train_every`` ticks)."""
    train_agents: str = "all"
    """``all``: the learner trains on scenes of every agent of the simulation whose window has
    just ended (``traffic_scenes``); ``perceived``: on the perceived scene only. What is
    predicted, scored, held out and shown is the perceived scene either way."""
    cv_gate: bool = True
    """Deliver a blend of the model's and constant velocity's paths weighted by their recent
    online ADEs in the current scenario on the same agents (``CvGate``): after a change to
    traffic the model does not know, what the ego is given moves to CV's until the model has
    adapted. The model's own figures (``ade``, held-out, forgetting) are unchanged by it;
    ``gated_ade`` scores what was delivered."""
    gate_agents: int = 50
    """Scored agents the gate's recent ADEs average over (exponential averages of that span)."""
    eval_every: int = 100
    """Ticks between held-out evaluations; each scenario's last tick is evaluated too."""
    seconds_per_scenario: float = 60.0
    duration: float | None = None
    block_ticks: int = 100
    """Longest block (ticks) of held-out or training windows; shorter scenarios get blocks of
    half their length (see ``block_length``)."""
    holdout_every: int = 4
    """The second block of every ``holdout_every`` is held out (at least 2)."""
    min_holdout_windows: int = 5
    """Windows a block holds at least: the shortest block is one window plus this minus 1
    ticks, and a scenario must last two such blocks (12.8 s at the defaults)."""
    chunk_frames: int = 50
    min_agents: int = 2
    scalars_every: int = 10
    max_restarts: int = 5

    def __post_init__(self) -> None:
        if not self.perception_radius > 0:
            raise SimloopError(f"--perception-radius {self.perception_radius}: must be positive")
        if not self.seconds_per_scenario > 0:
            raise SimloopError(
                f"--seconds-per-scenario {self.seconds_per_scenario}: must be positive"
            )
        if self.duration is not None and not self.duration > 0:
            raise SimloopError(f"--duration {self.duration}: must be positive")
        if self.train_agents not in TRAIN_AGENTS:
            raise SimloopError(
                f"--train-agents {self.train_agents!r}: one of {', '.join(TRAIN_AGENTS)}"
            )
        for name in (
            "train_every",
            "updates_per_tick",
            "gate_agents",
            "eval_every",
            "block_ticks",
            "min_holdout_windows",
            "chunk_frames",
            "scalars_every",
        ):
            if getattr(self, name) < 1:
                raise SimloopError(f"--{name.replace('_', '-')} must be at least 1")
        if self.holdout_every < 2:
            raise SimloopError(f"holdout_every {self.holdout_every}: must be at least 2")
        if self.block_ticks < self.min_block:
            raise SimloopError(
                f"block_ticks {self.block_ticks}: must be at least {self.min_block} (one window "
                f"plus min_holdout_windows - 1)"
            )
        if ticks_of(self.seconds_per_scenario) < 2 * self.min_block:
            raise SimloopError(
                f"--seconds-per-scenario {self.seconds_per_scenario:g}: at least "
                f"{2 * self.min_block * FRAME_SECONDS:.1f} s are needed to hold out "
                f"{self.min_holdout_windows} windows of {self.window * FRAME_SECONDS:.1f} s "
                f"after a training block"
            )

    @property
    def window(self) -> int:
        """Frames per window: observed plus future."""
        return self.obs_frames + self.fut_frames

    @property
    def min_block(self) -> int:
        """The shortest block, ticks: ``min_holdout_windows`` windows fit in it."""
        return self.window + self.min_holdout_windows - 1

    def block_length(self, ticks: int) -> int:
        """Block length (ticks) of a scenario of ``ticks`` ticks: half of it, clamped to
        [``min_block``, ``block_ticks``], so its second block, the held-out one, is complete."""
        return max(self.min_block, min(self.block_ticks, ticks // 2))


@dataclass
class ScenarioScore:
    """Online figures of one scenario (summed over its visits)."""

    ade_sum: float = 0.0
    fde_sum: float = 0.0
    cv_ade_sum: float = 0.0
    cv_fde_sum: float = 0.0
    gated_ade_sum: float = 0.0
    gated_fde_sum: float = 0.0
    agents: int = 0
    predictions: int = 0
    cv_predictions: int = 0
    train_steps: int = 0
    windows: int = 0
    holdout: int = 0
    seconds: float = 0.0

    def as_dict(self) -> OnlineScore:
        """The figures metrics.json reports: mean ADE/FDE (m) of the model and of constant
        velocity over the scored agents, counts."""
        return {
            "ade": self.mean(self.ade_sum),
            "fde": self.mean(self.fde_sum),
            "cv_ade": self.mean(self.cv_ade_sum),
            "cv_fde": self.mean(self.cv_fde_sum),
            "gated_ade": self.mean(self.gated_ade_sum),
            "gated_fde": self.mean(self.gated_fde_sum),
            "predictions": self.predictions,
            "cv_predictions": self.cv_predictions,
            "scored_agents": self.agents,
            "train_steps": self.train_steps,
            "windows": self.windows,
            "holdout_windows": self.holdout,
            "sim_seconds": round(self.seconds, 1),
        }

    def mean(self, total: float) -> float | None:
        """``total`` (m) per scored agent, rounded to 0.1 mm; None before any was scored."""
        return round(total / self.agents, 4) if self.agents else None


GATE_POWER = 4.0
"""p of the CV gate's blend. Measured on highway merge, roundabout and intersection, 60 s each
from a fresh model (seed 0, D-GSM; 2026-12-25), gated online ADE against the model's 1.805 /
6.383 / 4.422 m and CV's 1.916 / 7.120 / 3.231 m: p = 2 1.792 / 6.439 / 3.467, p = 4 1.791 /
6.531 / 3.434, p = 8 1.793 / 6.598 / 3.428, a hard switch to the lower recent ADE 1.844 / 6.747
/ 3.470; on ``simloop demo``, whose pretrained model leads CV everywhere (model 1.090 / 2.776 /
0.727 m), p = 4 1.120 / 2.871 / 0.753, p = 8 1.103 / 2.811 / 0.753. 4 and 8 are within a
few % of each other; 4 is the one the tests and the README measured first."""


@dataclass
class CvGate:
    """What the loop delivers: the model's paths until agents of the current scenario have been
    scored, then a blend of the model's and constant velocity's weighted by their recent online
    ADEs on the same agents (exponential averages over about ``span`` scored agents, restarted
    at each scenario; ``model_weight``): the lower a predictor's recent error, the larger its
    share."""

    span: int
    model: float | None = None
    cv: float | None = None

    def restart(self) -> None:
        """A new scenario: nothing is known of either predictor in it."""
        self.model = self.cv = None

    def add(self, model_ade: float, cv_ade: float, agents: int) -> None:
        """One scored prediction: the ADE sums (m) of the model and of CV over its ``agents``."""
        keep = (1.0 - 1.0 / self.span) ** agents
        for name, total in (("model", model_ade), ("cv", cv_ade)):
            mean, recent = total / agents, getattr(self, name)
            setattr(self, name, mean if recent is None else keep * recent + (1 - keep) * mean)

    @property
    def model_weight(self) -> float:
        """The model's share of the delivered paths: 1 until something is scored, then
        ``cv^p / (model^p + cv^p)`` of the recent ADEs (p = ``GATE_POWER``)."""
        if self.model is None:
            return 1.0
        model, cv = (max(value, 1e-6) ** GATE_POWER for value in (self.model, self.cv))
        return cv / (model + cv)


@dataclass
class Pending:
    """A prediction waiting for its future: the agents' ids, slots, mean and CV paths, and the
    model's share of the delivered paths."""

    track_ids: np.ndarray
    slots: np.ndarray
    mean: np.ndarray
    cv: np.ndarray
    model_weight: float = 1.0


class History:
    """The last ``window`` frames of every agent: a ring of positions, NaN where absent."""

    def __init__(self, window: int, slots: int = 256) -> None:
        self.window = window
        self.xy = np.full((slots, window, 2), np.nan)
        self.slot_of: dict[int, int] = {}
        self.last_seen = np.full(slots, -(10**9), dtype=np.int64)
        self.track_of = np.full(slots, -1, dtype=np.int64)

    def write(self, tick: int, track_ids: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """Record one frame at ``tick``; returns the agents' slots."""
        column = tick % self.window
        self.xy[:, column] = np.nan
        slots = np.empty(len(track_ids), dtype=np.int64)
        for i, tid in enumerate(track_ids.tolist()):
            slot = self.slot_of.get(tid)
            if slot is None:
                slot = self._free_slot(tick)
                self.slot_of[tid] = slot
                self.track_of[slot] = tid
            slots[i] = slot
        self.xy[slots, column] = xy
        self.last_seen[slots] = tick
        return slots

    def _free_slot(self, tick: int) -> int:
        stale = np.flatnonzero(self.last_seen <= tick - self.window)
        if len(stale) == 0:
            grow = len(self.last_seen)
            self.xy = np.concatenate([self.xy, np.full((grow, self.window, 2), np.nan)])
            self.last_seen = np.concatenate([self.last_seen, np.full(grow, -(10**9))])
            self.track_of = np.concatenate([self.track_of, np.full(grow, -1)])
            stale = np.arange(grow, 2 * grow)
        slot = int(stale[0])
        old = int(self.track_of[slot])
        if old >= 0:
            self.slot_of.pop(old, None)
        self.xy[slot] = np.nan
        self.last_seen[slot] = tick
        return slot

    def paths(self, tick: int, slots: np.ndarray, frames: int) -> np.ndarray:
        """Positions [n, frames, 2] of ``slots`` over the ``frames`` ticks ending at ``tick``."""
        columns = np.arange(tick - frames + 1, tick + 1) % self.window
        return self.xy[slots][:, columns]


def _frames(run: Iterator[Tracks], spec: Spec) -> Iterator[tuple[Tracks, np.ndarray]]:
    """(chunk, row indices) of each frame of a source's chunks, in frame order; SimloopError
    on a chunk recorded at another rate than one frame per tick."""
    for chunk in run:
        if not math.isclose(chunk.dt, FRAME_SECONDS):
            raise SimloopError(
                f"{spec}: frames {chunk.dt:g} s apart; the online loop ticks every "
                f"{FRAME_SECONDS:g} s"
            )
        if len(chunk) == 0:
            continue
        order = np.argsort(chunk.frame, kind="stable")
        frames = chunk.frame[order]
        edges = np.flatnonzero(np.diff(frames)) + 1
        for rows in np.split(order, edges):
            yield chunk, rows


def scenario_frames(
    spec: Spec,
    params: dict,
    seed: int,
    options: dict[str, str],
    cfg: LoopConfig,
    count_faults: Callable[[int], None],
    log: Log,
) -> Iterator[tuple[Tracks, np.ndarray, bool]]:
    """Every frame of one scenario as (chunk, row indices, fresh); ``fresh`` marks the first
    frame of a run or of a recording, whose agents are new ones. A simulator whose run raises
    is reopened with a derived seed up to ``cfg.max_restarts`` times, then the scenario ends
    (SimulatorError when it gave no frame at all). Only the simulator's faults are survived:
    bad data or a source that gives up (SimloopError, ScenarioError) propagate. Every fault,
    those a source survives inside its run included, goes to ``count_faults``."""
    run_seed, restarts, given = seed, 0, 0
    while True:
        run = open_spec(spec, params, run_seed, options, cfg.chunk_frames)
        frames = _frames(run, spec)
        recording: object = _NEW_RUN
        survived = 0
        try:
            while True:
                try:
                    chunk, rows = next(frames)
                except StopIteration:  # a recording that ends ends its scenario
                    return
                except (SimloopError, ScenarioError):  # bad data or a source giving up
                    raise
                except Exception as exc:  # noqa: BLE001 - a simulator fault of any kind
                    restarts += 1
                    count_faults(1)
                    log(f"    simulator fault ({type(exc).__name__}: {exc}); restart {restarts}")
                    if restarts <= cfg.max_restarts:
                        run_seed = derive_seed(run_seed, restarts)
                        break
                    if given == 0:
                        raise SimulatorError(
                            f"{spec}: the simulator failed {restarts} times in a row and "
                            f"simulated nothing, last: {type(exc).__name__}: {exc}"
                        ) from None
                    log(f"    {spec}: {restarts} faults, moving on to the next scenario")
                    return
                if run.faults > survived:
                    survived = run.faults
                    cause = getattr(run, "last_fault", None) or "cause not given"
                    log(f"    simulator fault ({cause}); restarted inside {spec}")
                fresh = chunk.recording != recording
                recording = chunk.recording
                given += 1
                yield chunk, rows, fresh
        finally:
            count_faults(run.faults)
            run.close()


_NEW_RUN = object()
"""The recording before a run's first frame: no chunk's, so that frame is fresh."""


@dataclass
class Perceived:
    """One tick's agents as the ego perceives them: every agent of the frame (``ids``, ``xy``
    [n, 2] m, history ``slots``, the ``ego``'s index), their observed paths [n, To, 2] (NaN
    before an agent was seen), the complete windows of the traffic ending now [k, T, 2] and
    ``order``: the agents to predict (within the perception radius, observed over every
    frame), nearest the ego first, at most ``max_agents``."""

    ids: np.ndarray
    xy: np.ndarray
    slots: np.ndarray
    ego: int
    observed: np.ndarray
    traffic: np.ndarray
    order: np.ndarray


def perceive(
    chunk: Tracks,
    rows: np.ndarray,
    history: History,
    tick: int,
    ego_id: int | None,
    cfg: LoopConfig,
    max_agents: int,
) -> Perceived:
    """Record the frame's agents in ``history`` at ``tick`` and perceive them from the ego: the
    flagged agent, else the last tick's ego while it is there, else the first agent."""
    ids = chunk.track_id[rows]
    xy = np.stack([chunk.x[rows], chunk.y[rows]], axis=1)
    slots = history.write(tick, ids, xy)
    traffic = history.paths(tick, slots, cfg.window)
    ego_rows = np.flatnonzero(chunk.ego[rows])
    if len(ego_rows):
        ego = int(ego_rows[0])
    elif ego_id is not None and ego_id in ids:
        ego = int(np.flatnonzero(ids == ego_id)[0])
    else:
        ego = 0
    within = np.hypot(*(xy - xy[ego]).T) <= cfg.perception_radius
    observed = history.paths(tick, slots, cfg.obs_frames)
    candidates = np.flatnonzero(within & np.isfinite(observed).all(axis=(1, 2)))
    order = candidates[np.argsort(np.hypot(*(xy[candidates] - xy[ego]).T))][:max_agents]
    return Perceived(
        ids,
        xy,
        slots,
        ego,
        observed,
        traffic[np.isfinite(traffic).all(axis=(1, 2))],
        order,
    )


def due_futures(
    pending: deque[tuple[int, Pending]], history: History, tick: int, cfg: LoopConfig
) -> Iterator[tuple[int, Pending, np.ndarray, np.ndarray]]:
    """The predictions whose future has just become known at ``tick``, taken off ``pending``:
    (tick made, prediction, which of its agents were there throughout [m], their windows
    [m, T, 2]); predictions none of whose agents stayed are dropped."""
    while pending and pending[0][0] <= tick - cfg.fut_frames:
        made, item = pending.popleft()
        if made != tick - cfg.fut_frames:
            continue
        window = history.paths(tick, item.slots, cfg.window)
        same_track = history.track_of[item.slots] == item.track_ids
        complete = same_track & np.isfinite(window).all(axis=(1, 2))
        if complete.any():
            yield made, item, complete, window


def traffic_scenes(
    windows: np.ndarray, obs_frames: int, radius: float, max_agents: int, min_agents: int
) -> list[np.ndarray]:
    """The complete windows of the traffic [k, T, 2] as scenes to train on, each [A, T, 2]: the
    first agent not yet in a scene and the others not yet in one within ``radius`` of it at the
    last observed frame, nearest first, at most ``max_agents`` (as the ego would perceive them
    from there). Every agent is in one scene at most; scenes of fewer than ``min_agents`` are
    left out."""
    at = windows[:, obs_frames - 1]
    free = np.ones(len(windows), dtype=bool)
    scenes = []
    for first in range(len(windows)):
        if not free[first]:
            continue
        distance = np.hypot(*(at - at[first]).T)
        near = np.flatnonzero(free & (distance <= radius))
        near = near[np.argsort(distance[near], kind="stable")][:max_agents]
        free[near] = False
        if len(near) >= min_agents:
            scenes.append(windows[near])
    return scenes


@dataclass
class LoopResult:
    """What a run measured; ``as_metrics`` gives metrics.json."""

    online: dict[str, ScenarioScore] = field(default_factory=dict)
    segments: list[Segment] = field(default_factory=list)
    forgetting_curve: list[HoldoutPoint] = field(default_factory=list)
    online_curve: list[OnlinePoint] = field(default_factory=list)
    sim_seconds: float = 0.0
    wall_seconds: float = 0.0
    simulator_restarts: int = 0
    interrupted: bool = False
    rss_mb: list[float] = field(default_factory=list)


class OnlineLoop:
    """Drives one stream through the learner and the sink (see the module docstring)."""

    def __init__(
        self,
        variants: Iterator[tuple[Spec, int]],
        loop: LoopConfig,
        train: TrainConfig,
        online: OnlineConfig,
        sink: RerunSink,
        options: dict[str, str] | None = None,
        log: Log | None = None,
        predictor: Predictor | None = None,
        planner: DivergencePlanner | None = None,
    ) -> None:
        self.variants = variants
        self.cfg = loop
        self.train_cfg = train
        self.sink = sink
        self.options = options or {}
        self.log = log or (lambda message: None)
        self.learner = OnlineLearner(
            train, online, loop.obs_frames, loop.fut_frames, self.log, predictor, planner
        )
        self.result = LoopResult()
        self.tick = 0
        self.segment_start = 0
        self.block = loop.block_ticks
        self._plan: object = None
        self.gate = CvGate(loop.gate_agents)
        self._weight = 1.0
        self._process = psutil.Process()
        self._started = time.perf_counter()

    def run(self) -> LoopResult:
        """Run until the stream or ``duration`` ends, or Ctrl-C; the learner ends consolidated."""
        started = self._started = time.perf_counter()
        train = self.train_cfg
        self.log(f"{train.predictor} in {train.precision} on {train.device}")
        try:
            for index, (spec, seed) in enumerate(self.variants):
                if self._out_of_time():
                    break
                self._scenario(index, spec, seed)
        except KeyboardInterrupt:
            self.result.interrupted = True
            self.log("interrupted: finishing cleanly")
        finally:
            with held_interrupts() as pressed:  # another Ctrl-C lets the learner finish
                self.learner.end_scenario()
            self.result.interrupted |= bool(pressed)
            self.result.wall_seconds = time.perf_counter() - started
        return self.result

    def _time_left(self) -> str:
        """With ``duration``: ", about H:MM:SS left" at the simulated-to-wall rate so far."""
        simulated = self.result.sim_seconds
        if self.cfg.duration is None or simulated <= 0:
            return ""
        rate = simulated / max(time.perf_counter() - self._started, 1e-9)
        return f", about {clock(max(self.cfg.duration - simulated, 0.0) / rate)} left"

    def _out_of_time(self) -> bool:
        return self.cfg.duration is not None and self.result.sim_seconds >= self.cfg.duration

    def _scenario(self, index: int, spec: Spec, seed: int) -> None:
        name = spec.task
        self.learner.begin_scenario(name)
        self.gate.restart()
        self._weight = 1.0
        score = self.result.online.setdefault(name, ScenarioScore())
        params = spec.resolve(seed, self.options)
        budget = self.cfg.seconds_per_scenario
        if self.cfg.duration is not None:
            budget = min(budget, self.cfg.duration - self.result.sim_seconds)
        ticks = ticks_of(budget)
        self.segment_start = self.tick
        self.block = self.cfg.block_length(ticks)
        segment = {
            "index": index,
            "scenario": name,
            "spec": str(spec),
            "seed": seed,
            "start_tick": self.tick,
            "block_ticks": self.block,
            "params": params,
        }
        self.sink.log_event(self.tick, self.tick * FRAME_SECONDS, f"scenario {index + 1}: {spec}")
        self.log(
            f"[{index + 1}] {spec} (seed {seed}): {budget:.0f} s, memory "
            f"{self.learner.memory_per_past() or '-'}{self._time_left()}"
        )
        try:
            self._drive(name, spec, params, seed, ticks, score)
        finally:
            done = self.tick - self.segment_start
            score.seconds += done * FRAME_SECONDS
            segment |= {
                "end_tick": self.tick,
                "ticks": done,
                "memory": self.learner.memory_per_past(),
                "weighted_ckld": self.learner.weighted_ckld_per_past(),
                "weighted_ckld_interval": self.learner.weighted_ckld_interval_per_past(),
                "divergence_fallback": self.learner.plan.fallback,
                "divergence_cases": self.learner.traffic.seen,
                "allocation_tick": self.learner.plan_tick,
            }
            self.result.segments.append(segment)

    def _drive(
        self, name: str, spec: Spec, params: dict, seed: int, ticks: int, score: ScenarioScore
    ) -> None:
        """Run ``ticks`` ticks of ``spec`` (``scenario_frames``: a fresh history for each run
        or recording, simulator faults survived and counted)."""
        history = History(self.cfg.window)
        pending: deque[tuple[int, Pending]] = deque()
        ego_id: int | None = None
        frames = scenario_frames(
            spec, params, seed, self.options, self.cfg, self._count_faults, self.log
        )
        with contextlib.closing(frames):
            for done, (chunk, rows, fresh) in enumerate(frames):
                if done == 0:
                    sim_time = self.tick * FRAME_SECONDS
                    self.sink.log_map(self.tick, sim_time, name, list(chunk.map_lines))
                if fresh:
                    history, ego_id = History(self.cfg.window), None
                    pending.clear()
                last = done + 1 >= ticks
                ego_id = self._tick(name, chunk, rows, history, pending, ego_id, score, last)
                if last:
                    return

    def _count_faults(self, n: int) -> None:
        self.result.simulator_restarts += n

    def _tick(
        self,
        name: str,
        chunk: Tracks,
        rows: np.ndarray,
        history: History,
        pending: deque,
        ego_id: int | None,
        score: ScenarioScore,
        last: bool,
    ) -> int | None:
        cfg, tick = self.cfg, self.tick
        sim_time = tick * FRAME_SECONDS
        seen = perceive(chunk, rows, history, tick, ego_id, cfg, self.learner.online.max_agents)
        self.learner.add_traffic(seen.traffic)
        ids, order = seen.ids, seen.order
        prediction_frame = None
        if len(order):
            obs = seen.observed[order].astype(np.float32)
            predicted = self.learner.predict(obs)
            mean = predicted.mean[0].cpu().numpy()
            cv = constant_velocity(torch.from_numpy(obs[None]), cfg.fut_frames)[0].numpy()
            weight = self._gate_event(score)
            pending.append((tick, Pending(ids[order], seen.slots[order], mean, cv, weight)))
            score.predictions += 1
            score.cv_predictions += weight < 0.5
            prediction_frame = PredictionsFrame(
                ids[order],
                mean,
                predicted.sigma[0].cpu().numpy(),
                predicted.rho[0].cpu().numpy(),
                cv,
            )
        agents = AgentsFrame(
            ids,
            seen.xy,
            chunk.heading[rows],
            chunk.length[rows],
            chunk.width[rows],
            np.arange(len(ids)) == seen.ego,
        )
        self.sink.log_tick(tick, sim_time, agents, seen.observed, prediction_frame)
        self._resolve(pending, history, score)
        if cfg.train_agents == "all":
            self._learn_traffic(seen.traffic, score)
        if tick % cfg.train_every == 0:
            for _ in range(cfg.updates_per_tick):
                if self.learner.train_step() is None:
                    break
                score.train_steps += 1
        if (tick % cfg.eval_every == 0 and tick) or last:
            self._evaluate(name)
        if tick % cfg.scalars_every == 0:
            self._scalars(name, score)
        if score.agents and (tick % (10 * cfg.scalars_every) == 0 or last):
            self._online_point(name, score)
        if self.learner.plan is not self._plan:
            self._plan = self.learner.plan
            self._plan_event()
        self.tick += 1
        self.result.sim_seconds = self.tick * FRAME_SECONDS
        return int(ids[seen.ego])

    def _resolve(self, pending: deque, history: History, score: ScenarioScore) -> None:
        """Score the prediction whose future has just become known, and CV on the same agents
        and future; learn from it (or hold it out)."""
        cfg, tick = self.cfg, self.tick
        for made, item, complete, window in due_futures(pending, history, tick, cfg):
            future = window[complete, cfg.obs_frames :]
            model, cv, w = item.mean[complete], item.cv[complete], item.model_weight
            paths = np.stack([model, cv, w * model + (1 - w) * cv])
            errors = np.linalg.norm(paths - future, axis=-1)
            ade, fde = errors.mean(axis=2).sum(axis=1), errors[:, :, -1].sum(axis=1)
            score.ade_sum += float(ade[0])
            score.fde_sum += float(fde[0])
            score.cv_ade_sum += float(ade[1])
            score.cv_fde_sum += float(fde[1])
            score.gated_ade_sum += float(ade[2])
            score.gated_fde_sum += float(fde[2])
            score.agents += int(complete.sum())
            self.gate.add(float(ade[0]), float(ade[1]), int(complete.sum()))
            self.sink.log_ground_truth(made, made * FRAME_SECONDS, item.track_ids[complete], future)
            if complete.sum() >= cfg.min_agents:
                holdout = self._held_out()
                if holdout is None or not (holdout or cfg.train_agents == "perceived"):
                    continue
                positions = window[complete].astype(np.float32)
                self.learner.add_window(positions, np.ones(len(positions), dtype=bool), holdout)
                score.holdout += int(holdout)
                score.windows += int(not holdout)

    def _gate_event(self, score: ScenarioScore) -> float:
        """The model's share of this tick's delivered paths (``CvGate``; 1 with ``cv_gate``
        off), with an event where CV's share passes a half or falls back below it."""
        if not self.cfg.cv_gate:
            return 1.0
        gate = self.gate
        weight = gate.model_weight
        led = weight >= 0.5
        if score.predictions and led != (self._weight >= 0.5):
            recent = f"share {weight:.2f}; recent ADE {gate.model:.2f} m, CV's {gate.cv:.2f} m"
            text, level = (
                (f"prediction: mostly the model again ({recent})", "INFO")
                if led
                else (f"prediction: mostly constant velocity ({recent})", "WARN")
            )
            self.sink.log_event(self.tick, self.tick * FRAME_SECONDS, text, level)
        self._weight = weight
        return weight

    def _held_out(self) -> bool | None:
        """Whether the window that ends at this tick lies in a held-out block (True), a
        training block (False) or touches both (None: used for neither)."""
        first = self.tick - self.cfg.window + 1 - self.segment_start
        kinds = {
            (offset // self.block) % self.cfg.holdout_every == 1
            for offset in (first, self.tick - self.segment_start)
        }
        return kinds.pop() if len(kinds) == 1 else None

    def _learn_traffic(self, traffic: np.ndarray, score: ScenarioScore) -> None:
        """``train_agents="all"``: the windows of the traffic that end now, as training scenes
        (``traffic_scenes``), where this tick's window lies in a training block."""
        if self._held_out() is not False:
            return
        cfg, online = self.cfg, self.learner.online
        scenes = traffic_scenes(
            traffic, cfg.obs_frames, cfg.perception_radius, online.max_agents, cfg.min_agents
        )
        for scene in scenes:
            positions = scene.astype(np.float32)
            self.learner.add_window(positions, np.ones(len(positions), dtype=bool), False)
        score.windows += len(scenes)

    def _evaluate(self, name: str) -> None:
        """A point of the forgetting curve: held-out ADE (m) of the model and of CV on every
        scenario seen so far."""
        scores = self.learner.evaluate_holdout()
        point: HoldoutPoint = {
            "tick": self.tick,
            "sim_time": round(self.tick * FRAME_SECONDS, 1),
            "current": name,
            "ade": scores["ade"],
            "cv_ade": scores["cv_ade"],
        }
        self.result.forgetting_curve.append(point)
        self.result.rss_mb.append(self._process.memory_info().rss / 2**20)
        self.sink.log_scalars(
            self.tick,
            self.tick * FRAME_SECONDS,
            {
                f"holdout_{key}/{scenario}": value
                for key in ("ade", "cv_ade")
                for scenario, value in scores[key].items()
            },
        )

    def _plan_event(self) -> None:
        """An event for a new memory allocation: memory per past scenario and the weighted
        CKLD behind it, or why it was split equally (a warning)."""
        memory = self.learner.memory_per_past()
        if not memory:
            return
        plan = self.learner.plan
        weighted = {} if plan.fallback else self.learner.weighted_ckld_per_past()
        intervals = self.learner.weighted_ckld_interval_per_past()
        parts = [
            f"{past} {m}"
            + (
                f" (weighted CKLD {weighted[past]:.1f} nats, "
                f"{intervals[past][0]:.1f}-{intervals[past][1]:.1f})"
                if past in weighted
                else ""
            )
            for past, m in memory.items()
        ]
        text = "memory " + ", ".join(parts)
        if self.learner.plan_tick is not None:
            text += f", measured on the traffic until tick {self.learner.plan_tick}"
        if plan.fallback:
            text += f": split equally, {plan.reason}"
        level = "WARN" if plan.fallback else "INFO"
        self.sink.log_event(self.tick, self.tick * FRAME_SECONDS, text, level)

    def _scalars(self, name: str, score: ScenarioScore) -> None:
        values: dict[str, float] = {"projections": float(self.learner.counters.projections)}
        if score.agents:
            values[f"online_ade/{name}"] = score.ade_sum / score.agents
            values[f"online_fde/{name}"] = score.fde_sum / score.agents
            values[f"online_cv_ade/{name}"] = score.cv_ade_sum / score.agents
            values[f"online_cv_fde/{name}"] = score.cv_fde_sum / score.agents
            values[f"online_gated_ade/{name}"] = score.gated_ade_sum / score.agents
        if self.cfg.cv_gate:
            values["cv_gate"] = 1.0 - self._weight
        if math.isfinite(self.learner.last_loss):
            values["loss"] = self.learner.last_loss
        for past, m in self.learner.memory_per_past().items():
            values[f"memory/{past}"] = float(m)
        for past, w in self.learner.weighted_ckld_per_past().items():
            values[f"weighted_ckld/{past}"] = float(w)
        self.sink.log_scalars(self.tick, self.tick * FRAME_SECONDS, values)

    def _online_point(self, name: str, score: ScenarioScore) -> None:
        """A point of the online curve: the scenario's online ADE (m) so far, and CV's."""
        self.result.online_curve.append(
            {
                "tick": self.tick,
                "sim_time": round(self.tick * FRAME_SECONDS, 1),
                "scenario": name,
                "ade": score.mean(score.ade_sum),
                "cv_ade": score.mean(score.cv_ade_sum),
                "gated_ade": score.mean(score.gated_ade_sum),
            }
        )


def loop_metrics(loop: OnlineLoop, config: OnlineRunConfig) -> OnlineMetrics:
    """metrics.json of an online run (``simloop.metrics.OnlineMetrics``)."""
    result = loop.result
    learner = loop.learner
    wall = max(result.wall_seconds, 1e-9)
    return {
        "online": {name: s.as_dict() for name, s in result.online.items()},
        "segments": result.segments,
        "forgetting_curve": result.forgetting_curve,
        "online_curve": result.online_curve,
        "realtime_factor": round(result.sim_seconds / wall, 3),
        "sim_seconds": round(result.sim_seconds, 1),
        "seconds": round(result.wall_seconds, 2),
        "rerun_seconds": round(loop.sink.seconds, 3),
        "rerun_share": round(loop.sink.seconds / wall, 4),
        "faults": {
            "simulator_restarts": result.simulator_restarts,
            "sink_failures": loop.sink.failures,
        },
        "train_steps": learner.train_steps,
        "skipped_steps": learner.skipped_steps,
        "projections": learner.counters.projections,
        "qp_failures": learner.counters.qp_failures,
        "divergence_timing": {
            "in_worker": isinstance(learner.planner, WorkerPlanner),
            "waits": learner.plan_waits,
            "wait_seconds": round(learner.plan_wait_seconds, 2),
            "worker_faults": getattr(learner.planner, "faults", 0),
        },
        "interrupted": result.interrupted,
        "rss_mb": [round(v, 1) for v in result.rss_mb],
        "config": config,
    }


def divergence_planner(train: TrainConfig) -> DivergencePlanner | None:
    """A worker process for the MDN fits of a strategy that measures the divergence, so that
    the loop goes on meanwhile; None (fits in the loop's process) for the other strategies and
    where the fits keep the job's threads (a sweep's jobs, which take the cores already)."""
    if not make_strategy(train.strategy).uses_divergence or not fits_take_every_core():
        return None
    return WorkerPlanner(planner_seed(train))


def save_learner(out: Path, loop: OnlineLoop) -> None:
    """Checkpoint the learner atomically to ``out/checkpoint.pt``."""
    buffer = io.BytesIO()
    torch.save(loop.learner.state_dict(), buffer)
    write_atomic(out / CHECKPOINT, buffer.getvalue())


def run_online(
    variants: Iterator[tuple[Spec, int]],
    loop_cfg: LoopConfig,
    train_cfg: TrainConfig,
    online_cfg: OnlineConfig,
    viz_cfg: VizConfig,
    options: dict[str, str] | None = None,
    log: Log | None = None,
    label: str = "",
    warn: Log | None = None,
    predictor: Predictor | None = None,
) -> tuple[OnlineMetrics, RerunSink]:
    """Run the loop and, whatever happens (Ctrl-C included), write checkpoint, recording,
    ``metrics.json`` and ``report.md`` into ``viz_cfg.out_dir``; returns the metrics and sink.
    ``predictor``: an object to predict with instead of ``train_cfg.predictor``'s."""
    if predictor is None:  # made first: a predictor that cannot be made writes nothing
        frames = (loop_cfg.obs_frames, loop_cfg.fut_frames)
        predictor = online_predictor(train_cfg, *frames)
    out = Path(viz_cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sink = RerunSink(viz_cfg, warn=warn)
    planner = divergence_planner(train_cfg)
    loop = OnlineLoop(
        variants, loop_cfg, train_cfg, online_cfg, sink, options, log, predictor, planner
    )
    try:
        loop.run()
    finally:
        with held_interrupts() as pressed:  # a second Ctrl-C still gets the results written
            loop.learner.planner.close()
            sink.close()
            save_learner(out, loop)
            config: OnlineRunConfig = {
                "loop": asdict(loop_cfg),
                "train": asdict(train_cfg),
                "online": asdict(online_cfg),
                "stream": label,
            }
            metrics = loop_metrics(loop, config)
            write_json(out / report.METRICS_FILE, metrics)
            report.write_online_report(metrics, out)
    if pressed:
        raise KeyboardInterrupt
    return metrics, sink
