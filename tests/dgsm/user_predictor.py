"""Users' predictors for the tests, named on the command line as
``tests.dgsm.user_predictor:Class``."""

from typing import ClassVar

import torch

from dgsm.data import Scenes
from dgsm.gem import flat_gradient, past_gradients
from dgsm.metrics import constant_velocity
from dgsm.model import Prediction
from dgsm.predictor import Constraints, PredictorSetup


class DriftNet(torch.nn.Module):
    """Constant velocity plus a learnt drift per second, the same for every agent."""

    def __init__(self, fut_frames: int) -> None:
        super().__init__()
        self.fut_frames = fut_frames
        self.drift = torch.nn.Parameter(torch.zeros(2))

    def forward(self, scenes: Scenes) -> torch.Tensor:
        steps = torch.arange(1, self.fut_frames + 1, dtype=torch.float32) * 0.1
        return constant_velocity(scenes.obs, self.fut_frames) + steps[:, None] * self.drift

    def loss(self, scenes: Scenes) -> torch.Tensor:
        """Mean squared error (m^2) of the present agents' paths."""
        error = ((self(scenes) - scenes.fut) ** 2).sum(dim=-1).mean(dim=-1)
        return error[scenes.mask].mean()


class DriftPredictor:
    """A user's torch predictor: the strategy forms its gradient (``constraints.backward``);
    records, class-wide, every step's batch gradient, the gradient the strategy made of it and
    the memories' gradients at that point."""

    steps: ClassVar[list[tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]]] = []

    def __init__(self, setup: PredictorSetup) -> None:
        torch.manual_seed(setup.seed)
        self.net = DriftNet(setup.fut_frames)
        self.optimizer = torch.optim.SGD(self.net.parameters(), lr=setup.train.learning_rate)

    def predict(self, scenes: Scenes) -> Prediction:
        with torch.no_grad():
            return Prediction.of_paths(self.net(scenes), scenes)

    def update(self, batch: Scenes, constraints: Constraints) -> float:
        params = list(self.net.parameters())
        closures = [lambda m=m: self.net.loss(m) for m in [batch, *constraints.memories]]
        raw, *memory = past_gradients(self.net, closures, params)
        self.optimizer.zero_grad()
        loss = constraints.backward(self.net, batch)
        DriftPredictor.steps.append((raw, flat_gradient(params).clone(), memory))
        self.optimizer.step()
        return float(loss.detach())

    def state_dict(self) -> dict:
        return {"drift": self.net.drift.detach().clone()}

    def load_state_dict(self, state: dict) -> None:
        self.net.drift.data = state["drift"].clone()


class PredictOnly:
    """Predicts, but has no update: not a predictor."""

    def __init__(self, setup: PredictorSetup) -> None:
        self.fut_frames = setup.fut_frames

    def predict(self, scenes: Scenes) -> Prediction:
        return Prediction.of_paths(constant_velocity(scenes.obs, self.fut_frames), scenes)
