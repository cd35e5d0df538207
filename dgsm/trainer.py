"""The continual-learning runner: scenario after scenario, read top to bottom.

For each scenario c of the stream:
  1. store its training samples and divergence cases in the scenario repository (M / c each);
  2. D-GSM only: fit its MDN and measure the weighted CKLD to every past scenario;
  3. allocate memory to the past scenarios (strategy-specific);
  4. train E epochs (SGD) under the strategy, keeping the best validation checkpoint;
  5. test on every scenario seen so far (ADE/FDE, minADE/minFDE over K seeded samples);
  6. checkpoint everything atomically, so ``resume`` continues a killed run exactly.
"""

from __future__ import annotations

import copy
import io
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any, TypedDict, TypeVar

import numpy as np
import torch

from dgsm import divergence as div
from dgsm import seeds
from dgsm.data import Scenes
from dgsm.errors import DgsmError
from dgsm.gem import OPTIMIZERS, GemConfig, ProjectionCounters
from dgsm.memory import plan_memory
from dgsm.metrics import EvalConfig, backward_transfer, evaluate, forgetting
from dgsm.model import MODEL_VARIANTS
from dgsm.precision import resolve_precision
from dgsm.predictor import (
    Constraints,
    Predictor,
    PredictorSetup,
    check_predictor_name,
    has_state,
    make_predictor,
    validation_loss,
)
from dgsm.repository import ScenarioRepository
from dgsm.seeds import derived_seed
from dgsm.strategies import StepContext, Strategy, make_strategy

CHECKPOINT = "checkpoint.pt"


@dataclass(frozen=True)
class TrainConfig:
    """Every tunable of a continual run; defaults are the paper's where it gives one."""

    strategy: str = "dgsm"
    predictor: str = "social-stgcnn"
    """The predictor (``dgsm.predictor.PREDICTORS``: ``social-stgcnn``, ``cv``) or a user's
    ``package.module:Class``."""
    model: str = "paper"
    """Base model variant of the social-stgcnn predictor (``dgsm.model.MODEL_VARIANTS``): the
    paper's Social-STGCNN, or ``cv-residual``, a residual over constant velocity."""
    epochs: int = 250
    batch_size: int = 128
    learning_rate: float = 0.001
    optimizer: str = "sgd"
    clip_norm: float | None = None
    memory: int = 30_000
    memory_cl: int = 3_500
    memory_per_task: int | None = None
    k_samples: int = 20
    seed: int = 0
    device: str = "cpu"
    compile: bool = False
    """Compile the model's forward pass with ``torch.compile``: inductor fuses the elementwise
    work between the convolutions, 1.4x per step on the bench's batches (``bench train``'s
    ``*_compiled``), but every new batch shape (agent count, the last batch, evaluation)
    compiles again: ``simloop train`` of two scenarios, 1,000 samples, 3 epochs trained 117 s
    with it against 5 s without. For long runs only."""
    precision: str = "auto"
    """``fp32``, ``bf16`` (matrix products on the matrix units, fp32 weights and loss:
    ``dgsm.precision``) or ``auto``: bf16 where the device has them natively (AMX or
    AVX512-BF16, a GPU), fp32 elsewhere. Resolved when the config is made, so the config
    (and metrics.json) holds the precision in force."""
    max_bad_steps: int = 25
    min_train_samples: int = 2
    eval_batch: int = 512
    solver: str = GemConfig.solver
    margin: float = GemConfig.margin
    eps: float = GemConfig.eps
    divergence: div.DivergenceConfig = field(default_factory=div.DivergenceConfig)
    """The divergence measure (D-GSM); its window lengths are set from the data
    (``DivergenceConfig.for_windows``)."""
    init_from: str | None = None
    """A checkpoint.pt of ``simloop train`` or ``simloop run`` whose model weights the run
    starts from (None: a fresh seeded model)."""

    def __post_init__(self) -> None:
        make_strategy(self.strategy)
        check_predictor_name(self.predictor)
        if not isinstance(self.divergence, div.DivergenceConfig):
            given = type(self.divergence).__name__
            raise DgsmError(f"TrainConfig.divergence: want a DivergenceConfig, got {given}")
        if self.model not in MODEL_VARIANTS:
            raise DgsmError(f"option model {self.model!r} not one of {', '.join(MODEL_VARIANTS)}")
        for name in ("epochs", "batch_size", "memory", "memory_cl", "k_samples", "eval_batch"):
            if getattr(self, name) < 1:
                raise DgsmError(f"option {name.replace('_', '-')} must be at least 1")
        if not self.learning_rate > 0:
            raise DgsmError("option learning-rate must be positive")
        if self.clip_norm is not None and not self.clip_norm > 0:
            raise DgsmError("option clip-norm must be positive")
        if self.optimizer not in OPTIMIZERS:
            raise DgsmError(
                f"option optimizer {self.optimizer!r} not one of {', '.join(OPTIMIZERS)}"
            )
        try:
            torch.device(self.device)
        except RuntimeError:
            raise DgsmError(
                f"option device {self.device!r}: not a torch device (cpu, cuda or cuda:N)"
            ) from None
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise DgsmError(f"option device {self.device!r}: no CUDA device is available here")
        GemConfig(self.margin, self.eps, self.solver)
        object.__setattr__(self, "precision", resolve_precision(self.precision, self.device))


@dataclass
class ScenarioData:
    """One scenario of the stream as the learner sees it: splits and divergence cases."""

    name: str
    train: Scenes
    val: Scenes
    test: Scenes


@dataclass
class RunState:
    """Everything a checkpoint holds; ``done`` scenarios are finished."""

    done: int = 0
    model: dict | None = None
    repository: dict | None = None
    results: dict = field(default_factory=dict)
    """The ``RunResults`` so far (an empty dict before the run begins)."""


Log = Callable[[str], None]
EpochProgress = Callable[[int, int, float], None]

Matrix = list[list[float | None]]
"""A c x c matrix over the stream: row i after training on scenario i, column j tested on
scenario j; null above the diagonal and where not measured."""

PER_SCENARIO = "one entry per scenario of the stream"
"""The ``Annotated`` mark of a results list with one entry per scenario, in stream order."""

_Entry = TypeVar("_Entry")
PerScenario = Annotated[list[_Entry], PER_SCENARIO]


class RunResults(TypedDict):
    """A run's results while it trains, as its checkpoint holds them: ``_empty_results`` lays
    them out, each scenario fills its row and entries. Errors in metres (m), CKLD in nats,
    times in seconds (s), memory in samples; c = number of scenarios in the stream."""

    strategy: str
    """The strategy's name (``dgsm.strategies``)."""
    scenarios: list[str]
    """The stream in training order (a recurring scenario repeats)."""
    ade: Matrix
    """Test ADE of the mean prediction, m."""
    fde: Matrix
    """Test FDE of the mean prediction, m."""
    min_ade: Matrix
    """Test minADE over K samples, m."""
    min_fde: Matrix
    """Test minFDE over K samples, m."""
    cv_ade: PerScenario[float | None]
    """Constant velocity's test ADE on each scenario, m (null until it is learned)."""
    cv_fde: PerScenario[float | None]
    """Constant velocity's test FDE on each scenario, m."""
    ckld: Matrix
    """CKLD(p_i || p_j) measured when scenario i arrived, nats (D-GSM; null elsewhere)."""
    weighted_ckld: PerScenario[list[float]]
    """Weighted CKLD to each past scenario, nats (mean over the divergence repeats); empty where
    not measured."""
    weighted_ckld_interval: PerScenario[list[list[float]]]
    """[low, high] of each weighted CKLD over the repeats (``DivergenceConfig.interval``), nats."""
    mdn_heldout_nll: PerScenario[float | None]
    """Held-out NLL of the scenario's MDNs when it was measured (mean over repeats), nats."""
    allocation: PerScenario[list[int]]
    """Memory samples given to each past scenario (in ``past_names`` order)."""
    divergence_fallback: PerScenario[bool]
    """True where the CKLD was unreliable and memory was split equally."""
    memory_samples_used: PerScenario[int]
    """Memory samples trained on beside the scenario's own, samples."""
    train_seconds: PerScenario[float]
    """Wall-clock training time, s."""
    seconds_per_epoch: PerScenario[float]
    """Wall-clock training time per epoch, s."""
    epochs_run: PerScenario[int]
    """Epochs trained."""
    best_epoch: PerScenario[int]
    """Epoch (from 1) of the best validation checkpoint kept; 0 if none was better."""
    projections: int
    """Gradient projections over the run (GEM-style strategies), count."""
    qp_failures: int
    """Projections whose quadratic programme failed, count."""
    skipped_steps: int
    """Training steps skipped for a non-finite loss or gradient, count."""
    config: dict[str, Any]
    """``asdict(TrainConfig)``, plus what an experiment adds (``simloop.learn``)."""


class _ExperimentKeys(TypedDict, total=False):
    memory_per_task: int
    """Experiment II only (``simloop.learn.experiment_memory``, not in ``metrics.json``):
    memory samples per past scenario, 0 for vanilla."""


class OfflineMetrics(RunResults, _ExperimentKeys):
    """An offline run's metrics (``metrics.json`` of ``simloop train``): its ``RunResults``
    and the figures ``finish_results`` adds, over the last finished scenario. Metres (m)."""

    avg_ade: float
    """Mean ADE over the scenarios seen, tested after the last one, m."""
    avg_fde: float
    """Mean FDE, likewise, m."""
    avg_min_ade: float
    """Mean minADE, likewise, m."""
    avg_min_fde: float
    """Mean minFDE, likewise, m."""
    forgetting: list[float]
    """Per earlier scenario: ``dgsm.metrics.forgetting`` of its ADE column, m (+ = forgotten)."""
    bwt: float
    """Mean over earlier scenarios of ``dgsm.metrics.backward_transfer`` (ADE right after
    learning it - ADE after the last scenario), m: negative means the error grew; 0.0 for a
    single scenario."""


def _empty_results(names: Sequence[str], cfg: TrainConfig) -> RunResults:
    n = len(names)
    square = [[None] * n for _ in range(n)]
    return {
        "strategy": cfg.strategy,
        "scenarios": list(names),
        **{key: copy.deepcopy(square) for key in ("ade", "fde", "min_ade", "min_fde")},
        "cv_ade": [None] * n,
        "cv_fde": [None] * n,
        "ckld": copy.deepcopy(square),
        "weighted_ckld": [[] for _ in range(n)],
        "weighted_ckld_interval": [[] for _ in range(n)],
        "mdn_heldout_nll": [None] * n,
        "allocation": [[] for _ in range(n)],
        "divergence_fallback": [False] * n,
        "memory_samples_used": [0] * n,
        "train_seconds": [0.0] * n,
        "seconds_per_epoch": [0.0] * n,
        "epochs_run": [0] * n,
        "best_epoch": [0] * n,
        "projections": 0,
        "qp_failures": 0,
        "skipped_steps": 0,
        "config": asdict(cfg),
    }


def _scene_arrays(scenes: Scenes, width: int) -> dict[str, np.ndarray]:
    """Numpy arrays of ``scenes`` padded to ``width`` agents (for the repository)."""
    extra = width - scenes.obs.shape[1]
    obs = torch.nn.functional.pad(scenes.obs, (0, 0, 0, 0, 0, extra)).cpu().numpy()
    fut = torch.nn.functional.pad(scenes.fut, (0, 0, 0, 0, 0, extra)).cpu().numpy()
    mask = torch.nn.functional.pad(scenes.mask, (0, extra)).cpu().numpy()
    return {"obs": obs, "fut": fut, "mask": mask}


def _scenes_of(arrays: dict[str, np.ndarray], device: str) -> Scenes:
    """Scenes from repository arrays."""
    return Scenes.from_arrays(arrays["obs"], arrays["fut"], arrays["mask"], device).trimmed()


def _state_bytes(state: RunState) -> bytes:
    buffer = io.BytesIO()
    torch.save(asdict(state), buffer)
    return buffer.getvalue()


def save_checkpoint(out: Path, state: RunState) -> None:
    """Write the run's checkpoint atomically (never half-written)."""
    path = out / CHECKPOINT
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(_state_bytes(state))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def load_checkpoint(out: Path, names: Sequence[str], cfg: TrainConfig) -> RunState:
    """The checkpoint of an earlier run in ``out``; DgsmError if missing, corrupt or different."""
    path = out / CHECKPOINT
    if not path.exists():
        raise DgsmError(f"--resume: no checkpoint at {path}")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=False)
        state = RunState(**raw)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
        raise DgsmError(f"--resume: checkpoint {path} is corrupt ({type(exc).__name__})") from None
    if state.results.get("scenarios") != list(names):
        raise DgsmError(f"--resume: checkpoint {path} is of another stream")
    if state.results.get("config") != asdict(cfg):
        raise DgsmError(f"--resume: checkpoint {path} was made with other options")
    if state.done and (state.model is None or state.repository is None):
        raise DgsmError(f"--resume: checkpoint {path} lacks its model or memory")
    return state


def _check_scenarios(scenarios: Sequence[ScenarioData], cfg: TrainConfig) -> None:
    """A clear error before any training for empty or too-small scenarios."""
    if not scenarios:
        raise DgsmError("the stream holds no scenario")
    for data in scenarios:
        for split in ("train", "val", "test"):
            n = len(getattr(data, split))
            need = cfg.min_train_samples if split == "train" else 1
            if n < need:
                raise DgsmError(f"scenario {data.name}: {n} {split} samples, need at least {need}")


class ContinualRunner:
    """Runs one strategy over a stream of scenarios; see the module docstring for the loop."""

    def __init__(
        self,
        scenarios: Sequence[ScenarioData],
        cfg: TrainConfig,
        log: Log | None = None,
        epoch_progress: Callable[[str], EpochProgress | None] | None = None,
    ) -> None:
        _check_scenarios(scenarios, cfg)
        self.scenarios = list(scenarios)
        self.cfg = cfg
        first = scenarios[0].train
        self.setup = PredictorSetup(first.obs_frames, first.fut_frames, cfg.seed, cfg.device, cfg)
        self.strategy: Strategy = make_strategy(cfg.strategy)
        self.div_cfg = cfg.divergence.for_windows(first.obs_frames, first.fut_frames)
        self.log = log or (lambda message: None)
        self.epoch_progress = epoch_progress
        self.names = list(dict.fromkeys(s.name for s in scenarios))
        self.estimates = div.EstimateCache(derived_seed(cfg.seed, seeds.ESTIMATES))
        self.width = max(
            max(getattr(s, split).obs.shape[1] for split in ("train", "val", "test"))
            for s in scenarios
        )

    def run(self, out: Path, resume: bool = False) -> OfflineMetrics:
        """Train over the whole stream, checkpointing after every scenario; returns the metrics."""
        out.mkdir(parents=True, exist_ok=True)
        order = [s.name for s in self.scenarios]
        state = (
            load_checkpoint(out, order, self.cfg)
            if resume
            else RunState(results=_empty_results(order, self.cfg))
        )
        predictor = make_predictor(self.cfg.predictor, self.setup)
        repository = ScenarioRepository(
            self.cfg.memory, derived_seed(self.cfg.seed, seeds.REPOSITORY)
        )
        if state.done:
            if not has_state(predictor):
                raise DgsmError(
                    f"--resume: predictor {self.cfg.predictor} has no state_dict and "
                    f"load_state_dict, so its run cannot be resumed"
                )
            predictor.load_state_dict(state.model)
            repository = ScenarioRepository.from_state_dict(state.repository)
            self.log(f"resuming after scenario {state.done} of {len(self.scenarios)}")
        self.log(f"{self.cfg.predictor} in {self.cfg.precision} on {self.cfg.device}")
        for c in range(state.done, len(self.scenarios)):
            self._scenario(c, predictor, repository, state)
            state.done = c + 1
            state.model = predictor.state_dict() if has_state(predictor) else {}
            state.repository = repository.state_dict()
            save_checkpoint(out, state)
        return finish_results(state.results)

    def _scenario(
        self, c: int, predictor: Predictor, repository: ScenarioRepository, state: RunState
    ) -> None:
        data = self.scenarios[c]
        results = state.results
        cfg = self.cfg
        arrays = _scene_arrays(data.train, self.width)
        positions = np.concatenate([arrays["obs"], arrays["fut"]], axis=2)
        cases = div.build_cases(
            positions, arrays["mask"], self.div_cfg, derived_seed(cfg.seed, seeds.CASES, c)
        ).as_arrays()
        repository.add(data.name, arrays, cases)
        slot = repository.index(data.name)
        plan = plan_memory(
            self.strategy,
            repository,
            data.name,
            div.DivergenceCases(**repository.cases(slot)),
            cfg,
            self.div_cfg,
            derived_seed(cfg.seed, seeds.MEMORY_PLAN, c),
            self.log,
            self.estimates,
        )
        past, allocation = plan.past, plan.allocation
        if plan.to_past:
            for r, to_past, from_past in zip(past, plan.to_past, plan.from_past, strict=True):
                results["ckld"][c][self._position(r, c)] = to_past
                results["ckld"][self._position(r, c)][c] = from_past
        results["weighted_ckld"][c] = plan.weighted_ckld
        results["weighted_ckld_interval"][c] = plan.weighted_interval
        results["mdn_heldout_nll"][c] = plan.heldout_nll
        results["divergence_fallback"][c] = plan.fallback
        results["allocation"][c] = allocation
        memories = [
            _scenes_of(repository.memory(r, m), cfg.device)
            for r, m in zip(past, allocation, strict=True)
            if m > 0
        ]
        results["memory_samples_used"][c] = int(sum(allocation))
        past_train = (
            [self.scenarios[j].train.to(cfg.device) for j in range(c)]
            if self.strategy.trains_on_past
            else []
        )
        train_set = self.strategy.training_set(data.train.to(cfg.device), past_train)
        self.log(
            f"[{c + 1}/{len(self.scenarios)}] {data.name}: {len(train_set)} training samples, "
            f"memory {allocation or '-'}"
        )
        started = time.perf_counter()
        epochs_run, best_epoch = self._train(c, predictor, train_set, data.val, memories, results)
        seconds = time.perf_counter() - started
        results["train_seconds"][c] = round(seconds, 3)
        results["seconds_per_epoch"][c] = round(seconds / max(epochs_run, 1), 4)
        results["epochs_run"][c] = epochs_run
        results["best_epoch"][c] = best_epoch
        for j in range(c + 1):
            scores = evaluate(
                predictor,
                self.scenarios[j].test,
                EvalConfig(
                    n_samples=cfg.k_samples,
                    seed=derived_seed(cfg.seed, seeds.EVALUATION, j),
                    batch_size=cfg.eval_batch,
                ),
            )
            for key in ("ade", "fde", "min_ade", "min_fde"):
                results[key][c][j] = round(float(scores[key]), 5)
            if j == c:
                results["cv_ade"][c] = round(float(scores["cv_ade"]), 5)
                results["cv_fde"][c] = round(float(scores["cv_fde"]), 5)
        self.log(
            f"    test ADE {results['ade'][c][c]:.3f} m, FDE {results['fde'][c][c]:.3f} m "
            f"(constant velocity {results['cv_ade'][c]:.3f} / {results['cv_fde'][c]:.3f})"
        )

    def _position(self, slot: int, c: int) -> int:
        """Column of the matrices for repository slot ``slot``: its latest position <= c."""
        name = self.names[slot]
        return max(j for j in range(c + 1) if self.scenarios[j].name == name)

    def _train(
        self,
        c: int,
        predictor: Predictor,
        train_set: Scenes,
        val: Scenes,
        memories: list[Scenes],
        results: RunResults,
    ) -> tuple[int, int]:
        """E epochs under the strategy; the state of the best validation loss is kept (when the
        predictor has a state)."""
        cfg = self.cfg
        generator = torch.Generator().manual_seed(derived_seed(cfg.seed, seeds.TRAIN_DRAWS, c))
        counters = ProjectionCounters()
        ctx = StepContext(
            memories,
            GemConfig(cfg.margin, cfg.eps, cfg.solver),
            counters,
            generator,
            cfg.batch_size,
        )
        val = val.to(cfg.device)
        best_loss, best_state, best_epoch = math.inf, None, 0
        bad_run = 0
        bar = self.epoch_progress(self.scenarios[c].name) if self.epoch_progress else None
        keeps_state = has_state(predictor)
        for epoch in range(cfg.epochs):
            batches = train_set.minibatches(
                cfg.batch_size, derived_seed(cfg.seed, seeds.MINIBATCHES, c, epoch)
            )
            for batch in batches:
                loss = predictor.update(batch, Constraints(self.strategy, ctx))
                if loss is not None and not math.isfinite(loss):
                    results["skipped_steps"] += 1
                    bad_run += 1
                    if bad_run >= cfg.max_bad_steps:
                        raise DgsmError(
                            f"scenario {self.scenarios[c].name}: {bad_run} training steps in a "
                            f"row with a non-finite loss; lower the learning rate"
                        )
                    continue
                bad_run = 0
            val_loss = validation_loss(predictor, val, cfg.eval_batch)
            if val_loss < best_loss:
                best_loss, best_epoch = val_loss, epoch + 1
                best_state = predictor.state_dict() if keeps_state else None
            if bar:
                bar(epoch + 1, cfg.epochs, val_loss)
        if best_state is not None:
            predictor.load_state_dict(best_state)
        results["projections"] += counters.projections
        results["qp_failures"] += counters.qp_failures
        return cfg.epochs, best_epoch


def finish_results(results: RunResults) -> OfflineMetrics:
    """Add the averages over the last row, forgetting and BWT to a run's results.

    ``forgetting[j]``: scenario j's ADE after the last scenario minus its lowest ADE in any
    earlier row, in metres (positive means forgotten). ``bwt``: the mean over earlier scenarios
    of (ADE right after learning it - ADE after the last scenario), metres, the sign of
    Lopez-Paz and Ranzato's BWT (``dgsm.metrics.backward_transfer``): negative means the error
    grew (forgetting), positive means later learning helped. Results without a finished
    scenario (which ``ContinualRunner.run`` never returns) come back unchanged.
    """
    done = [i for i, row in enumerate(results["ade"]) if row[i] is not None]
    if not done:
        return results
    last = done[-1]
    final = results.copy()
    for key in ("ade", "fde", "min_ade", "min_fde"):
        row = [v for v in results[key][last] if v is not None]
        final[f"avg_{key}"] = round(float(np.mean(row)), 5)
    columns = [[results["ade"][i][j] for i in range(j, last + 1)] for j in range(last)]
    final["forgetting"] = [round(forgetting(errors), 5) for errors in columns]
    transfer = [backward_transfer(errors[0], errors[-1]) for errors in columns]
    final["bwt"] = round(float(np.mean(transfer)), 5) if transfer else 0.0
    return final
