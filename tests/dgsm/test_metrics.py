"""ADE/FDE, minADE/minFDE and the constant-velocity baseline on hand-checkable cases."""

import numpy as np
import pytest
import torch

from dgsm.data import Scenes
from dgsm.metrics import (
    EvalConfig,
    ade_fde,
    agent_errors,
    backward_transfer,
    constant_velocity,
    evaluate,
    forgetting,
    min_ade_fde,
)
from dgsm.model import SocialSTGCNN


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny tensors gain nothing from threads; one avoids oversubscribing the shared cores."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _paths(n_scenes: int = 2, n_agents: int = 3, steps: int = 40) -> torch.Tensor:
    generator = torch.Generator().manual_seed(0)
    return torch.randn(n_scenes, n_agents, steps, 2, generator=generator).cumsum(dim=2)


def test_perfect_prediction_scores_zero():
    truth = _paths()
    mask = torch.ones(2, 3, dtype=torch.bool)
    assert ade_fde(truth, truth, mask) == (0.0, 0.0)
    assert min_ade_fde(truth[None].expand(5, -1, -1, -1, -1), truth, mask) == (0.0, 0.0)


def test_constant_offset_of_one_metre_gives_one():
    truth = _paths()
    offset = truth + torch.tensor([0.6, 0.8])
    ade, fde = ade_fde(offset, truth, torch.ones(2, 3, dtype=torch.bool))
    assert ade == pytest.approx(1.0) and fde == pytest.approx(1.0)


def test_error_growing_along_the_path():
    truth = torch.zeros(1, 1, 4, 2)
    pred = truth.clone()
    pred[..., 0] = torch.tensor([1.0, 2.0, 3.0, 6.0])
    ade, fde = ade_fde(pred, truth, torch.ones(1, 1, dtype=torch.bool))
    assert ade == pytest.approx(3.0) and fde == pytest.approx(6.0)


def test_padded_agents_are_ignored_and_agents_pooled_across_scenes():
    truth = torch.zeros(2, 2, 3, 2)
    pred = truth.clone()
    pred[0, 0, :, 0] = 1.0  # scene 0, agent 0: error 1
    pred[0, 1, :, 0] = 100.0  # padded
    pred[1, :, :, 0] = 4.0  # scene 1: two agents with error 4
    mask = torch.tensor([[True, False], [True, True]])
    ade, fde = ade_fde(pred, truth, mask)
    assert ade == pytest.approx(3.0) and fde == pytest.approx(3.0)  # (1 + 4 + 4) / 3


def test_min_over_samples_is_taken_per_agent_for_ade_and_fde_apart():
    truth = torch.zeros(1, 1, 2, 2)
    samples = torch.zeros(2, 1, 1, 2, 2)
    samples[0, 0, 0, :, 0] = torch.tensor([0.0, 4.0])  # ADE 2, FDE 4
    samples[1, 0, 0, :, 0] = torch.tensor([5.0, 1.0])  # ADE 3, FDE 1
    min_ade, min_fde = min_ade_fde(samples, truth, torch.ones(1, 1, dtype=torch.bool))
    assert min_ade == pytest.approx(2.0) and min_fde == pytest.approx(1.0)


def test_agent_errors_keep_the_sample_axis():
    ade, fde = agent_errors(torch.ones(4, 2, 3, 5, 2), torch.zeros(2, 3, 5, 2))
    assert ade.shape == fde.shape == (4, 2, 3)
    torch.testing.assert_close(ade, torch.full((4, 2, 3), 2**0.5))


def test_constant_velocity_is_exact_on_straight_constant_speed_motion():
    t = torch.arange(60, dtype=torch.float32)
    velocity = torch.tensor([[1.5, -0.5], [0.0, 2.0]])
    positions = torch.tensor([[10.0, 20.0], [-5.0, 3.0]])[:, None] + t[:, None] * velocity[:, None]
    obs, fut = positions[None, :, :20], positions[None, :, 20:]
    pred = constant_velocity(obs, 40)
    torch.testing.assert_close(pred, fut)
    ade, fde = ade_fde(pred, fut, torch.ones(1, 2, dtype=torch.bool))
    assert ade < 1e-5 and fde < 1e-5


def test_bwt_has_gem_sign_and_forgetting_stays_positive_when_the_error_grew():
    # ADE 1.0 m right after learning the scenario, 1.5 m at the end: the error grew by 0.5 m
    assert backward_transfer(1.0, 1.5) == pytest.approx(-0.5)  # GEM: negative = forgetting
    assert forgetting([1.0, 1.5]) == pytest.approx(0.5)  # positive = forgotten
    # a better 0.8 m in between: forgetting counts from the lowest (1.5 - 0.8), BWT does not
    assert forgetting([1.0, 0.8, 1.5]) == pytest.approx(0.7)
    assert backward_transfer(1.0, 1.5) == pytest.approx(-0.5)
    # later learning that helped: 1.5 m after learning, 1.0 m at the end
    assert backward_transfer(1.5, 1.0) == pytest.approx(0.5)
    assert forgetting([1.5, 1.0]) == pytest.approx(-0.5)
    assert backward_transfer(None, 1.0) is None and backward_transfer(1.0, None) is None
    assert forgetting([1.0]) is None


def _scenes() -> Scenes:
    rng = np.random.default_rng(3)
    positions = np.cumsum(rng.normal(0.5, 0.2, (7, 3, 60, 2)), axis=2).astype(np.float32)
    mask = np.arange(3)[None] < np.array([3, 1, 2, 3, 2, 1, 3])[:, None]
    return Scenes.from_positions(positions, mask)


@pytest.mark.determinism
def test_evaluate_reports_metres_reproducibly_and_in_any_batch_size():
    scenes = _scenes()
    model = SocialSTGCNN(seed=0)
    figures = evaluate(model, scenes, EvalConfig(batch_size=3, seed=1))
    assert figures == evaluate(model, scenes, EvalConfig(batch_size=3, seed=1))
    assert figures["n_agents"] == int(scenes.mask.sum())
    assert figures["min_ade"] <= figures["ade"] and figures["min_fde"] <= figures["fde"]
    other_seed = evaluate(model, scenes, EvalConfig(batch_size=3, seed=2))
    assert other_seed["min_ade"] != figures["min_ade"]
    one_batch = evaluate(model, scenes, EvalConfig(batch_size=100, seed=1))
    for name in ("ade", "fde", "cv_ade", "cv_fde"):
        assert one_batch[name] == pytest.approx(figures[name], rel=1e-6)
    prediction = model.predict(scenes, k=1)
    assert figures["ade"] == pytest.approx(ade_fde(prediction.mean, scenes.fut, scenes.mask)[0])


def test_evaluate_focal_only_scores_agent_zero():
    scenes = _scenes()
    figures = evaluate(SocialSTGCNN(seed=0), scenes, EvalConfig(focal_only=True))
    assert figures["n_agents"] == len(scenes)
    cv = constant_velocity(scenes.obs, scenes.fut_frames)
    assert figures["cv_ade"] == pytest.approx(
        ade_fde(cv, scenes.fut, scenes.focal_mask())[0], rel=1e-6
    )


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_evaluate_on_cuda_matches_cpu_for_the_mean_path():
    scenes = _scenes()
    cpu = evaluate(SocialSTGCNN(seed=0), scenes)
    cuda = evaluate(SocialSTGCNN(seed=0), scenes, device="cuda")
    assert cuda["ade"] == pytest.approx(cpu["ade"], rel=1e-4)
