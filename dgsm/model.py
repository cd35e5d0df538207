"""Social-STGCNN, the paper's base predictor, batched over padded scenes with agent masks.

One forward pass computes, for every scene of a padded batch, exactly the function the
reference computes with one scene per forward pass (train and eval mode): padded agents are
zeroed before every operation that mixes agents, the graph kernel is built over present agents
only, and each BatchNorm normalises over one scene's present agents and steps (``SceneNorm``).

Layouts: the ST-GCNN part works on [C, T, A, S] (channels first, scenes last) so that every
elementwise op and per-scene reduction runs over contiguous scenes; the TXP-CNN part works on
[S, T, C, A] for the 2-D convolutions, stored channels-last (oneDNN runs these tiny maps
faster so). On CPU, torch's kernels are slow on tensors whose innermost axis is a handful of
agents or channels, and on boolean tensors; masks here are float.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from dgsm.data import FUT_LEN, OBS_LEN, Scenes


@dataclass(frozen=True)
class ModelConfig:
    """Every tunable of the base model and its optimiser; defaults are the paper's (Table 3)."""

    obs_len: int = OBS_LEN
    pred_len: int = FUT_LEN
    input_size: int = 2
    output_size: int = 5
    n_stgcnn: int = 1
    n_txpcnn: int = 5
    kernel_size: int = 3
    prelu_init: float = 0.25
    norm_momentum: float = 0.1
    norm_eps: float = 1e-5
    scene_norm_at_inference: bool = True
    """Normalise by each scene's own statistics at inference too, as in training. In a
    continual stream the running statistics follow the latest scenario and would skew
    predictions on earlier ones; False gives classic eval-mode BatchNorm."""
    probability_floor: float = 1e-20
    learning_rate: float = 0.001
    batch_size: int = 128
    epochs: int = 250

    def __post_init__(self) -> None:
        for field in fields(self):
            value = getattr(self, field.name)
            if not isinstance(value, bool) and value <= 0:
                raise ValueError(f"ModelConfig.{field.name}={value} must be positive")
        if self.kernel_size % 2 != 1:
            raise ValueError(f"ModelConfig.kernel_size={self.kernel_size} must be odd")
        if self.output_size != 5:
            raise ValueError(
                f"ModelConfig.output_size={self.output_size} must be 5 "
                f"(mu_x, mu_y, sigma_x, sigma_y, rho)"
            )
        if not self.norm_momentum <= 1:
            raise ValueError(f"ModelConfig.norm_momentum={self.norm_momentum} must be in (0, 1]")


@dataclass(frozen=True)
class Prediction:
    """Predicted future of every agent: Gaussian per step, mean path and samples, in metres.

    ``mean`` [S, A, Tf, 2] and ``samples`` [K, S, A, Tf, 2] are absolute positions; ``mu``,
    ``sigma`` [S, A, Tf, 2] and ``rho`` [S, A, Tf] describe each step's displacement.
    Padded agents hold zeros.
    """

    mean: torch.Tensor
    samples: torch.Tensor
    mu: torch.Tensor
    sigma: torch.Tensor
    rho: torch.Tensor


def observed_displacements(scenes: Scenes) -> torch.Tensor:
    """Per-step displacements of the observed positions [S, A, To, 2] (m); step 0 is zero."""
    return torch.diff(scenes.obs, dim=2, prepend=scenes.obs[:, :, :1])


def future_displacements(scenes: Scenes) -> torch.Tensor:
    """Per-step displacements of the future [S, A, Tf, 2] (m), from the last observed position."""
    return torch.diff(scenes.fut, dim=2, prepend=scenes.obs[:, :, -1:])


def graph_kernel(displacements: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Graph kernel per step and scene [T, A, A, S]: I - D^-1/2 A D^-1/2 over present agents.

    ``displacements`` [S, A, T, 2] (m), ``mask`` [S, A]. Reference kernel (notes, section 2):
    a_ij = 1 / ||d_i - d_j|| on the per-step displacements d (0 where that norm is 0),
    a_ii = 1, D the row sums of A. The D-GSM paper gives no formula, so the reference's
    Laplacian form is kept. Rows and columns of padded agents are zero.
    """
    dx, dy = displacements.permute(3, 2, 1, 0)
    distance = torch.hypot(dx[:, :, None] - dx[:, None], dy[:, :, None] - dy[:, None])
    present = mask.T.to(distance.dtype)
    eye = torch.eye(mask.shape[1], dtype=distance.dtype, device=distance.device)[..., None]
    pair = present[:, None] * present[None] * (1 - eye)
    adjacency = distance.reciprocal().nan_to_num(posinf=0.0) * pair + eye
    inv_sqrt_degree = adjacency.sum(dim=2).rsqrt()
    return eye - inv_sqrt_degree[:, :, None] * adjacency * inv_sqrt_degree[:, None]


def model_inputs(scenes: Scenes) -> tuple[torch.Tensor, torch.Tensor]:
    """Node features [2, To, A, S] (displacements, m) and graph kernel [To, A, A, S] of scenes."""
    steps = observed_displacements(scenes)
    return steps.permute(3, 2, 1, 0).contiguous(), graph_kernel(steps, scenes.mask)


def bivariate_nll(params: torch.Tensor, target: torch.Tensor, floor: float) -> torch.Tensor:
    """-log max(p, floor) of ``target`` [..., 2] under raw Gaussian ``params`` [..., 5], [...].

    sigma = exp(params[2:4]) and rho = tanh(params[4]) as in the reference. The density is
    evaluated in log space (log sigma is the raw output), which equals -log max(p, floor) but
    does not underflow where p is tiny yet above the floor. ``threshold`` is max(log p, log
    floor) with the clamp's gradient.
    """
    mu_x, mu_y, log_sigma_x, log_sigma_y, raw_rho = params.movedim(-1, 0).contiguous()
    target_x, target_y = target.movedim(-1, 0).contiguous()
    nx = (target_x - mu_x) * torch.exp(-log_sigma_x)
    ny = (target_y - mu_y) * torch.exp(-log_sigma_y)
    rho = torch.tanh(raw_rho)
    one_minus_rho2 = 1 - rho * rho
    z = nx * nx + ny * ny - 2 * rho * nx * ny
    log_p = (
        -z / (2 * one_minus_rho2)
        - math.log(2 * math.pi)
        - log_sigma_x
        - log_sigma_y
        - 0.5 * torch.log(one_minus_rho2)
    )
    log_floor = math.log(floor)
    return -F.threshold(log_p, log_floor, log_floor)


def scene_nll(
    params: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, floor: float
) -> torch.Tensor:
    """Loss per scene [S]: mean of the NLL over steps and present agents of each scene.

    ``params`` [S, A, Tf, 5] raw, ``target`` [S, A, Tf, 2] displacements (m), ``mask`` [S, A].
    """
    present = mask.to(params.dtype)
    params = params * present[:, :, None, None]
    nll = bivariate_nll(params, target, floor).sum(dim=2) * present
    return nll.sum(dim=1) / (present.sum(dim=1) * target.shape[2])


class _PReLUFunction(torch.autograd.Function):
    """PReLU with one shared slope and a backward about three times faster than torch's on CPU.

    Same values as torch's: relu's mask kernel splits the gradient, x = 0 counts as negative.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, slope: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, slope)
        return F.prelu(x, slope)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x, slope = ctx.saved_tensors
        grad_positive = torch.ops.aten.threshold_backward(grad, x, 0)
        grad_negative = grad - grad_positive
        grad_slope = (grad_negative * x).sum().reshape(slope.shape)
        return torch.addcmul(grad_positive, grad_negative, slope), grad_slope


class PReLU(nn.PReLU):
    """torch's PReLU (one slope), computed by ``_PReLUFunction`` for a faster backward."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """max(0, x) + slope * min(0, x), elementwise."""
        return _PReLUFunction.apply(x, self.weight)


def _broadcast(vector: torch.Tensor) -> torch.Tensor:
    return vector[:, None, None, None]


class SceneNorm(nn.Module):
    """BatchNorm over each scene alone: its present agents and all steps of [C, T, A, S].

    The reference feeds one scene per forward pass in train mode, so its BatchNorm2d
    normalises over that scene only; this layer computes the same per scene of a padded batch.
    In train mode the running statistics advance as if the S scenes had passed one by one, in
    order. With ``mask=None`` it is torch's BatchNorm over the whole input (the reference's).

    The mean is taken relative to each scene's first entry (step 0 of agent 0, always present),
    so a constant input gives exactly zero deviations, as torch's BatchNorm does: a scene whose
    variance is 0 (a lone agent has a zero graph kernel) is scaled by 1/sqrt(eps), which would
    blow rounding noise up into the output and the gradients.
    """

    def __init__(
        self, channels: int, momentum: float, eps: float, scene_at_inference: bool = False
    ) -> None:
        super().__init__()
        self.momentum = momentum
        self.eps = eps
        self.scene_at_inference = scene_at_inference
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.register_buffer("running_mean", torch.zeros(channels))
        self.register_buffer("running_var", torch.ones(channels))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """Normalised ``x`` [C, T, A, S]; ``mask`` [1, 1, A, S] float, or None for one scene."""
        scene_stats = self.training or self.scene_at_inference
        if mask is None:
            return F.batch_norm(
                x[None],
                self.running_mean,
                self.running_var,
                self.weight,
                self.bias,
                scene_stats,
                self.momentum if self.training else 0.0,
                self.eps,
            )[0]
        if not scene_stats:
            scale = (self.running_var + self.eps).rsqrt() * self.weight
            return (x - _broadcast(self.running_mean)) * _broadcast(scale) + _broadcast(self.bias)
        count = mask.sum(dim=2, keepdim=True) * x.shape[1]
        reference = x[:, :1, :1].detach()
        mean = reference + ((x - reference) * mask).sum(dim=(1, 2), keepdim=True) / count
        centred = x - mean
        var = (centred * centred * mask).sum(dim=(1, 2), keepdim=True) / count
        if self.training:
            self._advance_running_stats(mean.flatten(1), var.flatten(1), count.flatten())
        scale = (var + self.eps).rsqrt() * _broadcast(self.weight)
        return centred * scale + _broadcast(self.bias)

    @torch.no_grad()
    def _advance_running_stats(
        self, mean: torch.Tensor, var: torch.Tensor, count: torch.Tensor
    ) -> None:
        n_scenes = mean.shape[1]
        keep = 1 - self.momentum
        ages = torch.arange(n_scenes - 1, -1, -1, device=mean.device, dtype=mean.dtype)
        weights = self.momentum * keep**ages
        unbiased = var * (count / (count - 1).clamp(min=1))
        decay = keep**n_scenes
        self.running_mean.mul_(decay).add_((mean * weights).sum(dim=1))
        self.running_var.mul_(decay).add_((unbiased * weights).sum(dim=1))


def _channel_linear(x: torch.Tensor, layer: nn.Linear) -> torch.Tensor:
    """``layer`` applied to the channel axis (first) of ``x`` [C, ...]."""
    out = torch.addmm(layer.bias[:, None], layer.weight, x.reshape(x.shape[0], -1))
    return out.view(-1, *x.shape[1:])


def _propagate(x: torch.Tensor, kernel: torch.Tensor) -> torch.Tensor:
    """Graph convolution of the reference, sum_v x[c, t, v] kernel[t, v, w], on [C, T, A, S]."""
    return (x[:, :, :, None] * kernel[None]).sum(dim=2)


class STGCNBlock(nn.Module):
    """One ST-GCNN layer of the reference (graph conv, BN, PReLU, temporal conv, BN, residual).

    The reference's 1x1 and (k, 1) convolutions are linear maps here (a (k, 1) convolution over
    steps is a linear map of k stacked shifted steps), with the same parameter counts and
    initial distributions. The reference applies the 1x1 convolution, then the graph kernel;
    both are linear, so the features are propagated first (fewer channels, and the first
    layer's input needs no gradient) and the bias is propagated as bias times the kernel's
    column sums: the same function.
    """

    def __init__(self, in_channels: int, out_channels: int, config: ModelConfig) -> None:
        super().__init__()
        norm = (config.norm_momentum, config.norm_eps, config.scene_norm_at_inference)
        self.taps = config.kernel_size
        self.graph_conv = nn.Linear(in_channels, out_channels)
        self.norm_in = SceneNorm(out_channels, *norm)
        self.prelu_in = PReLU(init=config.prelu_init)
        self.temporal_conv = nn.Linear(config.kernel_size * out_channels, out_channels)
        self.norm_out = SceneNorm(out_channels, *norm)
        self.residual_conv = (
            nn.Linear(in_channels, out_channels) if in_channels != out_channels else None
        )
        self.residual_norm = SceneNorm(out_channels, *norm) if self.residual_conv else None
        self.prelu_out = PReLU(init=config.prelu_init)

    def forward(
        self, x: torch.Tensor, kernel: torch.Tensor, mask: torch.Tensor | None
    ) -> torch.Tensor:
        """Features [C_out, T, A, S] from ``x`` [C_in, T, A, S] and ``kernel`` [T, A, A, S]."""
        residual = (
            x
            if self.residual_conv is None
            else self.residual_norm(_channel_linear(x, self.residual_conv), mask)
        )
        propagated = _propagate(x, kernel)
        h = torch.mm(self.graph_conv.weight, propagated.flatten(1)).view(-1, *x.shape[1:])
        h = h + _broadcast(self.graph_conv.bias) * kernel.sum(dim=1)
        h = self.prelu_in(self.norm_in(h, mask))
        h = _channel_linear(self._stacked_steps(h), self.temporal_conv)
        return self.prelu_out(self.norm_out(h, mask) + residual)

    def _stacked_steps(self, h: torch.Tensor) -> torch.Tensor:
        half = (self.taps - 1) // 2
        steps = h.shape[1]
        padded = F.pad(h, (0, 0, 0, 0, half, half))
        return torch.cat([padded[:, i : i + steps] for i in range(self.taps)], dim=0)


class SocialSTGCNN(nn.Module):
    """Social-STGCNN: ST-GCNN layers, then TXP-CNN layers that extrapolate To steps to Tf.

    Two departures from the reference code, following the paper: all ``n_txpcnn`` TXP-CNN
    layers are used (the reference builds the last one and never calls it), and features are
    moved from the ST-GCNN's (channels, steps) to the TXP-CNN's (steps, channels) with a real
    transpose (the reference uses a ``view`` there, and again at the output, which mixes
    channels and steps). The TXP-CNN convolves over channels and the agent axis, so agent order
    matters as in the reference; padded agents sit after the present ones and are zeroed before
    every TXP-CNN layer, as the convolution's own zero padding is in a one-scene pass.
    """

    def __init__(
        self, config: ModelConfig | None = None, seed: int = 0, device: str | torch.device = "cpu"
    ) -> None:
        super().__init__()
        self.config = config or ModelConfig()
        cfg = self.config
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.stgcns = nn.ModuleList(
                STGCNBlock(cfg.input_size if i == 0 else cfg.output_size, cfg.output_size, cfg)
                for i in range(cfg.n_stgcnn)
            )
            padding = (cfg.kernel_size - 1) // 2
            self.txpcnns = nn.ModuleList(
                nn.Conv2d(
                    cfg.obs_len if i == 0 else cfg.pred_len,
                    cfg.pred_len,
                    cfg.kernel_size,
                    padding=padding,
                )
                for i in range(cfg.n_txpcnn)
            )
            self.txp_prelus = nn.ModuleList(PReLU(init=cfg.prelu_init) for _ in range(cfg.n_txpcnn))
            self.txp_output = nn.Conv2d(
                cfg.pred_len, cfg.pred_len, cfg.kernel_size, padding=padding
            )
        for conv in (*self.txpcnns, self.txp_output):
            conv.to(memory_format=torch.channels_last)
        self.to(device)

    @property
    def device(self) -> torch.device:
        """The device the parameters live on."""
        return self.txp_output.weight.device

    def forward(
        self, features: torch.Tensor, kernel: torch.Tensor, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Raw Gaussian parameters [S, A, Tf, 5] of each agent's future step displacements.

        ``features`` [2, To, A, S] and ``kernel`` [To, A, A, S] from ``model_inputs``, ``mask``
        [S, A] bool. With ``mask=None`` the input must be one unpadded scene, run with torch's
        BatchNorm exactly as the reference does.
        """
        n_scenes, n_agents = features.shape[-1], features.shape[-2]
        if mask is None:
            if n_scenes != 1:
                raise ValueError(f"SocialSTGCNN.forward: mask=None runs one scene, got {n_scenes}")
            norm_mask = None
            padded = False
        else:
            norm_mask = mask.T.to(features.dtype)[None, None]
            padded = not bool(mask.all())
        x = features
        for block in self.stgcns:
            x = block(x, kernel, norm_mask)
        if padded:
            x = x * norm_mask
        x = x.permute(3, 1, 0, 2).contiguous(memory_format=torch.channels_last)
        txp_mask = None
        if padded:
            txp_shape = (n_scenes, self.config.pred_len, x.shape[2], n_agents)
            txp_mask = mask[:, None, None, :].to(x.dtype).expand(txp_shape)
            txp_mask = txp_mask.contiguous(memory_format=torch.channels_last)
        x = _masked(self.txp_prelus[0](self.txpcnns[0](x)), txp_mask)
        for conv, prelu in zip(self.txpcnns[1:], self.txp_prelus[1:], strict=True):
            x = _masked(prelu(conv(x)) + x, txp_mask)
        return self.txp_output(x).permute(0, 3, 1, 2)

    def gaussian(self, scenes: Scenes) -> torch.Tensor:
        """Raw Gaussian parameters [S, A, Tf, 5] for every agent and future step of ``scenes``."""
        self._check_lengths(scenes)
        scenes = scenes.to(self.device)
        features, kernel = model_inputs(scenes)
        return self(features, kernel, scenes.mask)

    def scene_losses(self, scenes: Scenes) -> torch.Tensor:
        """Loss per scene [S]: NLL averaged over its future steps and present agents."""
        scenes = scenes.to(self.device)
        return scene_nll(
            self.gaussian(scenes),
            future_displacements(scenes),
            scenes.mask,
            self.config.probability_floor,
        )

    def loss(self, scenes: Scenes) -> torch.Tensor:
        """Training loss: the mean of the per-scene losses (equals scenes one by one, averaged)."""
        return self.scene_losses(scenes).mean()

    @torch.no_grad()
    def predict(
        self,
        scenes: Scenes,
        k: int = 20,
        seed: int = 0,
        generator: torch.Generator | None = None,
    ) -> Prediction:
        """Mean paths and ``k`` sampled paths (absolute m), in eval mode (running statistics).

        Samples come from ``generator`` when given (it advances), else from one seeded by
        ``seed`` on the model's device: the same seed gives the same samples.
        """
        if k < 0:
            raise ValueError(f"SocialSTGCNN.predict: k={k} must be non-negative")
        was_training = self.training
        self.eval()
        try:
            scenes = scenes.to(self.device)
            params = self.gaussian(scenes)
        finally:
            self.train(was_training)
        mu = params[..., :2]
        sigma = torch.exp(params[..., 2:4])
        rho = torch.tanh(params[..., 4])
        present = scenes.mask[:, :, None, None].to(mu.dtype)
        last = scenes.obs[:, :, -1:]
        if generator is None:
            generator = torch.Generator(device=self.device).manual_seed(seed)
        noise = torch.randn((k, *mu.shape), generator=generator, device=self.device, dtype=mu.dtype)
        step_x = mu[..., 0] + sigma[..., 0] * noise[..., 0]
        step_y = mu[..., 1] + sigma[..., 1] * (
            rho * noise[..., 0] + torch.sqrt(1 - rho * rho) * noise[..., 1]
        )
        steps = torch.stack((step_x, step_y), dim=-1)
        return Prediction(
            mean=(last + mu.cumsum(dim=2)) * present,
            samples=(last + steps.cumsum(dim=3)) * present,
            mu=mu * present,
            sigma=sigma * present,
            rho=rho * present[..., 0],
        )

    def _check_lengths(self, scenes: Scenes) -> None:
        if (scenes.obs_len, scenes.fut_len) != (self.config.obs_len, self.config.pred_len):
            raise ValueError(
                f"SocialSTGCNN: scenes have To={scenes.obs_len}, Tf={scenes.fut_len}; "
                f"ModelConfig has obs_len={self.config.obs_len}, pred_len={self.config.pred_len}"
            )


def _masked(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    return x if mask is None else x * mask
