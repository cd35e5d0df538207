"""The hand-fused layers give the values and gradients of the plain torch ops they replace."""

import math

import pytest
import torch
import torch.nn.functional as F

from dgsm import fused

pytestmark = pytest.mark.determinism  # closed forms against autograd: across code paths


@pytest.fixture(autouse=True)
def _float64():
    """Every check here runs in float64, so rounding does not hide a wrong gradient."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def _grads(outputs: torch.Tensor, inputs: list[torch.Tensor], seed: int) -> list[torch.Tensor]:
    """Gradients of a random weighting of ``outputs`` for ``inputs``."""
    weights = torch.randn(outputs.shape, generator=torch.Generator().manual_seed(seed))
    return list(torch.autograd.grad((outputs * weights).sum(), inputs))


def _assert_same(fused_out, plain_out, inputs, seed=0):
    torch.testing.assert_close(fused_out, plain_out)
    for got, want in zip(
        _grads(fused_out, inputs, seed), _grads(plain_out, inputs, seed), strict=True
    ):
        torch.testing.assert_close(got, want)


def _leaf(*shape, scale=1.0, seed=0):
    generator = torch.Generator().manual_seed(seed)
    return (scale * torch.randn(shape, generator=generator)).requires_grad_()


def test_prelu_values_and_gradients_equal_torch():
    x, slope = _leaf(4, 7, 3), torch.tensor([0.3], requires_grad=True)
    _assert_same(fused.prelu(x, slope), F.prelu(x, slope), [x, slope])


@pytest.mark.parametrize("residual", [False, True])
@pytest.mark.parametrize("padded", [False, True])
def test_txp_layer_values_and_gradients_equal_conv_prelu_residual_mask(residual, padded):
    conv = torch.nn.Conv2d(6, 6, 3, padding=1)
    slope = torch.tensor([0.2], requires_grad=True)
    x = _leaf(3, 6, 5, 4)
    mask = None
    if padded:
        mask = torch.ones(3, 6, 5, 4)
        mask[1, :, :, 2:] = 0
    plain = F.prelu(conv(x), slope) + (x if residual else 0)
    plain = plain if mask is None else plain * mask
    inputs = [x, conv.weight, conv.bias, slope]
    _assert_same(fused.txp_layer(x, conv, slope, mask, residual), plain, inputs)


def test_txp_layer_in_bf16_gives_fp32_weight_gradients_that_match_float64():
    # bf16 maps and fp32 weights, as under autocast: the weights' and the slope's gradients
    # come back fp32 and are the float64 gradients of the same bf16 inputs to bf16 accuracy
    # (a few per cent of the largest: bf16 rounds y, and near PReLU's kink the branch)
    torch.set_default_dtype(torch.float32)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(6)
        conv = torch.nn.Conv2d(8, 8, 3, padding=1)
    slope = torch.tensor([0.2], requires_grad=True)
    x = torch.randn(16, 8, 5, 6, generator=torch.Generator().manual_seed(4)).bfloat16()
    x.requires_grad_()
    out = fused.txp_layer(x, conv, slope, None, residual=True)
    assert out.dtype == torch.bfloat16
    weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(5)).bfloat16()
    got = torch.autograd.grad((out * weights).sum(), [x, conv.weight, conv.bias, slope])
    assert [g.dtype for g in got] == [torch.bfloat16] + [torch.float32] * 3
    wide = [t.detach().double().requires_grad_() for t in (x, conv.weight, conv.bias, slope)]
    plain = F.prelu(F.conv2d(wide[0], wide[1], wide[2], padding=1), wide[3]) + wide[0]
    want = torch.autograd.grad((plain * weights.double()).sum(), wide)
    for g, w in zip(got, want, strict=True):
        assert (g.double() - w).abs().max() <= 0.05 * w.abs().max()
    torch.set_default_dtype(torch.float64)


def test_prelu_in_bf16_sums_the_slope_gradient_in_fp32():
    # 3,001 products of exactly -1: their sum is exact in fp32; bf16 (8 bits) would round it
    x = torch.full((3001,), -1.0, dtype=torch.bfloat16, requires_grad=True)
    slope = torch.tensor([0.25], dtype=torch.float32, requires_grad=True)
    fused.prelu(x, slope).sum().backward()
    assert slope.grad.dtype == torch.float32 and slope.grad.item() == -3001.0
    assert x.grad.dtype == torch.bfloat16 and torch.all(x.grad == 0.25)


def _plain_scene_norm(x, mask, weight, bias, eps):
    count = mask.sum(dim=2, keepdim=True) * x.shape[1]
    mean = (x * mask).sum(dim=(1, 2), keepdim=True) / count
    var = ((x - mean) ** 2 * mask).sum(dim=(1, 2), keepdim=True) / count
    return (x - mean) / torch.sqrt(var + eps) * weight[:, None, None, None] + bias[
        :, None, None, None
    ]


def test_scene_norm_values_and_gradients_equal_the_masked_batch_norm():
    x = _leaf(3, 4, 5, 6, scale=2.0)  # [C, T, A, S]
    weight, bias = _leaf(3, seed=1), _leaf(3, seed=2)
    mask = torch.ones(1, 1, 5, 6)
    mask[..., 3:, 1] = 0
    mask[..., 1:, 4] = 0  # one agent alone
    count = mask.sum(dim=2, keepdim=True) * x.shape[1]
    out, mean, var = fused.scene_norm(x, mask, count, weight, bias, 1e-5)
    _assert_same(out, _plain_scene_norm(x, mask, weight, bias, 1e-5), [x, weight, bias])
    present = mask.expand_as(x).bool()
    scene = x[:, :, :, 1][present[:, :, :, 1]].view(3, -1)
    torch.testing.assert_close(mean[:, 0, 0, 1], scene.mean(dim=1))
    torch.testing.assert_close(var[:, 0, 0, 1], scene.var(dim=1, correction=0))


def _plain_scene_nll(params, target, mask, floor, distance_weight):
    present = mask.to(params.dtype)
    params = params * present[:, :, None, None]
    mu, log_sigma, raw_rho = params[..., :2], params[..., 2:4], params[..., 4]
    rho = torch.tanh(raw_rho)
    n = (target - mu) * torch.exp(-log_sigma)
    z = n[..., 0] ** 2 + n[..., 1] ** 2 - 2 * rho * n[..., 0] * n[..., 1]
    log_p = (
        -z / (2 * (1 - rho**2))
        - math.log(2 * math.pi)
        - log_sigma.sum(dim=-1)
        - 0.5 * torch.log(1 - rho**2)
    )
    per_step = -F.threshold(log_p, math.log(floor), math.log(floor))
    per_step = per_step + distance_weight * torch.linalg.vector_norm(mu - target, dim=-1)
    return (per_step.sum(dim=2) * present).sum(dim=1) / (present.sum(dim=1) * target.shape[2])


@pytest.mark.parametrize("distance_weight", [0.0, 0.7])
def test_scene_nll_values_and_gradients_equal_autograd_of_the_density(distance_weight):
    params = _leaf(4, 5, 6, 5)
    target = 3 * torch.randn(4, 5, 6, 2, generator=torch.Generator().manual_seed(3))
    mask = torch.ones(4, 5, dtype=torch.bool)
    mask[1, 2:] = False
    mask[3, 1:] = False
    floor = 1e-3  # high enough that some far targets sit on the floor, with no gradient
    plain = _plain_scene_nll(params, target, mask, floor, distance_weight)
    on_floor = fused.bivariate_terms(
        (params * mask[:, :, None, None]).movedim(-1, 0), target.movedim(-1, 0)
    )[0] <= math.log(floor)
    assert 0 < on_floor.sum() < on_floor.numel()
    got = fused.scene_nll(params, target, mask, floor, distance_weight)
    _assert_same(got, plain, [params])
    if not distance_weight:  # no distance term unless asked for
        torch.testing.assert_close(fused.scene_nll(params, target, mask, floor), plain)


def _plain_block(x, kernel, mask, count, eps, taps, weights):
    res_w, res_b, res_nw, res_nb, g_w, g_b, in_w, in_b, in_slope = weights[:9]
    t_w, t_b, out_w, out_b, out_slope = weights[9:]

    def linear(weight, h, bias):
        return torch.einsum("oi,i...->o...", weight, h) + bias.view(-1, 1, 1, 1)

    def norm(h, weight, bias):
        return _plain_scene_norm(h, mask, weight, bias, eps)

    residual = x if res_w is None else norm(linear(res_w, x, res_b), res_nw, res_nb)
    propagated = torch.einsum("ctvs,tvws->ctws", x, kernel)
    column_sums = kernel.sum(dim=1)[None]
    h = linear(g_w, propagated, torch.zeros_like(g_b)) + g_b.view(-1, 1, 1, 1) * column_sums
    h = F.prelu(norm(h, in_w, in_b), in_slope)
    padded = F.pad(h, (0, 0, 0, 0, 1, 1))
    stacked = torch.cat([padded[:, i : i + h.shape[1]] for i in range(taps)])
    h = norm(linear(t_w, stacked, t_b), out_w, out_b) + residual
    return F.prelu(h, out_slope)


@pytest.mark.parametrize("channels_in", [2, 5])
def test_stgcn_block_values_and_gradients_equal_the_plain_layer(channels_in):
    # [C, T, A, S] features of 4 scenes, agent slots 3; scene 1 has 2 agents, scene 3 one
    steps, agents, scenes = 6, 3, 4
    mask = torch.ones(1, 1, agents, scenes)
    mask[..., 2:, 1] = 0
    mask[..., 1:, 3] = 0
    x = _leaf(channels_in, steps, agents, scenes) * mask
    x = x.detach().requires_grad_()
    kernel = torch.rand(steps, agents, agents, scenes, generator=torch.Generator().manual_seed(7))
    kernel = kernel * mask[0, 0][None, :, None] * mask[0, 0][None, None]
    count = mask.sum(dim=2, keepdim=True) * steps
    shapes = [(5, channels_in), (5,), (5,), (5,)] if channels_in != 5 else [None] * 4
    shapes += [(5, channels_in), (5,), (5,), (5,), (1,), (5, 15), (5,), (5,), (5,), (1,)]
    weights = [
        None if shape is None else _leaf(*shape, seed=10 + i) for i, shape in enumerate(shapes)
    ]
    for slope in (weights[8], weights[13]):
        slope.data.abs_()
    got, *stats = fused.stgcn_block(x, kernel, mask, count, 1e-5, 3, weights)
    plain = _plain_block(x, kernel, mask, count, 1e-5, 3, weights)
    present = mask.expand_as(got).bool()
    inputs = [x] + [w for w in weights if w is not None]
    _assert_same(got * present, plain * present, inputs)
    assert len(stats) == (6 if channels_in != 5 else 4)
