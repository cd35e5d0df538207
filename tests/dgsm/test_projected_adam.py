"""Adam under GEM and A-GEM: the step actually taken keeps the constraints, and plain Adam's
would not."""

import numpy as np
import torch

from dgsm.data import Scenes
from dgsm.gem import (
    GemConfig,
    ProjectedAdam,
    ProjectionCounters,
    project_gradient,
    trainable_parameters,
)
from dgsm.model import ModelConfig, SocialSTGCNN
from dgsm.predictor import optimizer_step
from dgsm.strategies import StepContext, make_strategy
from dgsm.trainer import TrainConfig


def _scenes(n: int, seed: int, turn: float) -> Scenes:
    """Three-agent scenes that drive straight, then turn by ``turn`` rad/s in the future."""
    rng = np.random.default_rng(seed)
    heading = rng.uniform(-np.pi, np.pi, (n, 3, 1))
    speed = rng.uniform(5, 12, (n, 3, 1))
    t = np.arange(60)[None, None] * 0.1
    angle = heading + turn * np.clip(t - 1.9, 0, None)
    step = speed[..., None] * 0.1 * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    start = rng.uniform(-30, 30, (n, 3, 1, 2))
    positions = start + np.cumsum(step, axis=2) + rng.normal(0, 0.02, (n, 3, 60, 2))
    return Scenes.from_positions(positions.astype(np.float32), np.ones((n, 3), bool))


def _setup(strategy: str):
    model = SocialSTGCNN(ModelConfig(variant="cv-residual"), seed=0)
    optimizer = ProjectedAdam(model.parameters(), lr=1e-3)
    cfg = TrainConfig(strategy=strategy, optimizer="adam", clip_norm=None)
    for step in range(4):  # moments that no longer follow the current gradient
        optimizer.zero_grad()
        model.loss(_scenes(16, 10 + step, turn=0.4)).backward()
        optimizer.step()
    memories = [_scenes(24, 1, turn=-0.6), _scenes(24, 2, turn=-0.3)]
    ctx = StepContext(memories, GemConfig(), ProjectionCounters(), torch.Generator(), 16)
    return model, optimizer, cfg, ctx, memories


def _adam_after_opposing_moments(seed: int):
    """A parameter whose Adam moments point against past gradient g_0, and a current gradient
    that conflicts with G as well: what a stream switch looks like to the optimiser."""
    torch.manual_seed(seed)
    G = torch.randn(3, 50, dtype=torch.float64)
    weight = torch.nn.Parameter(torch.zeros(50, dtype=torch.float64))
    optimizer = ProjectedAdam([weight], lr=0.1)
    for _ in range(5):
        weight.grad = -G[0] + 0.1 * torch.randn(50, dtype=torch.float64)
        optimizer.step()
    g = torch.randn(50, dtype=torch.float64) - G[1]
    assert (G @ g < 0).any()
    weight.grad = project_gradient(g, G, margin=0.0, eps=1e-10)
    return weight, optimizer, G


def _descent_dots(reproject: bool, seed: int) -> torch.Tensor:
    weight, optimizer, G = _adam_after_opposing_moments(seed)
    before = weight.detach().clone()
    optimizer.step((lambda u: project_gradient(u, G, margin=0.0, eps=1e-10)) if reproject else None)
    descent = before - weight.detach()
    return (G @ descent) / (torch.linalg.vector_norm(G, dim=1) * torch.linalg.vector_norm(descent))


def test_adam_step_keeps_every_constraint_when_its_direction_is_reprojected():
    for seed in range(5):
        assert (_descent_dots(True, seed) >= -1e-6).all()


def test_adam_step_from_a_projected_gradient_alone_breaks_a_constraint():
    """Why ProjectedAdam exists: Adam's moments turn a projected gradient against a past one."""
    for seed in range(5):
        assert (_descent_dots(False, seed) < -0.05).any()


def test_gsm_leaves_its_projection_for_the_optimiser_step():
    model, optimizer, cfg, ctx, _ = _setup("gsm")
    optimizer.zero_grad()
    make_strategy("gsm").backward(model, _scenes(16, 3, turn=0.8), ctx)
    assert ctx.constrain is not None
    optimizer_step(cfg, model, optimizer, ctx)
    assert ctx.constrain is None


def test_agem_step_under_adam_does_not_oppose_the_mean_past_gradient():
    model, optimizer, cfg, ctx, _ = _setup("agem")
    params = trainable_parameters(model)
    before = torch.cat([p.detach().flatten().clone() for p in params])
    optimizer.zero_grad()
    make_strategy("agem").backward(model, _scenes(16, 3, turn=0.8), ctx)
    constrain = ctx.constrain
    assert constrain is not None
    optimizer_step(cfg, model, optimizer, ctx)
    assert ctx.constrain is None
    descent = before - torch.cat([p.detach().flatten() for p in params])
    moved = torch.linalg.vector_norm(constrain(descent) - descent)
    assert float(moved / torch.linalg.vector_norm(descent)) < 1e-5
