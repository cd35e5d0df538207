"""Hand-fused forward and backward passes of the base model's layers (``dgsm.model``).

Each function computes what the composition of torch ops it replaces computes, with fewer
kernels: on these small tensors (a few hundred thousand elements) an eager step is bound by
the number of kernels and autograd nodes, not by arithmetic. Autograd's own backward of the
composition is the reference each one is tested against (``tests/dgsm/test_fused.py``).

- ``prelu``: PReLU with one shared slope, the backward three kernels instead of torch's
  ``where`` over a boolean mask (slow on CPU).
- ``txp_layer``: one TXP-CNN layer, convolution + PReLU (+ residual) (x padded-agent mask),
  one autograd node; the convolution runs as oneDNN's, its three gradients in one call.
- ``scene_norm``: the per-scene batch norm of ``SceneNorm``, its backward in closed form.
- ``scene_nll``: the training loss (the NLL of each future step, averaged per scene), its
  backward in closed form.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def _as(x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``x`` in ``dtype``, without a dispatched no-op where it already is."""
    return x if x.dtype == dtype else x.to(dtype)


def _prelu_backward(
    grad: torch.Tensor, x: torch.Tensor, slope: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gradients of PReLU(x, slope) (x = 0 counts as negative, as torch's): for x and, summed
    in fp32 at least, for the slope."""
    grad_positive = torch.ops.aten.threshold_backward(grad, x, 0)
    total = torch.float64 if x.dtype == torch.float64 else torch.float32
    grad_slope = torch.sum((grad - grad_positive) * x, dtype=total)
    return torch.lerp(grad_positive, grad, _as(slope, grad.dtype)), grad_slope.view(slope.shape)


class _PReLU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, slope: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, slope)
        return F.prelu(x, _as(slope, x.dtype))

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x, slope = ctx.saved_tensors
        return _prelu_backward(grad, x, slope)


def prelu(x: torch.Tensor, slope: torch.Tensor) -> torch.Tensor:
    """max(0, x) + slope * min(0, x) elementwise, ``slope`` one shared value [1]."""
    return _PReLU.apply(x, slope)


class _TxpLayer(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, slope, mask, residual):
        padding = (weight.shape[2] // 2, weight.shape[3] // 2)
        w = _as(weight, x.dtype)
        y = F.conv2d(x, w, _as(bias, x.dtype), padding=padding)
        out = F.prelu(y, _as(slope, x.dtype))
        if residual:
            out = out.add_(x)
        if mask is not None:
            out = out.mul_(mask)
        ctx.save_for_backward(x, w, y, slope, mask)
        ctx.residual, ctx.padding = residual, padding
        return out

    @staticmethod
    def backward(ctx, grad):
        x, w, y, slope, mask = ctx.saved_tensors
        if mask is not None:
            grad = grad * mask
        grad_y, grad_slope = _prelu_backward(grad, y, slope)
        needs = ctx.needs_input_grad
        grad_x, grad_w, grad_b = torch.ops.aten.convolution_backward(
            grad_y,
            x,
            w,
            [w.shape[0]],
            [1, 1],
            list(ctx.padding),
            [1, 1],
            False,
            [0, 0],
            1,
            [needs[0], needs[1], needs[2]],
        )
        if grad_x is not None and ctx.residual:
            grad_x = grad_x.add_(grad)
        # autograd casts each gradient to its input's dtype (fp32 for the weights)
        return grad_x, grad_w, grad_b, grad_slope, None, None


def txp_layer(
    x: torch.Tensor,
    conv: torch.nn.Conv2d,
    slope: torch.Tensor,
    mask: torch.Tensor | None,
    residual: bool,
) -> torch.Tensor:
    """``(prelu(conv(x), slope) [+ x]) [* mask]`` for [S, C, H, A] maps, computed in ``x``'s
    dtype (``conv``'s fp32 weights are cast to it) with fp32 gradients for the weights."""
    with torch.autocast(x.device.type, enabled=False):
        return _TxpLayer.apply(x, conv.weight, conv.bias, slope, mask, residual)


class _SceneNorm(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, mask, count, weight, bias, eps):
        reference = x[:, :1, :1]
        deviation = x - reference
        present = deviation * mask
        shift = present.sum(dim=(1, 2), keepdim=True) / count
        centred = deviation.sub_(shift)
        var = (centred * mask).mul_(centred).sum(dim=(1, 2), keepdim=True) / count
        inv_std = (var + eps).rsqrt()
        scale = inv_std * weight.view(-1, 1, 1, 1)
        out = torch.addcmul(bias.view(-1, 1, 1, 1), centred, scale)
        ctx.save_for_backward(centred, inv_std, scale, mask, count)
        mean = reference + shift
        ctx.mark_non_differentiable(mean, var)
        return out, mean, var

    @staticmethod
    def backward(ctx, grad, _grad_mean, _grad_var):
        centred, inv_std, scale, mask, count = ctx.saved_tensors
        sum_grad = grad.sum(dim=(1, 2), keepdim=True)
        sum_grad_normed = (grad * centred).sum(dim=(1, 2), keepdim=True).mul_(inv_std)
        share = mask * (scale / count).neg_()
        grad_x = torch.addcmul(sum_grad * share, centred, (sum_grad_normed * inv_std) * share)
        grad_x = grad_x.addcmul_(grad, scale)
        grad_weight, grad_bias = sum_grad_normed.sum(dim=(1, 2, 3)), sum_grad.sum(dim=(1, 2, 3))
        return grad_x, None, None, grad_weight, grad_bias, None


def scene_norm(
    x: torch.Tensor,
    mask: torch.Tensor,
    count: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    eps: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batch norm of ``x`` [C, T, A, S] over each scene's present agents (``mask`` [1, 1, A, S]
    float; ``count`` [1, 1, 1, S] present agents x steps) and steps, with per-channel
    ``weight`` and ``bias``: the output, each scene's mean and biased variance [C, 1, 1, S]
    (those two carry no gradient).

    The mean is taken relative to each scene's first entry, so a constant input gives exactly
    zero deviations (``dgsm.model.SceneNorm``)."""
    return _SceneNorm.apply(x, mask, count, weight, bias, eps)


LOG_2PI = math.log(2 * math.pi)


def bivariate_terms(params: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The parts of a bivariate Gaussian's log density: raw ``params`` [5, ...] (mu_x, mu_y,
    log sigma_x, log sigma_y, raw rho; rho = tanh(raw rho)) and ``target`` [2, ...] (channels
    first). Returns log p [...], the offsets target - mu [2, ...], 1 / sigma [2, ...], the
    normalised offsets [2, ...], rho, 1 - rho^2 and the Mahalanobis term z [...]."""
    mu, log_sigma = params[:2], params[2:4]
    offset = target - mu
    inv_sigma = log_sigma.neg().exp_()
    normed = offset * inv_sigma
    rho = torch.tanh(params[4])
    q = torch.addcmul(torch.ones_like(rho), rho, rho, value=-1)
    z = torch.addcmul((normed * normed).sum(dim=0), rho, normed[0] * normed[1], value=-2)
    log_p = (z / q).add_(torch.log(q)).mul_(-0.5).sub_(log_sigma.sum(dim=0)).sub_(LOG_2PI)
    return log_p, offset, inv_sigma, normed, rho, q, z


class _SceneNLL(torch.autograd.Function):
    @staticmethod
    def forward(ctx, params, target, mask, floor, distance_weight):
        present = _as(mask, params.dtype)
        n_scenes, n_agents, steps = params.shape[:3]
        channels = params.new_empty(5, n_scenes, n_agents, steps)
        torch.mul(params.movedim(-1, 0), present[None, :, :, None], out=channels)
        terms = bivariate_terms(channels, target.movedim(-1, 0).contiguous())
        log_p, offset = terms[0], terms[1]
        log_floor = math.log(floor)
        above = _as(log_p > log_floor, params.dtype)
        per_step = torch.clamp_min(log_p, log_floor).neg_()
        distance = None
        if distance_weight:
            distance = torch.linalg.vector_norm(offset, dim=0)
            per_step = per_step.add_(distance, alpha=distance_weight)
        count = present.sum(dim=1) * steps
        losses = (per_step.sum(dim=2) * present).sum(dim=1) / count
        ctx.save_for_backward(*terms[1:], distance, above, present)
        ctx.count, ctx.distance_weight = count, distance_weight
        return losses

    @staticmethod
    def backward(ctx, grad):
        offset, inv_sigma, normed, rho, q, z, distance, above, present = ctx.saved_tensors
        weight = ((grad / ctx.count)[:, None] * present)[:, :, None]
        # d(-log p)/d normed, over q: (nx - rho ny) / q and (ny - rho nx) / q
        pulled = torch.addcmul(normed, rho, normed.flip(0), value=-1).div_(q)
        grad_mu = (pulled * inv_sigma).neg_()
        grad_log_sigma = torch.addcmul(torch.ones_like(pulled), pulled, normed, value=-1)
        grad_rho = (z * rho / q).sub_(normed[0] * normed[1]).sub_(rho)
        grads = torch.cat([grad_mu, grad_log_sigma, grad_rho[None]]).mul_(weight * above)
        if distance is not None:
            scale = weight * ctx.distance_weight / distance.clamp_min(torch.finfo(q.dtype).tiny)
            grads[:2].sub_(offset * scale)
        return grads.movedim(0, -1), None, None, None, None


def scene_nll(
    params: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor,
    floor: float,
    distance_weight: float = 0.0,
) -> torch.Tensor:
    """Loss per scene [S]: mean over steps and present agents of each scene of
    ``dgsm.model.bivariate_nll``, plus ``distance_weight`` times the distance (m) between the
    mean and the target; padded agents' parameters count as zeros. Its gradient (for
    ``params`` only) is computed in closed form.

    ``params`` [S, A, Tf, 5] raw, ``target`` [S, A, Tf, 2] (m), ``mask`` [S, A].
    """
    return _SceneNLL.apply(params, target, mask, floor, distance_weight)
