"""Predictors: what the online learner asks of a trajectory model, and the two shipped ones.

A predictor is any object with two methods (``Predictor``):

- ``predict(scenes) -> Prediction``: the future of every agent of a batch of scenes
  (``Scenes``: ``obs`` [S, A, To, 2] absolute metres, ``mask`` [S, A]; ``fut`` holds zeros
  of the horizon's length). Build the result from mean paths with ``Prediction.of_paths``
  when the model has no spread of its own.
- ``update(batch, constraints) -> float | None``: learn from a batch of finished windows
  under the strategy's constraints; the batch loss, ``None`` when it took no step (a model
  that does not learn), or a non-finite number when the step was skipped (nothing moved).

``constraints`` (``Constraints``) carries the past scenarios' memory for this step and the
strategy's gradient rule: a torch model whose ``loss(scenes)`` is a differentiable scalar gets
the strategy's gradient (GSM's and D-GSM's projection included) from
``constraints.backward(model, batch)``, then steps its optimiser (``ProjectedAdam`` keeps the
projection for Adam's step: ``optimizer.step(constraints.take_constrain())``).

``make_predictor`` builds one from a name: ``social-stgcnn`` (the paper's model, the variant
``TrainConfig.model`` names), ``cv`` (constant velocity, the baseline: it never learns) or a
user's ``package.module:Class``, made as ``Class(setup)`` from a ``PredictorSetup``.

The online loop and the offline runner call nothing else. A predictor may offer more, and the
shipped Social-STGCNN does; each has a fallback:

- ``state_dict()`` and ``load_state_dict(state)`` (torch's convention): checkpoints hold the
  state, ``train --resume`` restores it, and the offline runner keeps the epoch of the best
  validation loss (without them: no state saved, no resume, the last epoch kept);
- ``validation_loss(scenes) -> float``: the offline runner's criterion for the best epoch
  (the paper's: the mean negative log-likelihood; without it: the ADE of ``predict``'s mean);
- ``sample(scenes, k, generator) -> Prediction`` with ``k`` sampled paths: minADE / minFDE
  over K samples offline (without it: over ``predict``'s own samples).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import torch

from dgsm import seeds
from dgsm.data import Scenes
from dgsm.errors import DgsmError
from dgsm.gem import OPTIMIZERS, ProjectedAdam
from dgsm.metrics import agent_errors, constant_velocity
from dgsm.model import ModelConfig, Prediction, SocialSTGCNN
from dgsm.plugins import named_class
from dgsm.precision import DTYPES, autocast, resolve_precision
from dgsm.seeds import derived_seed
from dgsm.strategies import StepContext, Strategy

if TYPE_CHECKING:
    from dgsm.trainer import TrainConfig


@dataclass
class Constraints:
    """What one ``update`` must respect: the strategy and this step's context (a seeded
    minibatch of each past scenario's allocated memory, the GEM settings, the counters)."""

    strategy: Strategy
    step: StepContext

    @property
    def memories(self) -> list[Scenes]:
        """This step's memory of each past scenario (empty for strategies without memory)."""
        return self.step.memories

    def backward(self, model: torch.nn.Module, batch: Scenes) -> torch.Tensor:
        """Fill ``model``'s ``.grad`` with the strategy's gradient for ``batch`` (projected so
        no past scenario's memory loss rises, for GSM and D-GSM); the batch loss. ``model``
        needs ``loss(Scenes) -> Tensor`` and its parameters' gradients zeroed."""
        return self.strategy.backward(model, batch, self.step)

    def take_constrain(self):
        """The projection ``backward`` left for the optimiser's own step (``ProjectedAdam``),
        or None; taken once."""
        constrain, self.step.constrain = self.step.constrain, None
        return constrain


@runtime_checkable
class Predictor(Protocol):
    """The two calls the online learner makes of a trajectory predictor (module docstring)."""

    def predict(self, scenes: Scenes) -> Prediction:
        """The future of every agent of ``scenes``."""
        ...

    def update(self, batch: Scenes, constraints: Constraints) -> float | None:
        """One learning step on ``batch``; the loss, or None when no step was taken."""
        ...


@dataclass(frozen=True)
class PredictorSetup:
    """What a predictor is made from: window lengths (frames of 0.1 s), the run's seed, the
    torch device and the learner's settings (learning rate, optimiser, model variant, ...)."""

    obs_frames: int
    fut_frames: int
    seed: int
    device: str
    train: TrainConfig


class StgcnnPredictor:
    """The paper's Social-STGCNN (or its ``cv-residual`` variant) with the run's optimiser:
    ``update`` takes the strategy's gradient and one guarded optimiser step."""

    def __init__(self, setup: PredictorSetup) -> None:
        cfg = setup.train
        self.cfg = cfg
        self.model = SocialSTGCNN(
            ModelConfig(
                obs_frames=setup.obs_frames, fut_frames=setup.fut_frames, variant=cfg.model
            ),
            seed=derived_seed(setup.seed, seeds.MODEL_INIT),
            device=setup.device,
        )
        if cfg.init_from:
            load_model_weights(cfg.init_from, self.model)
        self.optimizer = make_optimizer(cfg, self.model)
        self.dtype = DTYPES[resolve_precision(cfg.precision, setup.device)]
        if cfg.compile:
            self.model.compile()

    def _autocast(self):
        return autocast(self.dtype, self.model.device)

    @torch.no_grad()
    def predict(self, scenes: Scenes) -> Prediction:
        """The mean path and marginal Gaussian of every agent (no samples drawn)."""
        with self._autocast():
            return self.model.predict(scenes, k=0)

    @torch.no_grad()
    def sample(self, scenes: Scenes, k: int, generator: torch.Generator) -> Prediction:
        """The prediction with ``k`` paths drawn from ``generator``."""
        with self._autocast():
            return self.model.predict(scenes, k, generator=generator)

    @torch.no_grad()
    def validation_loss(self, scenes: Scenes, batch_size: int = 512) -> float:
        """Mean per-scene negative log-likelihood in eval mode (running statistics); inf when
        it is not finite."""
        was_training = self.model.training
        self.model.eval()
        try:
            with self._autocast():
                total = sum(
                    float(self.model.scene_losses(batch).sum())
                    for batch in scenes.minibatches(batch_size, 0, shuffle=False)
                )
        finally:
            self.model.train(was_training)
        return total / len(scenes) if math.isfinite(total) else math.inf

    @property
    def device(self) -> torch.device:
        """The model's device."""
        return self.model.device

    def update(self, batch: Scenes, constraints: Constraints) -> float:
        """The strategy's gradient and one optimiser step; NaN when the step was skipped (a
        non-finite loss or gradient)."""
        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        with self._autocast():  # the memories' forward passes too: the gradients stay fp32
            loss = constraints.backward(self.model, batch)
        if not guarded_step(self.cfg, self.model, self.optimizer, loss, constraints.step):
            return float("nan")
        return float(loss.detach())

    def state_dict(self) -> dict:
        """The model's weights, copied to the CPU."""
        return {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()}

    def load_state_dict(self, state: dict) -> None:
        """Load weights ``state_dict`` gave."""
        self.model.load_state_dict(state)


class ConstantVelocityPredictor:
    """Constant velocity: every agent keeps its last observed per-step displacement. It never
    learns (``update`` takes no step), so a run with it is the baseline run."""

    def __init__(self, setup: PredictorSetup) -> None:
        self.fut_frames = setup.fut_frames

    def predict(self, scenes: Scenes) -> Prediction:
        """Constant-velocity paths, with no spread."""
        return Prediction.of_paths(constant_velocity(scenes.obs, self.fut_frames), scenes)

    def update(self, batch: Scenes, constraints: Constraints) -> None:
        """Nothing to learn."""
        return None


PREDICTORS: dict[str, type] = {
    "social-stgcnn": StgcnnPredictor,
    "cv": ConstantVelocityPredictor,
}
"""The shipped predictors by name; ``make_predictor`` also takes ``package.module:Class``."""


def validation_loss(predictor: Predictor, scenes: Scenes, batch_size: int) -> float:
    """The predictor's own ``validation_loss`` of ``scenes``, else the ADE (m) of its mean paths
    over the present agents; inf when it is not finite."""
    own = getattr(predictor, "validation_loss", None)
    if callable(own):
        return float(own(scenes, batch_size))
    total, agents = 0.0, 0
    for batch in scenes.minibatches(batch_size, 0, shuffle=False):
        ade, _ = agent_errors(predictor.predict(batch).mean.to(batch.device), batch.fut)
        total += float(ade[batch.mask].sum())
        agents += int(batch.mask.sum())
    return total / agents if math.isfinite(total) else math.inf


def has_state(predictor: Predictor) -> bool:
    """Whether the predictor can save and load its state (``state_dict``, ``load_state_dict``)."""
    return all(callable(getattr(predictor, m, None)) for m in ("state_dict", "load_state_dict"))


def check_predictor_name(name: str) -> None:
    """DgsmError unless ``name`` is a shipped predictor or has the form package.module:Class
    (nothing is imported: a user's class loads when the learner is made)."""
    module_name, colon, class_name = name.partition(":")
    if name in PREDICTORS or (colon and module_name and class_name):
        return
    raise DgsmError(
        f"unknown predictor {name!r}; valid predictors: {', '.join(PREDICTORS)}, or "
        f"package.module:Class"
    )


def predictor_class(name: str) -> type:
    """The class ``name`` names (``PREDICTORS``, or ``package.module:Class`` imported now);
    DgsmError saying what is wrong otherwise."""
    check_predictor_name(name)
    return PREDICTORS[name] if name in PREDICTORS else named_class(name, "predictor")


def make_predictor(name: str, setup: PredictorSetup) -> Predictor:
    """The predictor ``name`` names, made from ``setup``; DgsmError saying what is wrong."""
    found = predictor_class(name)
    if found is not StgcnnPredictor and setup.train.init_from:
        raise DgsmError(
            f"option init-from: only the social-stgcnn predictor loads weights, not {name}"
        )
    return checked_predictor(found(setup), name)


def checked_predictor(predictor: object, name: str) -> Predictor:
    """``predictor`` when it has callable ``predict`` and ``update``; DgsmError otherwise."""
    missing = [m for m in ("predict", "update") if not callable(getattr(predictor, m, None))]
    if missing:
        raise DgsmError(
            f"predictor {name}: {type(predictor).__name__} has no {' or '.join(missing)} method "
            f"(a predictor needs predict(scenes) and update(batch, constraints))"
        )
    return predictor  # type: ignore[return-value]


def optimizer_step(
    cfg: TrainConfig, model: torch.nn.Module, optimizer, ctx: StepContext | None = None
) -> None:
    """Clip the (projected) gradient's norm when configured, then step under the constraints
    the strategy left in ``ctx`` (consumed); clipping keeps the direction, so they still hold."""
    if cfg.clip_norm is not None:
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip_norm)
    constrain = None
    if ctx is not None:
        constrain, ctx.constrain = ctx.constrain, None
    if isinstance(optimizer, ProjectedAdam):
        optimizer.step(constrain)
    else:
        optimizer.step()


def guarded_step(
    cfg: TrainConfig, model: torch.nn.Module, optimizer, loss: torch.Tensor, ctx: StepContext
) -> bool:
    """``optimizer_step`` after ``strategy.backward`` gave ``loss``, unless the loss or a
    gradient is not finite: then nothing moves, the step's constraints are dropped and the
    result is False (the caller counts skipped steps)."""
    grads_ok = all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())
    if not torch.isfinite(loss) or not grads_ok:
        ctx.constrain = None
        return False
    optimizer_step(cfg, model, optimizer, ctx)
    return True


def make_optimizer(cfg: TrainConfig, model: torch.nn.Module) -> torch.optim.Optimizer:
    """The optimiser the config names, over all of the model's parameters."""
    return OPTIMIZERS[cfg.optimizer](model.parameters(), lr=cfg.learning_rate)


def load_model_weights(path: str | Path, model: SocialSTGCNN) -> None:
    """Load the model weights of a train or run checkpoint into ``model``; DgsmError naming
    the file when it is missing, unreadable, of another variant or of other shapes."""
    where = f"--init-from {path}"
    try:
        raw = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise DgsmError(f"{where}: no such file") from None
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
        raise DgsmError(f"{where}: not a checkpoint ({type(exc).__name__})") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("model"), dict):
        raise DgsmError(f"{where}: holds no model weights")
    results = raw.get("results")
    config = results.get("config") if isinstance(results, dict) else None
    if not isinstance(config, dict):
        config = {}
    variant = raw.get("variant", config.get("model", "paper"))
    if variant != model.config.variant:
        raise DgsmError(
            f"{where}: weights of the {variant} model; this run uses {model.config.variant} "
            f"(pass --model {variant})"
        )
    try:
        model.load_state_dict(raw["model"])
    except RuntimeError:
        raise DgsmError(
            f"{where}: weights do not fit the model (other observed/future frames?)"
        ) from None
