"""Social-STGCNN, the paper's base predictor, batched over padded scenes with agent masks.

One forward pass computes, for every scene of a padded batch, exactly the function the
reference computes with one scene per forward pass (train and eval mode): padded agents are
zeroed before every operation that mixes agents, the graph kernel is built over present agents
only, and each BatchNorm normalises over one scene's present agents and steps (``SceneNorm``).

Layouts: the ST-GCNN part works on [C, T, A, S] (channels first, scenes last) so that every
elementwise op and per-scene reduction runs over contiguous scenes; the TXP-CNN part works on
[S, T, C, A] for the 2-D convolutions, stored channels-last (oneDNN runs these tiny maps
faster so). On CPU, torch's kernels are slow on tensors whose innermost axis is a handful of
agents or channels, and on boolean tensors; masks here are float. A CPU step of these small
tensors is bound by its number of kernels and memory passes as much as by the convolutions'
arithmetic, so the TXP-CNN layers, the scene norms, PReLU and the loss run as hand-fused
autograd functions (``dgsm.fused``) and the ST-GCNN's channel mixes (2 to 15 inputs) stay fp32.

Two variants (``ModelConfig.variant``):
- ``paper``: the reference's function exactly: the last TXP-CNN feature maps go through one 3x3
  output convolution over the 5 Gaussian parameters, in world axes.
- ``cv-residual`` (the default of the online commands): the same ST-GCNN and TXP-CNN, then a
  per-agent head that sees the TXP-CNN features of the agent and its own observed
  displacements in its heading frame at a fixed scale (``motion_scale``), so the absolute
  speed reaches the network past the per-scene normalisation, which makes the paper's model
  blind to it. It predicts a Gaussian of each future position (not of each step's
  displacement, whose errors the paper's loss lets accumulate unchecked along the path): its
  mean is the constant-velocity position plus a residual, and the residual layer starts at
  zero, so an untrained model predicts exactly constant velocity. The mean residual and the
  (sigma, rho) come from separate output layers, and the Gaussian is expressed in the agent's
  heading frame (x along its recent motion), where along-track and cross-track spreads are
  what the head learns. Sampled paths draw one standard normal per path, so each is a
  coherent path whose marginals are the predicted Gaussians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from torch import nn

from dgsm import fused
from dgsm.data import FUT_LEN, OBS_LEN, Scenes

MODEL_VARIANTS = ("paper", "cv-residual")
"""``paper``: the reference's Social-STGCNN; ``cv-residual``: residual over constant velocity."""


@dataclass(frozen=True)
class ModelConfig:
    """Every tunable of the base model; defaults are the paper's (Table 3). The optimiser's
    settings live in ``dgsm.trainer.TrainConfig``."""

    obs_frames: int = OBS_LEN
    fut_frames: int = FUT_LEN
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
    variant: str = "paper"
    """One of MODEL_VARIANTS; the fields below apply to ``cv-residual`` only."""
    motion_scale: float = 1.0
    """Metres per step (0.1 s) that make one unit of the head's motion input: 1 m/step is
    10 m/s, so highway speeds enter as about 1-3."""
    head_hidden: int = 128
    """Width of the per-agent head's two hidden layers."""
    neighbours: int = 4
    """Nearest other agents (at the last observed frame) whose offset and relative velocity in
    the agent's heading frame the head sees; 0 for none."""
    neighbour_scale: float = 20.0
    """Metres that make one unit of a neighbour's offset."""
    position_scale: float = 0.0
    """Metres that make one unit of the agent's map position (world axes) and heading that the
    head sees, so it can learn where in a scenario's map motion changes; 0 leaves them out."""
    frame_steps: int = 4
    """The heading frame points along the displacement over the last this many steps."""
    frame_min_distance: float = 0.1
    """Below this displacement (m) over ``frame_steps`` the agent counts as standing and its
    frame is the world axes."""
    distance_weight: float = 1.0
    """Weight of the mean's distance to the truth (m, averaged like the NLL) in the loss: the
    NLL alone fits the mean to the easy agents first, whose small sigma weighs them most,
    and moves the average displacement error away from constant velocity early on."""
    initial_log_sigma: float = 0.0
    """log sigma (m) of every future position of an untrained head, along and across."""

    def __post_init__(self) -> None:
        if self.variant not in MODEL_VARIANTS:
            raise ValueError(
                f"ModelConfig.variant={self.variant!r} must be one of {', '.join(MODEL_VARIANTS)}"
            )
        for field in fields(self):
            value = getattr(self, field.name)
            if field.name in ("variant", "initial_log_sigma"):
                continue
            if field.name in ("neighbours", "position_scale"):
                if value < 0:
                    raise ValueError(f"ModelConfig.{field.name}={value} must be >= 0")
                continue
            if not isinstance(value, bool) and value <= 0:
                raise ValueError(f"ModelConfig.{field.name}={value} must be positive")
        if self.variant == "cv-residual" and self.frame_steps >= self.obs_frames:
            raise ValueError(
                f"ModelConfig.frame_steps={self.frame_steps} must be < obs_frames={self.obs_frames}"
            )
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
    """Predicted future of every agent: mean path, samples and spread, in metres, world axes.

    ``mean`` [S, A, Tf, 2] and ``samples`` [K, S, A, Tf, 2] are absolute positions; ``mu``
    [S, A, Tf, 2] is the mean path's displacement in each step; ``sigma`` [S, A, Tf, 2] and
    ``rho`` [S, A, Tf] are the marginal Gaussian of each future position. Padded agents hold
    zeros.
    """

    mean: torch.Tensor
    samples: torch.Tensor
    mu: torch.Tensor
    sigma: torch.Tensor
    rho: torch.Tensor

    @classmethod
    def of_paths(cls, mean: torch.Tensor, scenes: Scenes) -> Prediction:
        """A point prediction: the paths ``mean`` [S, A, Tf, 2] (absolute m) of ``scenes``'
        agents as the one sample, with no spread (``sigma`` and ``rho`` zero)."""
        mean = torch.as_tensor(mean, dtype=torch.float32, device=scenes.device)
        if mean.shape[:2] != scenes.obs.shape[:2] or mean.ndim != 4 or mean.shape[-1] != 2:
            raise ValueError(
                f"Prediction.of_paths: mean of shape {tuple(mean.shape)}, want "
                f"[{scenes.obs.shape[0]}, {scenes.obs.shape[1]}, Tf, 2]"
            )
        mean = torch.where(scenes.mask[:, :, None, None], mean, 0.0)
        mu = torch.diff(mean, dim=2, prepend=scenes.obs[:, :, -1:])
        return cls(mean, mean[None], mu, torch.zeros_like(mean), torch.zeros_like(mean[..., 0]))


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


def heading_frames(steps: torch.Tensor, config: ModelConfig) -> torch.Tensor:
    """Unit heading (cos, sin) [S, A, 2] of each agent from observed displacements [S, A, To, 2].

    The heading points along the displacement over the last ``config.frame_steps`` steps; an
    agent that moved less than ``config.frame_min_distance`` metres (standing, or padding) gets
    the world axes (1, 0).
    """
    recent = steps[:, :, -config.frame_steps :].sum(dim=2)
    length = torch.linalg.vector_norm(recent, dim=-1, keepdim=True)
    moving = length >= config.frame_min_distance
    world = torch.tensor([1.0, 0.0], dtype=steps.dtype, device=steps.device)
    return torch.where(moving, recent / length.clamp_min(config.frame_min_distance), world)


def to_frame(vectors: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """``vectors`` [S, A, T, 2] in world axes expressed in each agent's ``frame`` [S, A, 2]."""
    c, s = frame[:, :, None, 0], frame[:, :, None, 1]
    x, y = vectors[..., 0], vectors[..., 1]
    return torch.stack((c * x + s * y, c * y - s * x), dim=-1)


def from_frame(vectors: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """``vectors`` [..., S, A, T, 2] in each agent's ``frame`` [S, A, 2] back in world axes."""
    c, s = frame[:, :, None, 0], frame[:, :, None, 1]
    x, y = vectors[..., 0], vectors[..., 1]
    return torch.stack((c * x - s * y, s * x + c * y), dim=-1)


def world_spread(
    sigma: torch.Tensor, rho: torch.Tensor, frame: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """World-axis sigma [S, A, T, 2] (m) and rho [S, A, T] of Gaussians given in ``frame``."""
    c, s = frame[:, :, None, 0], frame[:, :, None, 1]
    a, b = sigma[..., 0], sigma[..., 1]
    cross = rho * a * b
    xx = c * c * a * a - 2 * c * s * cross + s * s * b * b
    yy = s * s * a * a + 2 * c * s * cross + c * c * b * b
    xy = c * s * (a * a - b * b) + (c * c - s * s) * cross
    sigma_x, sigma_y = xx.clamp_min(0).sqrt(), yy.clamp_min(0).sqrt()
    world_rho = (xy / (sigma_x * sigma_y).clamp_min(1e-12)).clamp(-1.0, 1.0)
    return torch.stack((sigma_x, sigma_y), dim=-1), world_rho


def _gaussian_draws(
    mu: torch.Tensor, sigma: torch.Tensor, rho: torch.Tensor, noise: torch.Tensor
) -> torch.Tensor:
    """Draws [K, ..., 2] of bivariate Gaussians from standard normal ``noise`` [K, ..., 2]."""
    x = mu[..., 0] + sigma[..., 0] * noise[..., 0]
    across = torch.sqrt(1 - rho * rho) * noise[..., 1]
    y = mu[..., 1] + sigma[..., 1] * (rho * noise[..., 0] + across)
    return torch.stack((x, y), dim=-1)


def _accumulated_spread(
    sigma: torch.Tensor, rho: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """sigma [S, A, T, 2] and rho [S, A, T] of the positions reached by summing independent
    Gaussian steps of spread ``sigma``, ``rho`` (the paper's sampling)."""
    variance = (sigma * sigma).cumsum(dim=2)
    covariance = (rho * sigma[..., 0] * sigma[..., 1]).cumsum(dim=2)
    spread = variance.sqrt()
    return spread, covariance / (spread[..., 0] * spread[..., 1])


def bivariate_nll(params: torch.Tensor, target: torch.Tensor, floor: float) -> torch.Tensor:
    """-log max(p, floor) of ``target`` [..., 2] under raw Gaussian ``params`` [..., 5], [...].

    sigma = exp(params[2:4]) and rho = tanh(params[4]) as in the reference. The density is
    evaluated in log space (log sigma is the raw output, ``dgsm.fused.bivariate_terms``), which
    equals -log max(p, floor) but does not underflow where p is tiny yet above the floor.
    """
    channels = params.movedim(-1, 0).contiguous()
    log_p = fused.bivariate_terms(channels, target.movedim(-1, 0).contiguous())[0]
    return -torch.clamp_min(log_p, math.log(floor))


scene_nll = fused.scene_nll
"""Loss per scene [S] of raw Gaussian ``params`` [S, A, Tf, 5] for ``target`` [S, A, Tf, 2]
under ``mask`` [S, A] (``dgsm.fused.scene_nll``)."""


class PReLU(nn.PReLU):
    """torch's PReLU (one slope), computed by ``dgsm.fused.prelu`` for a faster backward."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """max(0, x) + slope * min(0, x), elementwise."""
        return fused.prelu(x, self.weight)


def _broadcast(vector: torch.Tensor) -> torch.Tensor:
    return vector.view(-1, 1, 1, 1)


class SceneMask:
    """The present agents of a padded batch as the scene norms use them, computed once a pass:
    ``mask`` [1, 1, A, S] float, ``count`` [1, 1, 1, S] (present agents x steps) and, per
    momentum, the weights that advance running statistics as if the scenes came one by one."""

    def __init__(self, mask: torch.Tensor, steps: int) -> None:
        self.mask = mask
        self.count = mask.sum(dim=2, keepdim=True) * steps
        self._weights: dict[float, tuple[torch.Tensor, torch.Tensor, float]] = {}

    def running_weights(self, momentum: float) -> tuple[torch.Tensor, torch.Tensor, float]:
        """Weights [S] of each scene's mean and of its biased variance (with Bessel's
        correction folded in) in the running statistics, and the decay of the old ones."""
        if momentum not in self._weights:
            n_scenes = self.mask.shape[-1]
            keep = 1 - momentum
            ages = torch.arange(n_scenes - 1, -1, -1, device=self.mask.device)
            weights = momentum * keep ** ages.to(self.mask.dtype)
            count = self.count.flatten()
            unbiased = weights * (count / (count - 1).clamp(min=1))
            self._weights[momentum] = (weights, unbiased, keep**n_scenes)
        return self._weights[momentum]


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

    def forward(self, x: torch.Tensor, mask: SceneMask | None) -> torch.Tensor:
        """Normalised ``x`` [C, T, A, S]; ``mask`` the batch's ``SceneMask``, or None for one
        scene. Computed in fp32 whatever ``x`` is: with its statistics
        in bf16 (and the output layer, which ``forward`` keeps in fp32 too) bf16 training's
        held-out NLL was 2.4 % off fp32's (``bench train``'s ``bf16_val_nll_rel_diff``), 0.8 %
        with both in fp32."""
        x = x.float()
        scene_stats = self.scene_stats()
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
        out, mean, var = fused.scene_norm(
            x, mask.mask, mask.count, self.weight, self.bias, self.eps
        )
        self.advance(mean, var, mask)
        return out

    def scene_stats(self) -> bool:
        """Whether this pass normalises by each scene's own statistics."""
        return self.training or self.scene_at_inference

    @torch.no_grad()
    def advance(self, mean: torch.Tensor, var: torch.Tensor, mask: SceneMask) -> None:
        """In train mode, advance the running statistics by the scenes' means and biased
        variances [C, 1, 1, S] as if the scenes had passed one by one."""
        if not self.training:
            return
        weights, unbiased, decay = mask.running_weights(self.momentum)
        self.running_mean.mul_(decay).addmv_(mean.view(mean.shape[0], -1), weights)
        self.running_var.mul_(decay).addmv_(var.view(var.shape[0], -1), unbiased)


LOG_SIGMA_BOUND = 6.0
"""|log sigma| of the cv-residual head stays below this (sigma in 2.5 mm .. 400 m)."""
RAW_RHO_BOUND = 3.0
"""|raw rho| of the cv-residual head stays below this (|rho| <= tanh 3 = 0.995), so the
density never degenerates onto a line, where the NLL and its gradient overflow."""


def _soft_bound(x: torch.Tensor, bound: torch.Tensor) -> torch.Tensor:
    """``bound * tanh(x / bound)``: x near zero, smoothly limited to (-bound, bound)."""
    return bound * torch.tanh(x / bound)


class ResidualHead(nn.Module):
    """Per-agent head of ``cv-residual``: Gaussian of each future position in the heading frame.

    Input per agent: its TXP-CNN features and its observed displacements in its heading frame
    divided by ``motion_scale``. The mean of the position t steps ahead, relative to the last
    observed one, is t times the last observed displacement (constant velocity) plus a residual
    from ``mean``; ``spread`` gives log sigma along and across the heading and the raw rho.
    Both output layers start with zero weights, so an untrained head predicts constant
    velocity with sigma exp(initial_log_sigma) and rho 0.
    """

    def __init__(self, context_size: int, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.steps, self.scale = config.fut_frames, config.motion_scale
        width = config.head_hidden
        inputs = context_size + 2 * config.obs_frames + 5 * config.neighbours
        inputs += 4 if config.position_scale else 0
        self.hidden = nn.Sequential(
            nn.Linear(inputs, width),
            PReLU(init=config.prelu_init),
            nn.Linear(width, width),
            PReLU(init=config.prelu_init),
        )
        self.mean = nn.Linear(width, 2 * config.fut_frames)
        self.spread = nn.Linear(width, 3 * config.fut_frames)
        with torch.no_grad():
            for layer in (self.mean, self.spread):
                layer.weight.zero_()
            self.mean.bias.zero_()
            initial = torch.tensor([config.initial_log_sigma] * 2 + [0.0])
            self.spread.bias.copy_(initial.repeat(config.fut_frames))
        self.register_buffer("bounds", torch.tensor([LOG_SIGMA_BOUND] * 2 + [RAW_RHO_BOUND]))

    def forward(
        self,
        context: torch.Tensor,
        steps: torch.Tensor,
        last: torch.Tensor,
        mask: torch.Tensor | None,
    ) -> torch.Tensor:
        """Raw Gaussian parameters [S, A, Tf, 5] of the future positions relative to the last
        observed one, in the heading frame.

        ``context`` [S, A, F] from the TXP-CNN, ``steps`` [S, A, To, 2] observed displacements
        (m per step, world axes), ``last`` [S, A, 2] last observed positions (m), ``mask``
        [S, A] (None: every agent present).
        """
        cfg = self.config
        n_scenes, n_agents = context.shape[:2]
        frame = heading_frames(steps, cfg)
        local_steps = to_frame(steps, frame)
        parts = [context, local_steps.flatten(2) / self.scale]
        if cfg.neighbours:
            parts.append(self._neighbours(steps[:, :, -1], last, frame, mask))
        if cfg.position_scale:
            parts += [last / cfg.position_scale, frame]
        h = self.hidden(torch.cat(parts, dim=-1))
        residual = self.mean(h).view(n_scenes, n_agents, self.steps, 2)
        ahead = torch.arange(1, self.steps + 1, dtype=h.dtype, device=h.device)[:, None]
        mu = local_steps[:, :, -1:] * ahead + residual
        spread = self.spread(h).view(n_scenes, n_agents, self.steps, 3)
        return torch.cat([mu, _soft_bound(spread, self.bounds)], dim=-1)

    def _neighbours(
        self, velocity: torch.Tensor, last: torch.Tensor, frame: torch.Tensor, mask
    ) -> torch.Tensor:
        """[S, A, 5 K]: offset / neighbour_scale, relative velocity / motion_scale (heading
        frame) and a presence flag of each agent's K nearest present others, nearest first."""
        cfg = self.config
        n_scenes, n_agents = last.shape[:2]
        present = (
            torch.ones(n_scenes, n_agents, dtype=torch.bool, device=last.device)
            if mask is None
            else mask
        )
        gap = torch.cdist(last, last)
        other = present[:, None, :] & ~torch.eye(n_agents, dtype=torch.bool, device=last.device)
        gap = torch.where(other, gap, math.inf)
        k = min(cfg.neighbours, n_agents)
        distance, index = gap.topk(k, dim=-1, largest=False)
        found = torch.isfinite(distance)
        gather = index[..., None].expand(-1, -1, -1, 2)
        offset = last[:, None].expand(-1, n_agents, -1, -1).gather(2, gather) - last[:, :, None]
        relative = velocity[:, None].expand(-1, n_agents, -1, -1).gather(2, gather)
        relative = relative - velocity[:, :, None]
        local = to_frame(torch.cat([offset, relative], dim=2), frame)
        offset, relative = local[:, :, :k], local[:, :, k:]
        flag = found.to(last.dtype)[..., None]
        features = torch.cat(
            [offset / cfg.neighbour_scale * flag, relative / self.scale * flag, flag], dim=-1
        )
        if k < cfg.neighbours:
            features = F.pad(features, (0, 0, 0, cfg.neighbours - k))
        return features.flatten(2)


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
        self, x: torch.Tensor, kernel: torch.Tensor, mask: SceneMask | None
    ) -> torch.Tensor:
        """Features [C_out, T, A, S] from ``x`` [C_in, T, A, S] and ``kernel`` [T, A, A, S]."""
        if isinstance(mask, SceneMask) and self.norm_in.scene_stats():
            return self._fused(x, kernel, mask)
        residual = (
            x
            if self.residual_conv is None
            else self.residual_norm(
                fused.channel_linear(self.residual_conv.weight, x, self.residual_conv.bias), mask
            )
        )
        h = fused.graph_product(x, kernel, self.graph_conv.weight, self.graph_conv.bias)[0]
        h = self.prelu_in(self.norm_in(h, mask))
        h = fused.channel_linear(
            self.temporal_conv.weight, fused.stacked_steps(h, self.taps), self.temporal_conv.bias
        )
        return self.prelu_out(self.norm_out(h, mask) + residual)

    def _fused(self, x: torch.Tensor, kernel: torch.Tensor, mask: SceneMask) -> torch.Tensor:
        """The same block with scene statistics as one hand-fused autograd node."""
        residual = (None,) * 4
        norms = [self.norm_in, self.norm_out]
        if self.residual_conv is not None:
            conv, norm = self.residual_conv, self.residual_norm
            residual = (conv.weight, conv.bias, norm.weight, norm.bias)
            norms.append(norm)
        weights = (
            *residual,
            self.graph_conv.weight,
            self.graph_conv.bias,
            self.norm_in.weight,
            self.norm_in.bias,
            self.prelu_in.weight,
            self.temporal_conv.weight,
            self.temporal_conv.bias,
            self.norm_out.weight,
            self.norm_out.bias,
            self.prelu_out.weight,
        )
        out, *stats = fused.stgcn_block(
            x, kernel, mask.mask, mask.count, self.norm_in.eps, self.taps, weights
        )
        for i, norm in enumerate(norms):
            norm.advance(stats[2 * i], stats[2 * i + 1], mask)
        return out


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
                    cfg.obs_frames if i == 0 else cfg.fut_frames,
                    cfg.fut_frames,
                    cfg.kernel_size,
                    padding=padding,
                )
                for i in range(cfg.n_txpcnn)
            )
            self.txp_prelus = nn.ModuleList(PReLU(init=cfg.prelu_init) for _ in range(cfg.n_txpcnn))
            self.txp_output = None
            self.head = None
            if cfg.variant == "paper":
                self.txp_output = nn.Conv2d(
                    cfg.fut_frames, cfg.fut_frames, cfg.kernel_size, padding=padding
                )
            else:
                self.head = ResidualHead(cfg.fut_frames * cfg.output_size, cfg)
        for conv in (*self.txpcnns, self.txp_output):
            if conv is not None:
                conv.to(memory_format=torch.channels_last)
        self.to(device)

    @property
    def device(self) -> torch.device:
        """The device the parameters live on."""
        return self.txpcnns[0].weight.device

    def forward(
        self,
        features: torch.Tensor,
        kernel: torch.Tensor,
        mask: torch.Tensor | None = None,
        last_positions: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Raw Gaussian parameters [S, A, Tf, 5] of each agent's future step displacements.

        ``features`` [2, To, A, S] and ``kernel`` [To, A, A, S] from ``model_inputs``, ``mask``
        [S, A] bool. With ``mask=None`` the input must be one unpadded scene, run with torch's
        BatchNorm exactly as the reference does. ``paper`` gives them in world axes;
        ``cv-residual`` (which needs ``last_positions`` [S, A, 2], the last observed positions
        in m) gives each future position relative to the last observed one, in each agent's
        heading frame (``output_frame``).
        """
        n_scenes, n_agents = features.shape[-1], features.shape[-2]
        if mask is None:
            if n_scenes != 1:
                raise ValueError(f"SocialSTGCNN.forward: mask=None runs one scene, got {n_scenes}")
            norm_mask = None
            padded = False
        else:
            norm_mask = SceneMask(mask.T.to(features.dtype)[None, None], features.shape[1])
            padded = not bool(mask.all())
        x = features
        with _full_precision(x):  # channel mixes of 2-15 inputs: bf16 would only add casts
            for block in self.stgcns:
                x = block(x, kernel, norm_mask)
        if padded:
            x = x * norm_mask.mask
        x = x.permute(3, 1, 0, 2).to(_compute_dtype(x), memory_format=torch.channels_last)
        txp_mask = None
        if padded:
            txp_shape = (n_scenes, self.config.fut_frames, x.shape[2], n_agents)
            txp_mask = mask[:, None, None, :].to(x.dtype).expand(txp_shape)
            txp_mask = txp_mask.contiguous(memory_format=torch.channels_last)
        for i, (conv, prelu) in enumerate(zip(self.txpcnns, self.txp_prelus, strict=True)):
            x = fused.txp_layer(x, conv, prelu.weight, txp_mask, residual=i > 0)
        if self.head is None:
            with _full_precision(x):  # the Gaussian's parameters in fp32 (dgsm.precision)
                return self.txp_output(x.float()).permute(0, 3, 1, 2)
        context = x.permute(0, 3, 1, 2).reshape(n_scenes, n_agents, -1)
        if last_positions is None:
            raise ValueError("SocialSTGCNN.forward: cv-residual needs last_positions")
        with _full_precision(context):
            steps = features.permute(3, 2, 1, 0)
            return self.head(context.float(), steps, last_positions, mask)

    def gaussian(self, scenes: Scenes) -> torch.Tensor:
        """Raw Gaussian parameters [S, A, Tf, 5] for every agent and future step of ``scenes``,
        in the axes ``output_frame`` gives."""
        self._check_lengths(scenes)
        scenes = scenes.to(self.device)
        features, kernel = model_inputs(scenes)
        # fp32 out, whatever the matrix products ran in (dgsm.precision): the NLL stays fp32
        return self(features, kernel, scenes.mask, scenes.obs[:, :, -1]).float()

    def output_frame(self, scenes: Scenes) -> torch.Tensor | None:
        """Each agent's heading frame [S, A, 2] the Gaussian is given in; None for world axes."""
        if self.head is None:
            return None
        return heading_frames(observed_displacements(scenes.to(self.device)), self.config)

    def scene_losses(self, scenes: Scenes) -> torch.Tensor:
        """Loss per scene [S]: NLL averaged over its future steps and present agents, of each
        step's displacement (``paper``) or each future position (``cv-residual``)."""
        scenes = scenes.to(self.device)
        frame = self.output_frame(scenes)
        if frame is None:
            target = future_displacements(scenes)
        else:
            target = to_frame(scenes.fut - scenes.obs[:, :, -1:], frame)
        weight = 0.0 if frame is None else self.config.distance_weight
        return scene_nll(
            self.gaussian(scenes), target, scenes.mask, self.config.probability_floor, weight
        )

    def loss(self, scenes: Scenes) -> torch.Tensor:
        """Training loss: the mean of the per-scene losses (equals scenes one by one, averaged)."""
        return self.scene_losses(scenes).mean()

    def sample(self, scenes: Scenes, k: int, generator: torch.Generator) -> Prediction:
        """``predict`` with ``k`` paths drawn from ``generator`` (the evaluation's call)."""
        return self.predict(scenes, k, generator=generator)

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
        frame = self.output_frame(scenes)
        if frame is None:
            shape = (k, *mu.shape)
            noise = torch.randn(shape, generator=generator, device=self.device, dtype=mu.dtype)
            offsets = mu.cumsum(dim=2)
            sample_offsets = _gaussian_draws(mu, sigma, rho, noise).cumsum(dim=3)
            sigma, rho = _accumulated_spread(sigma, rho)
        else:
            shape = (k, *mu.shape[:2], 1, 2)
            noise = torch.randn(shape, generator=generator, device=self.device, dtype=mu.dtype)
            offsets = from_frame(mu, frame)
            sample_offsets = from_frame(_gaussian_draws(mu, sigma, rho, noise), frame)
            sigma, rho = world_spread(sigma, rho, frame)
        mean = last + offsets
        return Prediction(
            mean=mean * present,
            samples=(last + sample_offsets) * present,
            mu=torch.diff(mean, dim=2, prepend=last) * present,
            sigma=sigma * present,
            rho=rho * present[..., 0],
        )

    def _check_lengths(self, scenes: Scenes) -> None:
        if (scenes.obs_frames, scenes.fut_frames) != (
            self.config.obs_frames,
            self.config.fut_frames,
        ):
            raise ValueError(
                f"SocialSTGCNN: scenes have To={scenes.obs_frames}, Tf={scenes.fut_frames}; "
                f"ModelConfig has obs_frames={self.config.obs_frames}, "
                f"fut_frames={self.config.fut_frames}"
            )


def _full_precision(x: torch.Tensor):
    """Autocast off on ``x``'s device for the block: its layers run in fp32."""
    return torch.autocast(x.device.type, enabled=False)


def _compute_dtype(x: torch.Tensor) -> torch.dtype:
    """The dtype matrix products run in on ``x``'s device: autocast's where it is on."""
    kind = x.device.type
    return torch.get_autocast_dtype(kind) if torch.is_autocast_enabled(kind) else x.dtype
