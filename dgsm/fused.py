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
- ``stgcn_block``: one ST-GCNN layer in training (its maps, norms and PReLUs) as one node.
- ``scene_nll``: the training loss (the NLL of each future step, averaged per scene), its
  backward in closed form.
"""

from __future__ import annotations

import functools
import math

import torch
import torch.nn.functional as F


def _backward(function):
    """A custom backward run with autocast off: it picks its dtypes itself, and a backward
    called inside an autocast block would otherwise run its matrix products in bf16."""

    @functools.wraps(function)
    def run(ctx, grad, *rest):
        with torch.autocast(grad.device.type, enabled=False):
            return function(ctx, grad, *rest)

    return run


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
    @_backward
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
    @_backward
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


def _norm_forward(x, mask, count, weight, bias, eps):
    """Scene norm forward: output, the centred input, 1/std, weight/std, mean, biased var."""
    reference = x[:, :1, :1]
    deviation = x - reference
    present = deviation * mask
    shift = present.sum(dim=(1, 2), keepdim=True) / count
    centred = deviation.sub_(shift)
    var = (centred * mask).mul_(centred).sum(dim=(1, 2), keepdim=True) / count
    inv_std = (var + eps).rsqrt()
    scale = inv_std * weight.view(-1, 1, 1, 1)
    out = torch.addcmul(bias.view(-1, 1, 1, 1), centred, scale)
    return out, centred, inv_std, scale, reference + shift, var


def _norm_backward(grad, centred, inv_std, scale, mask, count):
    """Scene norm backward: gradients for the input, the weight and the bias."""
    sum_grad = grad.sum(dim=(1, 2), keepdim=True)
    sum_grad_normed = (grad * centred).sum(dim=(1, 2), keepdim=True).mul_(inv_std)
    share = mask * (scale / count).neg_()
    grad_x = torch.addcmul(sum_grad * share, centred, (sum_grad_normed * inv_std) * share)
    grad_x = grad_x.addcmul_(grad, scale)
    return grad_x, sum_grad_normed.sum(dim=(1, 2, 3)), sum_grad.sum(dim=(1, 2, 3))


class _SceneNorm(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, mask, count, weight, bias, eps):
        out, centred, inv_std, scale, mean, var = _norm_forward(x, mask, count, weight, bias, eps)
        ctx.save_for_backward(centred, inv_std, scale, mask, count)
        ctx.mark_non_differentiable(mean, var)
        return out, mean, var

    @staticmethod
    @_backward
    def backward(ctx, grad, _grad_mean, _grad_var):
        grad_x, grad_weight, grad_bias = _norm_backward(grad, *ctx.saved_tensors)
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


def propagate(x: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    """Graph convolution of the reference, sum_v x[c, t, v] kernel[t, v, w], on [C, T, A, S]:
    one multiply-add per source agent v (no [C, T, A, A, S] intermediate)."""
    out = x[:, :, :1] * kernel[None, :, 0]
    for v in range(1, x.shape[2]):
        out = out.addcmul_(x[:, :, v : v + 1], kernel[None, :, v])
    return out


def _propagate_backward(grad: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    """Gradient of ``propagate`` for x: sum_w grad[c, t, w] kernel[t, v, w]."""
    return torch.stack(
        [(grad * kernel[None, :, v]).sum(dim=2) for v in range(kernel.shape[1])], dim=2
    )


def stacked_steps(h: torch.Tensor, taps: int) -> torch.Tensor:
    """[taps * C, T, A, S]: ``h`` [C, T, A, S] shifted by each of a centred (taps, 1) kernel's
    offsets along the steps, zero-padded: a temporal convolution is one linear map of it."""
    half = (taps - 1) // 2
    steps = h.shape[1]
    padded = F.pad(h, (0, 0, 0, 0, half, half))
    return torch.cat([padded[:, i : i + steps] for i in range(taps)], dim=0)


def _stacked_steps_backward(grad: torch.Tensor, taps: int) -> torch.Tensor:
    half = (taps - 1) // 2
    parts = grad.chunk(taps, dim=0)
    steps = grad.shape[1]
    padded = grad.new_zeros(parts[0].shape[0], steps + 2 * half, *grad.shape[2:])
    for i, part in enumerate(parts):
        padded[:, i : i + steps] += part
    return padded[:, half : half + steps]


def channel_linear(
    weight: torch.Tensor, x: torch.Tensor, bias: torch.Tensor | None
) -> torch.Tensor:
    """``weight`` [O, I] applied to the channel axis (first) of ``x`` [I, ...], plus ``bias``."""
    out = torch.mm(weight, x.reshape(x.shape[0], -1))
    if bias is not None:
        out = out.add_(bias[:, None])
    return out.view(-1, *x.shape[1:])


def graph_product(
    x: torch.Tensor, kernel: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The reference's 1x1 convolution then graph product, as the graph product then the
    linear map (the same function; fewer channels to propagate): [C_out, T, A, S], with the
    propagated features and a ones channel (it propagates to the kernel's column sums, which
    carry the bias) [C_in + 1, T, A, S] and the weight with the bias as a last column."""
    propagated = propagate(torch.cat([x, torch.ones_like(x[:1])]), kernel)
    weight = torch.cat([weight, bias[:, None]], dim=1)
    return channel_linear(weight, propagated, None), propagated, weight


class _STGCNBlock(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, kernel, mask, count, eps, taps, *weights):
        (res_w, res_b, res_nw, res_nb, g_w, g_b, in_w, in_b, in_slope) = weights[:9]
        (t_w, t_b, out_w, out_b, out_slope) = weights[9:]
        stats = []
        residual, res_saved = x, ()
        if res_w is not None:
            normed, *parts, mean, var = _norm_forward(
                channel_linear(res_w, x, res_b), mask, count, res_nw, res_nb, eps
            )
            residual, res_saved = normed, tuple(parts)
            stats.append((mean, var))
        h0, propagated, graph_w = graph_product(x, kernel, g_w, g_b)
        h1, *in_saved, mean, var = _norm_forward(h0, mask, count, in_w, in_b, eps)
        stats.insert(0, (mean, var))
        stacked = stacked_steps(F.prelu(h1, in_slope), taps)
        h4, *out_saved, mean, var = _norm_forward(
            channel_linear(t_w, stacked, t_b), mask, count, out_w, out_b, eps
        )
        stats.insert(1, (mean, var))
        h4 = h4.add_(residual)
        out = F.prelu(h4, out_slope)
        inputs = (x, kernel, mask, count, res_w, t_w, in_slope, out_slope)
        activations = (propagated, graph_w, h1, stacked, h4)
        ctx.save_for_backward(*inputs, *activations, *in_saved, *out_saved, *res_saved)
        ctx.taps, ctx.residual_conv = taps, res_w is not None
        flat = [tensor for pair in stats for tensor in pair]
        ctx.mark_non_differentiable(*flat)
        return (out, *flat)

    @staticmethod
    @_backward
    def backward(ctx, grad, *_stat_grads):
        saved = ctx.saved_tensors
        x, kernel, mask, count, res_w, t_w, in_slope, out_slope = saved[:8]
        propagated, graph_w, h1, stacked, h4 = saved[8:13]
        in_saved, out_saved, res_saved = saved[13:16], saved[16:19], saved[19:]
        grad_h4, grad_out_slope = _prelu_backward(grad, h4, out_slope)
        grad_h3, grad_out_w, grad_out_b = _norm_backward(grad_h4, *out_saved, mask, count)
        flat_h3 = grad_h3.reshape(grad_h3.shape[0], -1)
        grad_t_w = torch.mm(flat_h3, stacked.reshape(stacked.shape[0], -1).T)
        grad_t_b = flat_h3.sum(dim=1)
        grad_stacked = torch.mm(t_w.T, flat_h3).view(stacked.shape)
        grad_h2 = _stacked_steps_backward(grad_stacked, ctx.taps)
        grad_h1, grad_in_slope = _prelu_backward(grad_h2, h1, in_slope)
        grad_h0, grad_in_w, grad_in_b = _norm_backward(grad_h1, *in_saved, mask, count)
        flat_h0 = grad_h0.reshape(grad_h0.shape[0], -1)
        grad_graph_w = torch.mm(flat_h0, propagated.reshape(propagated.shape[0], -1).T)
        res_grads = (None, None, None, None)
        grad_x = None
        if ctx.residual_conv:
            grad_r0, grad_res_nw, grad_res_nb = _norm_backward(grad_h4, *res_saved, mask, count)
            flat_r0 = grad_r0.reshape(grad_r0.shape[0], -1)
            grad_res_w = torch.mm(flat_r0, x.reshape(x.shape[0], -1).T)
            res_grads = (grad_res_w, flat_r0.sum(dim=1), grad_res_nw, grad_res_nb)
        if ctx.needs_input_grad[0]:
            grad_p = torch.mm(graph_w.T, flat_h0).view(propagated.shape)
            grad_x = _propagate_backward(grad_p, kernel)[: x.shape[0]]
            if ctx.residual_conv:
                grad_x = grad_x.add_(torch.mm(res_w.T, flat_r0).view(x.shape))
            else:
                grad_x = grad_x.add_(grad_h4)
        channels_in = x.shape[0]
        return (
            grad_x,
            None,
            None,
            None,
            None,
            None,
            *res_grads,
            grad_graph_w[:, :channels_in],
            grad_graph_w[:, channels_in],
            grad_in_w,
            grad_in_b,
            grad_in_slope,
            grad_t_w,
            grad_t_b,
            grad_out_w,
            grad_out_b,
            grad_out_slope,
        )


def stgcn_block(x, kernel, mask, count, eps, taps, weights):
    """One ST-GCNN layer (``dgsm.model.STGCNBlock``) in training mode with scene statistics, as
    one autograd node: its output and the mean and biased variance [C, 1, 1, S] of each of its
    scene norms (graph, temporal, then residual if it has one). ``weights``: the residual
    linear map's weight and bias and its norm's (all None for an identity residual), the graph
    linear map's, the first norm's, its PReLU slope, the temporal map's, the second norm's and
    the output PReLU slope, in that order."""
    return _STGCNBlock.apply(x, kernel, mask, count, eps, taps, *weights)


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
    @_backward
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
