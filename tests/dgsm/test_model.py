"""Scenes and the batched Social-STGCNN: kernel, loss, batch-equals-scenes, seeds, sampling."""

import copy
import math

import numpy as np
import pytest
import torch

from dgsm.data import Scenes
from dgsm.model import (
    ModelConfig,
    PReLU,
    SceneMask,
    SceneNorm,
    SocialSTGCNN,
    bivariate_nll,
    future_displacements,
    graph_kernel,
    model_inputs,
    scene_nll,
)

FLOOR = ModelConfig().probability_floor


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny tensors gain nothing from threads; one avoids oversubscribing the shared cores."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _scenes(agent_counts: list[int], width: int, seed: int = 0) -> Scenes:
    """Scenes of vehicles on noisy straight paths, agents padded to ``width``."""
    rng = np.random.default_rng(seed)
    n = len(agent_counts)
    velocity = rng.uniform(-1.5, 1.5, (n, width, 1, 2))
    start = rng.uniform(-20, 20, (n, width, 1, 2))
    positions = start + velocity * np.arange(60)[:, None] + rng.normal(0, 0.05, (n, width, 60, 2))
    mask = np.arange(width)[None] < np.array(agent_counts)[:, None]
    return Scenes.from_positions(positions.astype(np.float32), mask)


def _one_by_one(model: SocialSTGCNN, scenes: Scenes) -> tuple[list[torch.Tensor], torch.Tensor]:
    """The reference's way: one unpadded scene per forward pass (torch's BatchNorm)."""
    params, losses = [], []
    for s in range(len(scenes)):
        scene = scenes[s].trimmed()
        out = model(*model_inputs(scene))
        params.append(out[0])
        losses.append(scene_nll(out, future_displacements(scene), scene.mask, FLOOR))
    return params, torch.cat(losses)


def _model(seed: int) -> SocialSTGCNN:
    """A model whose normalisation scales and shifts are random, as after some training.

    At the paper's initialisation (shift 0) the zero step-0 features of a two-agent scene (its
    kernel's column sums are 0) land exactly on PReLU's kink, where rounding picks the branch
    and the batched and one-by-one gradients may legitimately differ.
    """
    model = SocialSTGCNN(seed=seed)
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for norm in (m for m in model.modules() if isinstance(m, SceneNorm)):
            norm.weight.copy_(1 + 0.2 * torch.randn(norm.weight.shape, generator=generator))
            norm.bias.copy_(0.2 * torch.randn(norm.bias.shape, generator=generator))
    return model


def _batched(model: SocialSTGCNN, scenes: Scenes) -> tuple[torch.Tensor, torch.Tensor]:
    out = model(*model_inputs(scenes), scenes.mask)
    return out, scene_nll(out, future_displacements(scenes), scenes.mask, FLOOR)


def _assert_same_per_scene(batched_out, single_outs, scenes, atol=1e-5):
    for s, single in enumerate(single_outs):
        n = int(scenes.n_agents[s])
        torch.testing.assert_close(batched_out[s, :n], single, rtol=1e-5, atol=atol)


# Scenes


def test_scenes_split_windows_and_zero_padding():
    positions = np.arange(2 * 3 * 60 * 2, dtype=np.float32).reshape(2, 3, 60, 2)
    mask = np.array([[True, True, False], [True, False, False]])
    scenes = Scenes.from_positions(positions, mask, obs_frames=20)
    assert scenes.obs.shape == (2, 3, 20, 2) and scenes.fut.shape == (2, 3, 40, 2)
    assert torch.equal(scenes.fut[0, 1, 0], torch.from_numpy(positions[0, 1, 20]))
    assert not scenes.obs[0, 2].any() and not scenes.fut[1, 1:].any()
    assert scenes.n_agents.tolist() == [2, 1]
    assert scenes.trimmed().obs.shape[1] == 2


@pytest.mark.parametrize(
    ("mask", "message"),
    [
        ([[True, False, True]], "present after an absent one"),
        ([[False, False, False]], "has no agent"),
    ],
)
def test_scenes_reject_bad_masks(mask, message):
    with pytest.raises(ValueError, match=message):
        Scenes.from_positions(np.zeros((1, 3, 60, 2), np.float32), np.array(mask))


def test_scenes_reject_non_finite_present_agents_only():
    positions = np.zeros((1, 2, 60, 2), np.float32)
    positions[0, 1, 5] = np.nan
    Scenes.from_positions(positions, np.array([[True, False]]))
    with pytest.raises(ValueError, match="scene 0 agent 1 frame 5"):
        Scenes.from_positions(positions, np.array([[True, True]]))


def test_minibatches_are_seeded_and_cover_every_scene_once():
    scenes = _scenes([1, 2, 3, 4, 5, 2, 1], width=5)

    def order(seed):
        return [b.obs[:, 0, 0, 0].tolist() for b in scenes.minibatches(3, seed)]

    assert order(1) == order(1)
    assert order(1) != order(2)
    seen = sorted(x for batch in order(1) for x in batch)
    assert seen == sorted(scenes.obs[:, 0, 0, 0].tolist())
    assert [len(b) for b in scenes.minibatches(3, 0, drop_last=True)] == [3, 3]


# Graph kernel and loss


def test_graph_kernel_hand_values_and_padding():
    displacements = torch.zeros(1, 3, 2, 2)
    displacements[0, 1, 0] = torch.tensor([3.0, 4.0])  # step 0: ||d0 - d1|| = 5, a = 0.2
    displacements[0, 2] = 7.0  # padded agent: must not count
    kernel = graph_kernel(displacements, torch.tensor([[True, True, False]]))
    degree = 1.2
    expected = torch.tensor(
        [[1 - 1 / degree, -0.2 / degree, 0], [-0.2 / degree, 1 - 1 / degree, 0], [0, 0, 0]]
    )
    torch.testing.assert_close(kernel[0, :, :, 0], expected)
    # step 1: equal displacements, so a_01 = 0 and the kernel is I - I = 0
    torch.testing.assert_close(kernel[1, :, :, 0], torch.zeros(3, 3))


def test_bivariate_nll_hand_values_and_floor():
    params = torch.zeros(3, 5)
    target = torch.tensor([[0.0, 0.0], [1.0, 0.0], [100.0, 0.0]])
    nll = bivariate_nll(params, target, FLOOR)
    log_2pi = math.log(2 * math.pi)
    torch.testing.assert_close(nll, torch.tensor([log_2pi, log_2pi + 0.5, -math.log(FLOOR)]))


def test_bivariate_nll_equals_the_reference_density_formula():
    generator = torch.Generator().manual_seed(0)
    params = torch.randn(200, 5, generator=generator)
    target = torch.randn(200, 2, generator=generator)
    sx, sy = params[:, 2].exp(), params[:, 3].exp()
    rho = params[:, 4].tanh()
    nx, ny = target[:, 0] - params[:, 0], target[:, 1] - params[:, 1]
    z = (nx / sx) ** 2 + (ny / sy) ** 2 - 2 * rho * nx * ny / (sx * sy)
    density = torch.exp(-z / (2 * (1 - rho**2))) / (2 * math.pi * sx * sy * (1 - rho**2).sqrt())
    expected = -torch.log(density.clamp(min=FLOOR))
    torch.testing.assert_close(bivariate_nll(params, target, FLOOR), expected, rtol=1e-5, atol=1e-5)


def test_prelu_matches_torch_including_gradients_at_zero():
    x = torch.tensor([[-2.0, 0.0], [0.5, 3.0]], requires_grad=True)
    grad = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    ours = PReLU(init=0.25)
    ours(x).backward(grad)
    ours_grads = (x.grad.clone(), ours.weight.grad.clone())
    x.grad = None
    theirs = torch.nn.PReLU(init=0.25)
    theirs(x).backward(grad)
    torch.testing.assert_close(ours(x), theirs(x))
    torch.testing.assert_close(ours_grads, (x.grad, theirs.weight.grad))


# The batched model computes the reference's per-scene function


def test_batch_equals_scenes_one_by_one_in_train_mode_with_gradients():
    scenes = _scenes([1, 3, 5, 2, 4], width=6)
    batched = _model(seed=3)
    single = copy.deepcopy(batched)
    out, losses = _batched(batched, scenes)
    single_outs, single_losses = _one_by_one(single, scenes)
    _assert_same_per_scene(out, single_outs, scenes)
    torch.testing.assert_close(losses, single_losses, rtol=1e-5, atol=1e-5)

    losses.mean().backward()
    single_losses.mean().backward()
    for (name, p_batched), p_single in zip(
        batched.named_parameters(), single.parameters(), strict=True
    ):
        assert p_batched.grad is not None and p_batched.grad.abs().sum() > 0, name
        torch.testing.assert_close(p_batched.grad, p_single.grad, rtol=1e-4, atol=1e-5)
    for (name, b_batched), b_single in zip(batched.named_buffers(), single.buffers(), strict=True):
        torch.testing.assert_close(b_batched, b_single, rtol=1e-5, atol=1e-6, msg=name)


def test_batch_equals_scenes_one_by_one_in_eval_mode():
    scenes = _scenes([2, 5, 1, 3], width=5, seed=1)
    batched = _model(seed=4)
    _batched(batched, _scenes([5, 4, 3], width=5, seed=2))  # non-trivial running statistics
    batched.eval()
    single = copy.deepcopy(batched)
    out, losses = _batched(batched, scenes)
    single_outs, single_losses = _one_by_one(single, scenes)
    _assert_same_per_scene(out, single_outs, scenes)
    torch.testing.assert_close(losses, single_losses, rtol=1e-5, atol=1e-5)


def _reference_forward(model: SocialSTGCNN, scene: Scenes) -> torch.Tensor:
    """The reference's forward written out with its own ops: 1x1 conv, then the graph einsum,
    BatchNorm2d, (3, 1) temporal conv, residual; a real transpose into the TXP-CNN."""
    block = model.stgcns[0]
    features, kernel = model_inputs(scene)
    v = features.permute(3, 0, 1, 2)  # [N=1, C, T, V]
    a = kernel[..., 0]  # [T, V, V]

    def bn(x, norm):
        return torch.nn.functional.batch_norm(x, None, None, norm.weight, norm.bias, True)

    def conv1x1(x, linear):
        return torch.nn.functional.conv2d(x, linear.weight[:, :, None, None], linear.bias)

    residual = bn(conv1x1(v, block.residual_conv), block.residual_norm)
    x = torch.einsum("nctv,tvw->nctw", conv1x1(v, block.graph_conv), a)
    x = block.prelu_in(bn(x, block.norm_in))
    taps = block.temporal_conv.weight.view(5, 3, 5).permute(0, 2, 1)[..., None]
    x = torch.nn.functional.conv2d(x, taps, block.temporal_conv.bias, padding=(1, 0))
    x = block.prelu_out(bn(x, block.norm_out) + residual)
    x = x.permute(0, 2, 1, 3)  # [N, T, C, V]
    x = model.txp_prelus[0](model.txpcnns[0](x))
    for conv, prelu in zip(model.txpcnns[1:], model.txp_prelus[1:], strict=True):
        x = prelu(conv(x)) + x
    return model.txp_output(x).permute(0, 2, 1, 3)  # [N, 5, Tf, V]


def test_model_is_the_reference_architecture():
    scene = _scenes([4], width=4, seed=9)
    model = _model(seed=1)
    expected = _reference_forward(model, scene)
    actual = model.gaussian(scene).permute(0, 3, 2, 1)
    torch.testing.assert_close(actual, expected, rtol=1e-5, atol=1e-5)


def test_padded_agents_and_extra_padding_do_not_change_predictions():
    scenes = _scenes([2, 4, 3], width=4, seed=5)
    obs = scenes.obs.numpy().copy()
    fut = scenes.fut.numpy().copy()
    obs[~scenes.mask.numpy()] = 1e4
    junk = Scenes.from_arrays(
        np.pad(obs, ((0, 0), (0, 3), (0, 0), (0, 0)), constant_values=-7.0),
        np.pad(fut, ((0, 0), (0, 3), (0, 0), (0, 0))),
        np.pad(scenes.mask.numpy(), ((0, 0), (0, 3))),
    )
    model = SocialSTGCNN(seed=0)
    for mode in (True, False):
        model.train(mode)
        wide = model.gaussian(junk)[:, :4]
        narrow = model.gaussian(scenes)
        present = scenes.mask[:, :, None, None]
        torch.testing.assert_close(wide * present, narrow * present, rtol=1e-5, atol=1e-5)


def test_every_txp_layer_is_used():
    model = SocialSTGCNN(seed=0)
    model.loss(_scenes([3, 2], width=3)).backward()
    assert len(model.txpcnns) == 5
    for conv in (*model.txpcnns, model.txp_output):
        assert conv.weight.grad.abs().sum() > 0


def test_batch_loss_is_mean_of_scene_losses():
    scenes = _scenes([1, 4, 2], width=4)
    model = SocialSTGCNN(seed=0).eval()
    one_by_one = torch.stack([model.loss(scenes[s]) for s in range(len(scenes))])
    torch.testing.assert_close(model.loss(scenes), one_by_one.mean())


def test_sgd_steps_reduce_the_loss():
    scenes = _scenes([3] * 16, width=3, seed=7)
    model = SocialSTGCNN(seed=0)
    optimiser = torch.optim.SGD(model.parameters(), lr=0.01)
    first = model.loss(scenes).item()
    for _ in range(15):
        optimiser.zero_grad()
        model.loss(scenes).backward()
        optimiser.step()
    assert model.loss(scenes).item() < first - 0.2


# Seeds, sampling, configuration


@pytest.mark.determinism
def test_model_seed_gives_identical_weights_and_another_differs():
    first, again, other = (SocialSTGCNN(seed=s).state_dict() for s in (5, 5, 6))
    assert all(torch.equal(first[k], again[k]) for k in first)
    assert any(not torch.equal(first[k], other[k]) for k in first)


def test_predict_mean_path_samples_and_seeds():
    scenes = _scenes([2, 3], width=3)
    model = SocialSTGCNN(seed=0)
    # An output layer giving 0.25 for every raw parameter of every agent and step: each step's
    # displacement has mean (0.25, 0.25) m, sigma exp(0.25) = 1.2840254 m, rho tanh(0.25) =
    # 0.2449187, so t steps ahead the mean is 0.25 * t m along both axes from the last position.
    with torch.no_grad():
        model.txp_output.weight.zero_()
        model.txp_output.bias.fill_(0.25)
    model.train()
    prediction = model.predict(scenes, k=4, seed=11)
    assert model.training
    assert prediction.samples.shape == (4, 2, 3, 40, 2)
    present = scenes.mask[:, :, None, None]  # scene 0 has two agents, scene 1 three
    ahead = 0.25 * torch.arange(1, 41, dtype=torch.float32)[:, None]  # 0.25, 0.5, ..., 10 m
    torch.testing.assert_close(prediction.mean, (scenes.obs[:, :, -1:] + ahead) * present)
    torch.testing.assert_close(prediction.mean[1, 2, 39] - scenes.obs[1, 2, -1], torch.ones(2) * 10)
    torch.testing.assert_close(prediction.mu, torch.full((2, 3, 40, 2), 0.25) * present)
    torch.testing.assert_close(prediction.sigma[0, 1, 0], torch.full((2,), 1.2840254))
    torch.testing.assert_close(prediction.rho[0, 1, 0], torch.tensor(0.2449187))
    assert torch.equal(prediction.samples, model.predict(scenes, k=4, seed=11).samples)
    assert not torch.equal(prediction.samples, model.predict(scenes, k=4, seed=12).samples)
    assert not prediction.samples[:, 0, 2].any()


def assert_samples_follow_the_reported_gaussian(prediction, scenes: Scenes, step: int) -> None:
    """Samples of agent 0's position ``step`` steps ahead have the reported mean and the
    covariance of the reported marginal sigma and rho (scene 0, tolerance for 20,000 draws)."""
    offsets = prediction.samples[:, 0, 0, step] - scenes.obs[0, 0, -1]
    sx, sy = prediction.sigma[0, 0, step]
    rho = prediction.rho[0, 0, step]
    mean = prediction.mean[0, 0, step] - scenes.obs[0, 0, -1]
    atol = 4 * float(max(sx, sy)) / 141
    torch.testing.assert_close(offsets.mean(dim=0), mean, atol=atol, rtol=0)
    covariance = torch.cov(offsets.T)
    expected = torch.stack(
        [torch.stack([sx * sx, rho * sx * sy]), torch.stack([rho * sx * sy, sy * sy])]
    )
    torch.testing.assert_close(covariance, expected, rtol=0.05, atol=0.05 * float(sx * sy))


@pytest.mark.parametrize("step", [0, 20])
def test_samples_follow_the_predicted_gaussian(step):
    """Step 0 is one step's Gaussian; later steps sum independent steps (the reference)."""
    scenes = _scenes([1], width=1)
    prediction = SocialSTGCNN(seed=2).predict(scenes, k=20000, seed=0)
    assert_samples_follow_the_reported_gaussian(prediction, scenes, step)


@pytest.mark.parametrize("field", ["n_txpcnn", "kernel_size", "motion_scale"])
def test_config_rejects_non_positive_values(field):
    with pytest.raises(ValueError, match=f"ModelConfig.{field}"):
        ModelConfig(**{field: 0})


def test_model_rejects_scenes_of_other_lengths():
    positions = np.zeros((1, 1, 30, 2), np.float32)
    with pytest.raises(ValueError, match="To=10, Tf=20"):
        SocialSTGCNN().loss(Scenes.from_positions(positions, np.ones((1, 1), bool), obs_frames=10))


def test_other_window_lengths_work_when_configured():
    positions = np.cumsum(np.ones((2, 2, 12, 2), np.float32), axis=2)
    scenes = Scenes.from_positions(positions, np.ones((2, 2), bool), obs_frames=4)
    model = SocialSTGCNN(ModelConfig(obs_frames=4, fut_frames=8))
    assert model.predict(scenes, k=2).samples.shape == (2, 2, 2, 8, 2)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    scenes = _scenes([2, 4, 1], width=4)
    model = SocialSTGCNN(seed=0)
    cpu_loss = model.scene_losses(scenes)
    cuda_loss = copy.deepcopy(model).to("cuda").scene_losses(scenes.to("cuda"))
    torch.testing.assert_close(cuda_loss.cpu(), cpu_loss, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("scene_stats", [True, False])
def test_predictions_depend_on_running_statistics_only_when_asked(scene_stats):
    scenes = _scenes([3, 4], width=4, seed=5)
    model = SocialSTGCNN(ModelConfig(scene_norm_at_inference=scene_stats), seed=2)
    before = model.predict(scenes, k=0).mean
    model.train()
    shifted = Scenes(scenes.obs * 3 + 50, scenes.fut * 3 + 50, scenes.mask)
    with torch.no_grad():
        for _ in range(20):
            model.loss(shifted)
    after = model.predict(scenes, k=0).mean
    assert torch.equal(before, after) is scene_stats


def test_scene_norm_running_statistics_advance_as_scenes_one_by_one():
    # One channel, 2 steps, 2 agent slots, 2 scenes. Scene 0: both agents present, values
    # 1, 3 (step 0) and 5, 7 (step 1): mean 4, biased var (9 + 1 + 1 + 9) / 4 = 5, unbiased
    # 5 * 4 / 3 = 20 / 3. Scene 1: agent 1 absent, values 2 and 4: mean 3, unbiased var 2.
    # Momentum 0.5 from (0, 1): after scene 0 mean 0.5 * 0 + 0.5 * 4 = 2, var 0.5 + 10 / 3;
    # after scene 1 mean 0.5 * 2 + 0.5 * 3 = 2.5, var 0.5 * (0.5 + 10 / 3) + 0.5 * 2.
    norm = SceneNorm(1, momentum=0.5, eps=1e-5).train()
    x = torch.tensor([[[[1.0, 2.0], [3.0, 99.0]], [[5.0, 4.0], [7.0, 99.0]]]])  # [C, T, A, S]
    mask = torch.tensor([[1.0, 1.0], [1.0, 0.0]])[None, None]
    mask = SceneMask(mask, x.shape[1])
    out = norm(x, mask)
    torch.testing.assert_close(norm.running_mean, torch.tensor([2.5]))
    torch.testing.assert_close(norm.running_var, torch.tensor([0.5 * (0.5 + 10 / 3) + 1.0]))
    # each scene normalised by its own statistics: scene 0's 1 -> (1 - 4) / sqrt(5)
    torch.testing.assert_close(out[0, 0, 0, 0], torch.tensor(-3 / math.sqrt(5 + 1e-5)))
    norm.eval()
    frozen = norm(x, mask)  # eval mode, no scene statistics: the running ones
    expected = (x - 2.5) / math.sqrt(0.5 * (0.5 + 10 / 3) + 1.0 + 1e-5)
    torch.testing.assert_close(frozen, expected)
    torch.testing.assert_close(norm.running_mean, torch.tensor([2.5]))  # eval leaves them
