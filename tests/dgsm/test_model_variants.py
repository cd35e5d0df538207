"""The cv-residual variant: constant velocity at the start, speed kept, heads apart, batched."""

import numpy as np
import pytest
import torch

from dgsm.data import Scenes
from dgsm.metrics import constant_velocity
from dgsm.model import ModelConfig, SocialSTGCNN, model_inputs, scene_nll
from tests.dgsm.test_model import assert_samples_follow_the_reported_gaussian

CV_RESIDUAL = ModelConfig(variant="cv-residual")


def _scenes(agent_counts: list[int], width: int, seed: int = 0, speed=(-1.5, 1.5)) -> Scenes:
    """Scenes of vehicles on noisy straight paths near the origin, agents padded to ``width``."""
    rng = np.random.default_rng(seed)
    n = len(agent_counts)
    velocity = rng.uniform(*speed, (n, width, 1, 2))
    start = rng.uniform(-5, 5, (n, width, 1, 2)) - velocity * 20
    positions = start + velocity * np.arange(60)[:, None] + rng.normal(0, 0.05, (n, width, 60, 2))
    mask = np.arange(width)[None] < np.array(agent_counts)[:, None]
    return Scenes.from_positions(positions.astype(np.float32), mask)


def _randomised(model: SocialSTGCNN, seed: int) -> SocialSTGCNN:
    """The model with random output layers, as after some training."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for layer in (model.head.mean, model.head.spread):
            layer.weight.copy_(0.05 * torch.randn(layer.weight.shape, generator=generator))
            layer.bias.add_(0.1 * torch.randn(layer.bias.shape, generator=generator))
        model.head.spread.bias.view(-1, 3)[:, 0] += 0.8  # wider along the heading than across
    return model


def test_untrained_model_predicts_constant_velocity():
    scenes = _scenes([2, 5, 3, 1], width=5, seed=3)
    prediction = SocialSTGCNN(CV_RESIDUAL, seed=0).predict(scenes, k=0)
    expected = constant_velocity(scenes.obs, scenes.fut_frames) * scenes.mask[:, :, None, None]
    torch.testing.assert_close(prediction.mean, expected, rtol=0, atol=1e-5)


def test_paper_variant_does_not_start_at_constant_velocity():
    scenes = _scenes([3], width=3, seed=3)
    prediction = SocialSTGCNN(seed=0).predict(scenes, k=0)
    expected = constant_velocity(scenes.obs, scenes.fut_frames)
    assert (prediction.mean - expected).abs().max() > 1.0


def _platoons(speeds, n_scenes: int, seed: int) -> tuple[Scenes, np.ndarray]:
    """Scenes of 3 vehicles each at one constant speed (m/s) from ``speeds``, random headings."""
    rng = np.random.default_rng(seed)
    speed = rng.choice(np.asarray(speeds, dtype=float), n_scenes)
    heading = rng.uniform(-np.pi, np.pi, n_scenes)
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)[:, None, None]
    gaps = np.array([0.0, -12.0, -24.0])[None, :, None, None]
    start = rng.uniform(-30, 30, (n_scenes, 1, 1, 2)) + gaps * direction
    t = np.arange(60)[None, None, :, None] * 0.1
    positions = start + (speed[:, None, None, None] * t) * direction
    positions = positions + rng.normal(0, 0.01, positions.shape)
    mask = np.ones((n_scenes, 3), dtype=bool)
    return Scenes.from_positions(positions.astype(np.float32), mask), speed


def test_trained_briefly_on_mixed_speeds_the_predicted_speed_stays_within_ten_percent():
    train, _ = _platoons([3.0, 10.0, 25.0], 96, seed=1)
    model = SocialSTGCNN(CV_RESIDUAL, seed=0)
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    for epoch in range(3):
        for batch in train.minibatches(16, epoch):
            optimiser.zero_grad()
            model.loss(batch).backward()
            optimiser.step()
    test, speed = _platoons([3.0, 10.0, 25.0], 60, seed=2)
    mean = model.predict(test, k=0).mean
    travelled = torch.linalg.vector_norm(mean[:, :, -1] - test.obs[:, :, -1], dim=-1)
    predicted = (travelled / (test.fut_frames * 0.1)).mean(dim=1).numpy()
    for true in (3.0, 10.0, 25.0):
        group = predicted[speed == true]
        assert abs(group.mean() - true) <= 0.1 * true, (true, group.mean())


def test_mean_and_spread_come_from_separate_output_layers():
    scenes = _scenes([3, 2], width=3, seed=4)
    model = _randomised(SocialSTGCNN(CV_RESIDUAL, seed=0), seed=1)
    before = model.predict(scenes, k=0)
    with torch.no_grad():
        model.head.spread.weight.mul_(3.0)
        model.head.spread.bias.add_(0.5)
    after = model.predict(scenes, k=0)
    torch.testing.assert_close(after.mean, before.mean)
    assert not torch.allclose(after.sigma, before.sigma)
    with torch.no_grad():
        model.head.mean.bias.add_(0.2)
    moved = model.predict(scenes, k=0)
    torch.testing.assert_close(moved.sigma, after.sigma)
    assert not torch.allclose(moved.mean, after.mean)


@pytest.mark.parametrize("step", [0, 20])
def test_samples_follow_the_world_axis_gaussian_it_reports(step):
    scenes = _scenes([1], width=1, seed=6, speed=(1.0, 2.0))
    model = _randomised(SocialSTGCNN(CV_RESIDUAL, seed=2), seed=3)
    prediction = model.predict(scenes, k=20000, seed=0)
    assert abs(float(prediction.rho[0, 0, step])) > 0.05
    assert_samples_follow_the_reported_gaussian(prediction, scenes, step)


def test_loss_is_the_nll_of_each_world_axis_position_plus_its_distance():
    """The loss, evaluated in each agent's heading frame, equals the NLL of the reported
    world-axis Gaussian of every future position plus distance_weight times the mean's error."""
    scenes = _scenes([2, 3], width=3, seed=8)
    model = _randomised(SocialSTGCNN(CV_RESIDUAL, seed=1), seed=2).eval()
    prediction = model.predict(scenes, k=0)
    last = scenes.obs[:, :, -1:]
    world = torch.cat(
        [
            prediction.mean - last,
            prediction.sigma.clamp_min(1e-12).log(),
            torch.atanh(prediction.rho.clamp(-0.999999, 0.999999))[..., None],
        ],
        dim=-1,
    )
    cfg = model.config
    expected = scene_nll(
        world, scenes.fut - last, scenes.mask, cfg.probability_floor, cfg.distance_weight
    )
    torch.testing.assert_close(model.scene_losses(scenes), expected, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("training", [True, False])
def test_batch_equals_scenes_one_by_one(training):
    scenes = _scenes([2, 4, 1, 3], width=4, seed=5)
    model = _randomised(SocialSTGCNN(CV_RESIDUAL, seed=3), seed=4).train(training)
    batched = model(*model_inputs(scenes), scenes.mask, scenes.obs[:, :, -1])
    batched_loss = model.scene_losses(scenes)
    for s in range(len(scenes)):
        scene = scenes[s].trimmed()
        n = int(scene.n_agents[0])
        single = model(*model_inputs(scene), None, scene.obs[:, :, -1])
        torch.testing.assert_close(batched[s, :n], single[0], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(batched_loss[s], model.scene_losses(scene)[0])


def test_an_agent_sees_its_nearest_neighbours_but_not_far_ones():
    scenes = _scenes([3], width=3, seed=9)
    model = _randomised(SocialSTGCNN(ModelConfig(variant="cv-residual", neighbours=1), seed=0), 1)
    base = model.predict(scenes, k=0).mean[0, 0]

    def moved(agent: int) -> torch.Tensor:
        obs = scenes.obs.clone()
        obs[0, agent] += 0.5
        return model.predict(Scenes(obs, scenes.fut, scenes.mask), k=0).mean[0, 0]

    gaps = torch.linalg.vector_norm(scenes.obs[0, 1:, -1] - scenes.obs[0, 0, -1], dim=-1)
    near, far = (1, 2) if gaps[0] < gaps[1] else (2, 1)
    assert (moved(near) - base).abs().max() > 1e-4
    torch.testing.assert_close(moved(far), base, rtol=0, atol=1e-5)


def test_config_names_the_variants():
    with pytest.raises(ValueError, match="variant='cv' must be one of paper, cv-residual"):
        ModelConfig(variant="cv")
