"""A predictor of your own, driven through the online loop and learning under GSM's projection.

Run: python docs/examples/my_predictor.py
"""

import torch

import simloop
from dgsm.gem import ProjectedAdam
from dgsm.metrics import constant_velocity


class Correction(torch.nn.Module):
    """Constant velocity plus a learnt offset per future step, the same for every agent."""

    def __init__(self, fut_frames: int) -> None:
        super().__init__()
        self.fut_frames = fut_frames
        self.offset = torch.nn.Parameter(torch.zeros(fut_frames, 2))

    def forward(self, scenes):
        return constant_velocity(scenes.obs, self.fut_frames) + self.offset.cumsum(dim=0)

    def loss(self, scenes):
        """ADE (m) of the present agents: what the strategy takes gradients of."""
        error = torch.linalg.vector_norm(self(scenes) - scenes.fut, dim=-1).mean(dim=-1)
        return error[scenes.mask].mean()


class CorrectedVelocity:
    """The two calls simloop makes: predict a batch of scenes, update on a batch of windows."""

    def __init__(self, setup: simloop.PredictorSetup) -> None:
        self.net = Correction(setup.fut_frames)
        self.optimizer = ProjectedAdam(self.net.parameters(), lr=0.01)

    def predict(self, scenes) -> simloop.Prediction:
        with torch.no_grad():
            return simloop.Prediction.of_paths(self.net(scenes), scenes)

    def update(self, batch, constraints: simloop.Constraints) -> float:
        self.optimizer.zero_grad()
        loss = constraints.backward(self.net, batch)  # GSM: projected against past memory
        self.optimizer.step(constraints.take_constrain())  # and Adam's own step too
        return float(loss.detach())


results = simloop.run(
    "highway:merge,highway:roundabout",
    predictor=CorrectedVelocity,
    strategy="gsm",
    seconds_per_scenario=30,
    warmup_windows=16,
)
print("predictor", results["config"]["train"]["predictor"], "projections", results["projections"])
for name, score in results["online"].items():
    print(
        f"  {name}: online ADE {score['ade']:.2f} m, constant velocity {score['cv_ade']:.2f} m, "
        f"{score['train_steps']} steps"
    )
