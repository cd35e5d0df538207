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
user's ``package.module:Class``, made as ``Class(setup)`` from a ``PredictorSetup``. If the
predictor has a ``state_dict()`` (torch's convention), checkpoints hold it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch

from dgsm import seeds
from dgsm.data import Scenes
from dgsm.errors import DgsmError
from dgsm.metrics import constant_velocity
from dgsm.model import ModelConfig, Prediction, SocialSTGCNN
from dgsm.plugins import named_class
from dgsm.seeds import derived_seed
from dgsm.strategies import StepContext, Strategy
from dgsm.trainer import TrainConfig, guarded_step, load_model_weights, make_optimizer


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

    @torch.no_grad()
    def predict(self, scenes: Scenes) -> Prediction:
        """The mean path and marginal Gaussian of every agent (no samples drawn)."""
        return self.model.predict(scenes, k=0)

    def update(self, batch: Scenes, constraints: Constraints) -> float:
        """The strategy's gradient and one optimiser step; NaN when the step was skipped (a
        non-finite loss or gradient)."""
        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        loss = constraints.backward(self.model, batch)
        if not guarded_step(self.cfg, self.model, self.optimizer, loss, constraints.step):
            return float("nan")
        return float(loss.detach())

    def state_dict(self) -> dict:
        """The model's weights (on the CPU) and variant, as checkpoints hold them."""
        return {
            "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "variant": self.model.config.variant,
        }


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
