"""Traffic divergence (paper, Sec. III-B): condition features, MDN, Monte-Carlo CKLD, weighted CKLD.

A scenario's spatiotemporal dependency is the conditional density p(Y | X_cond) of a target's
future Y given X_cond = [target history X_0, k Laplacian eigenvectors over its N nearest
vehicles]. Every agent complete over a window (in its mask and finite in every frame) is a
target once, so a window of 16 agents gives up to 16 cases and the traffic, not only the ego
(agent 0 of a simulated window), defines the density. Each scenario's p is a mixture of
diagonal Gaussians predicted by a mixture density network (MDN); CKLD(p1 || p2) is the
Monte-Carlo KL divergence averaged over the conditions of scenario 1, and the weighted CKLD of
the current scenario c and a past one r is ``w_c CKLD(p_c || p_r) + w_r CKLD(p_r || p_c)``
with w_c > w_r (the current one highlighted).

Choices the paper leaves open (defaults in DivergenceConfig):
- history and future are taken every ``history_stride`` / ``future_stride`` frames (10 Hz to
  5 Hz, as in the reference code), relative to the target's last observed position, without
  rotation; the origin point itself (always zero) is left out of X_0;
- the Laplacian distances are averaged over the same history points, decay lambda per point,
  the most recent point weighted 1; vehicles missing from the N nearest sit at
  ``missing_distance`` metres from every other vehicle;
- nodes are ordered target first, then by distance to it at the last observed frame, so the
  set of cases does not depend on the order of agents in the input; the k eigenvectors are those
  of the k largest eigenvalues (largest first), each signed so that its largest-magnitude
  component (the first such node on ties) is positive. Where eigenvalues coincide (a target
  without neighbours, several missing vehicles) the eigenvectors within that eigenspace are
  those LAPACK returns: deterministic for the same input, but any basis is as valid;
- w_c = 0.6, w_r = 0.4 (the paper gives no values, only w_c > w_r);
- the MDN works on standardised X and Y (statistics of its own training cases) and reports
  densities in metres, so two scenarios' MDNs are compared in the same units.
- a scenario with more than ``max_cases`` cases uses a seeded uniform subsample of them (MDN
  fitting costs time linear in the cases);
- a past scenario's fitted MDN is kept by an EstimateCache and refitted only when its cases
  change, with a seed derived from those cases, so caching never changes a result;
- error bars: each scenario's density is fitted ``repeats`` times, each MDN on a bootstrap
  resample of the cases outside its own held-out tenth, with its own seed; repeat r of one
  scenario meets repeat r of another, and every CKLD is reported as the mean over the repeats
  with the central ``interval`` (90 %) of them;
- each MDN stops early on its held-out NLL, not before ``min_epochs`` (the state of the best
  epoch is kept); one that has not stopped by ``epochs`` has not converged, and its scenario's
  CKLDs count as unreliable;
- all MDNs of a measurement train together as one stack (batched matrix products, a fused loss
  with a hand-written backward, a stacked Adam), each on its own minibatches: a model's result
  does not depend on the others in the stack.
Below ``min_cases`` cases (Appendix B: about 6,000), or with an MDN that did not converge, the
CKLD is unreliable: a DivergenceWarning is issued and the result is flagged (with the reason) so
that callers fall back to equal memory allocation.
"""

from __future__ import annotations

import hashlib
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch.nn import functional as F

from dgsm import seeds
from dgsm.errors import DgsmError
from dgsm.seeds import derived_seed


class DivergenceWarning(UserWarning):
    """A CKLD was computed from fewer cases than DivergenceConfig.min_cases: do not trust it."""


@dataclass(frozen=True)
class DivergenceConfig:
    """Tunables of the divergence measure; paper values where the paper gives them."""

    obs_frames: int = 20
    """Observed frames per window (To, 2 s at 10 Hz)."""
    fut_frames: int = 40
    """Future frames per window (Tf, 4 s at 10 Hz)."""
    n_vehicles: int = 5
    """N: nearest vehicles in the Laplacian, the target included (paper: 5)."""
    n_eigenvectors: int = 3
    """k: eigenvectors of the largest eigenvalues in the condition (paper: 3)."""
    decay: float = 0.9
    """lambda: weight decay per history point of the Laplacian distances."""
    missing_distance: float = 10.0
    """Distance in metres assigned to a vehicle missing from the N nearest."""
    history_stride: int = 2
    """Frames between history points (2: 10 Hz to 5 Hz)."""
    future_stride: int = 2
    """Frames between future points (2: 40 frames to 20 points)."""
    n_components: int = 20
    """Gaussians in each MDN mixture (paper: 20)."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the MDN (tanh), as in the reference code."""
    min_scale: float = 1e-3
    """Floor of each Gaussian's standard deviation, in standardised units."""
    learning_rate: float = 1e-2
    """Adam learning rate of the MDN's first epoch (the reference used 4e-4 with batches of
    4,096). Against 5e-3 on ``python -m bench divergence``'s 4-scenario matrix, 1e-2 gave
    held-out NLLs 3.6-5.7 nats lower on three scenarios (the same on the fourth) in 15 % less
    time."""
    lr_decay: float = 0.9
    """Factor on the MDN's learning rate after each epoch: late epochs settle instead of
    jumping around the held-out optimum, so early stopping finds it."""
    batch_size: int = 256
    """MDN training cases per optimiser step."""
    epochs: int = 100
    """Most MDN training epochs; early stopping on the held-out cases ends a fit sooner."""
    min_epochs: int = 20
    """Fewest MDN epochs (at most ``epochs``) before early stopping may end a fit: at the first
    epochs' learning rates the held-out NLL can stall for ``patience`` epochs. One of the 12 MDNs
    of the benchmark's 4-scenario matrix (``sumo:intersection``) stopped with its best at epoch 9
    where its repeats went on to epochs 65-70; held to 20 epochs it went on to epoch 23 and its
    scenario's mean held-out NLL fell from -9.8 to -21.4 nats."""
    patience: int = 5
    """Epochs without a held-out improvement after which an MDN stops (and counts as converged)."""
    min_improvement: float = 0.05
    """Least decrease of the held-out NLL (nats per case) that counts as an improvement."""
    holdout_fraction: float = 0.1
    """Share of a scenario's cases each MDN holds out for early stopping and its held-out NLL."""
    repeats: int = 3
    """MDN fits per scenario, each on a bootstrap resample of its cases with its own seed: the
    spread of a CKLD over them is its error bar (1: one fit on the cases themselves)."""
    interval: float = 0.9
    """Central share of the repeats a reported interval holds."""
    mc_tolerance: float = 0.05
    """Largest relative change of a weighted CKLD between half and all of its Monte-Carlo draws
    that counts as converged in the draws."""
    n_mc: int = 64
    """Monte-Carlo samples of Y per condition (the reference drew 20,480 per condition): over
    6,000 conditions doubling them moves a weighted CKLD by about 1e-3 relative (``python -m
    bench divergence``, ``mc_convergence``)."""
    mc_chunk: int = 512
    """Conditions per Monte-Carlo pass: bounds memory (~250 MB at 512 with 3 repeats); changes
    only the draws."""
    weight_current: float = 0.6
    """w_c of the weighted CKLD; w_r = 1 - w_c."""
    min_cases: int = 6000
    """Fewest cases per scenario for a reliable CKLD (paper, Appendix B)."""
    max_cases: int = 10_000
    """Most cases per scenario: more are subsampled (seeded, uniform). MDN fitting and the
    Monte-Carlo CKLD cost time linear in the cases: at 10,000 a weighted CKLD of two scenarios
    stays within ``python -m bench divergence``'s 120 s on 2 CPU cores (10,000 windows of 16
    agents give up to 160,000 cases)."""
    case_chunk: int = 8192
    """Cases built per pass of build_cases: bounds memory (~50 MB at 8192 with 16 agents per
    window); changes no result."""

    def __post_init__(self) -> None:
        positive_ints = (
            "obs_frames",
            "fut_frames",
            "n_vehicles",
            "n_eigenvectors",
            "history_stride",
            "future_stride",
            "n_components",
            "batch_size",
            "epochs",
            "min_epochs",
            "patience",
            "repeats",
            "n_mc",
            "mc_chunk",
            "max_cases",
            "case_chunk",
        )
        for name in positive_ints:
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise DgsmError(f"DivergenceConfig.{name}={value} must be an integer >= 1")
        if self.obs_frames < 2:
            raise DgsmError(f"DivergenceConfig.obs_frames={self.obs_frames} must be >= 2")
        if self.n_eigenvectors > self.n_vehicles:
            raise DgsmError(
                f"DivergenceConfig.n_eigenvectors={self.n_eigenvectors} must be <= "
                f"n_vehicles={self.n_vehicles}"
            )
        if self.history_stride >= self.obs_frames or self.future_stride > self.fut_frames:
            raise DgsmError(
                "DivergenceConfig: history_stride must be < obs_frames and future_stride <= "
                "fut_frames"
            )
        if not 0 < self.decay <= 1:
            raise DgsmError(f"DivergenceConfig.decay={self.decay} must be in (0, 1]")
        for name in ("missing_distance", "min_scale", "learning_rate"):
            if not getattr(self, name) > 0:
                raise DgsmError(f"DivergenceConfig.{name}={getattr(self, name)} must be > 0")
        if not 0 < self.holdout_fraction <= 0.5:
            raise DgsmError(
                f"DivergenceConfig.holdout_fraction={self.holdout_fraction} must be in (0, 0.5]"
            )
        if not 0 < self.lr_decay <= 1:
            raise DgsmError(f"DivergenceConfig.lr_decay={self.lr_decay} must be in (0, 1]")
        if not 0 < self.interval < 1:
            raise DgsmError(f"DivergenceConfig.interval={self.interval} must be in (0, 1)")
        if not self.min_improvement >= 0:
            raise DgsmError(f"DivergenceConfig.min_improvement={self.min_improvement} must be >= 0")
        if not self.mc_tolerance > 0:
            raise DgsmError(f"DivergenceConfig.mc_tolerance={self.mc_tolerance} must be > 0")
        if not 0 <= self.weight_current <= 1:
            raise DgsmError(
                f"DivergenceConfig.weight_current={self.weight_current} must be in [0, 1]"
            )
        if any(int(h) != h or h < 1 for h in self.hidden_sizes):
            raise DgsmError(f"DivergenceConfig.hidden_sizes={self.hidden_sizes} must be >= 1")
        if int(self.min_cases) != self.min_cases or self.min_cases < 0:
            raise DgsmError(f"DivergenceConfig.min_cases={self.min_cases} must be >= 0")
        if self.max_cases < 2:
            raise DgsmError(f"DivergenceConfig.max_cases={self.max_cases} must be >= 2")
        if self.min_cases > self.max_cases:
            raise DgsmError(
                f"min cases {self.min_cases} exceeds DivergenceConfig.max_cases="
                f"{self.max_cases}, the most cases a scenario's MDN uses: no CKLD could be reliable"
            )

    def for_windows(self, obs_frames: int, fut_frames: int) -> DivergenceConfig:
        """This config for windows of ``obs_frames`` observed and ``fut_frames`` future frames: the
        one way a learner's divergence config meets its data."""
        return replace(self, obs_frames=obs_frames, fut_frames=fut_frames)

    @property
    def weight_past(self) -> float:
        """w_r = 1 - w_c."""
        return 1.0 - self.weight_current

    def weigh(
        self, to_past: float | np.ndarray, from_past: float | np.ndarray
    ) -> float | np.ndarray:
        """Weighted CKLD w_c CKLD(p_c || p_r) + w_r CKLD(p_r || p_c), in nats."""
        return self.weight_current * to_past + self.weight_past * from_past

    @property
    def history_frames(self) -> list[int]:
        """Frame indices of the history points, oldest first, the last observed frame last."""
        return list(range(self.obs_frames - 1, -1, -self.history_stride))[::-1]

    @property
    def future_frames(self) -> list[int]:
        """Frame indices of the future points (after the last observed frame)."""
        last = self.obs_frames - 1
        return list(
            range(last + self.future_stride, self.obs_frames + self.fut_frames, self.future_stride)
        )

    @property
    def condition_size(self) -> int:
        """Length of X_cond: 2 per history point before the last, plus k * N eigenvector entries."""
        return 2 * (len(self.history_frames) - 1) + self.n_eigenvectors * self.n_vehicles

    @property
    def future_size(self) -> int:
        """Length of Y: 2 per future point."""
        return 2 * len(self.future_frames)


@dataclass(eq=False)
class DivergenceCases:
    """Cases of one scenario: conditions [n, Dx] and futures [n, Dy] (metres, relative)."""

    condition: torch.Tensor
    future: torch.Tensor

    def __post_init__(self) -> None:
        self.condition = torch.as_tensor(self.condition, dtype=torch.float32)
        self.future = torch.as_tensor(self.future, dtype=torch.float32)
        if (
            self.condition.ndim != 2
            or self.future.ndim != 2
            or len(self.condition) != len(self.future)
        ):
            raise DgsmError(
                f"DivergenceCases: want condition [n, Dx] and future [n, Dy], got "
                f"{tuple(self.condition.shape)} and {tuple(self.future.shape)}"
            )

    def __len__(self) -> int:
        return len(self.condition)

    def as_arrays(self) -> dict[str, np.ndarray]:
        """The cases as numpy arrays (for ScenarioRepository)."""
        return {"condition": self.condition.numpy(), "future": self.future.numpy()}


def _laplacian_eigenvectors(
    history: torch.Tensor, present: torch.Tensor, config: DivergenceConfig
) -> torch.Tensor:
    """Sign-fixed eigenvectors [S, k, N] of L = D - A for history [S, N, P, 2] (newest last)."""
    n_points = history.shape[2]
    weights = config.decay ** torch.arange(n_points - 1, -1, -1, dtype=torch.float64)
    weights = weights / weights.sum()
    gaps = torch.linalg.vector_norm(history[:, :, None] - history[:, None, :], dim=-1)
    distance = (gaps * weights).sum(-1)
    pair = present[:, :, None] & present[:, None, :]
    distance = torch.where(pair, distance, config.missing_distance)
    adjacency = torch.exp(-distance)
    laplacian = torch.diag_embed(adjacency.sum(-1)) - adjacency
    # numpy's eigh copies each matrix into one work buffer before LAPACK sees it: MKL's, behind
    # torch.linalg.eigh, takes other code paths for other memory alignments, so a matrix's
    # eigenvectors there would depend on its place in the batch (on the chunk size).
    vectors = torch.from_numpy(np.linalg.eigh(laplacian.cpu().numpy())[1])
    top = vectors[:, :, -config.n_eigenvectors :].flip(-1).transpose(1, 2)
    magnitude = top.abs()
    is_largest = magnitude >= magnitude.amax(-1, keepdim=True) - 1e-9
    first_largest = is_largest.to(torch.int8).argmax(-1, keepdim=True)
    sign = torch.where(top.gather(-1, first_largest) < 0, -1.0, 1.0).to(top.dtype)
    return top * sign


def build_cases(
    positions: np.ndarray | torch.Tensor,
    mask: np.ndarray | torch.Tensor,
    config: DivergenceConfig | None = None,
    seed: int = 0,
) -> DivergenceCases:
    """X_cond [n, Dx] and Y [n, Dy] (metres): one case per complete agent of windows [S, A, T, 2].

    An agent is a target when it is in ``mask`` and finite in every frame of the window; its
    case is the single-target construction with it as agent 0 (its history and future relative
    to its last observed position, the Laplacian over it and its N - 1 nearest usable
    neighbours). Neighbours count only if present and finite over the history points. Cases
    come in (window, agent) order; above ``config.max_cases`` a uniform subsample drawn with
    ``seed`` is kept (the same input and seed give the same cases).
    """
    config = config or DivergenceConfig()
    windows = torch.as_tensor(positions)
    present = torch.as_tensor(mask).to(torch.bool)
    frames = config.obs_frames + config.fut_frames
    if windows.ndim != 4 or windows.shape[2] != frames or windows.shape[3] != 2:
        raise DgsmError(
            f"build_cases: positions has shape {tuple(windows.shape)}, want [S, A, {frames}, 2]"
        )
    if present.shape != windows.shape[:2] or present.shape[1] < 1:
        raise DgsmError(
            f"build_cases: mask has shape {tuple(present.shape)}, want {tuple(windows.shape[:2])}"
        )
    scene, target = (present & torch.isfinite(windows).all(-1).all(-1)).nonzero(as_tuple=True)
    if len(scene) > config.max_cases:
        pick = np.random.default_rng(seed).choice(len(scene), config.max_cases, replace=False)
        keep = torch.from_numpy(np.sort(pick))
        scene, target = scene[keep], target[keep]
    history = windows[:, :, config.history_frames]
    usable = present & torch.isfinite(history).all(-1).all(-1)
    if history.shape[1] < config.n_vehicles:
        pad = config.n_vehicles - history.shape[1]
        history = F.pad(history, (0, 0, 0, 0, 0, pad))
        usable = F.pad(usable, (0, pad))
    chunks = zip(scene.split(config.case_chunk), target.split(config.case_chunk), strict=True)
    parts = [_target_cases(windows, history, usable, s, t, config) for s, t in chunks]
    if not parts:
        return DivergenceCases(
            torch.zeros(0, config.condition_size), torch.zeros(0, config.future_size)
        )
    condition, future = (torch.cat(part) for part in zip(*parts, strict=True))
    return DivergenceCases(condition, future)


def _target_cases(
    windows: torch.Tensor,
    history: torch.Tensor,
    usable: torch.Tensor,
    scene: torch.Tensor,
    target: torch.Tensor,
    config: DivergenceConfig,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Conditions [P, Dx] and futures [P, Dy] (float32, metres) of the (scene, target) pairs.

    ``history`` [S, A', P_h, 2] holds every agent's history points (padded to N agents) and
    ``usable`` [S, A'] which of them may be neighbours.
    """
    pairs = torch.arange(len(scene))
    near_pool = history[scene].to(torch.float64)
    pool_usable = usable[scene]
    last = near_pool[:, :, -1]
    distance = torch.linalg.vector_norm(last - last[pairs, target][:, None], dim=-1)
    distance = torch.where(pool_usable, distance, math.inf)
    distance[pairs, target] = -1.0
    nearest = torch.sort(distance, dim=1, stable=True).indices[:, : config.n_vehicles]
    near_history = near_pool.gather(
        1, nearest[:, :, None, None].expand(-1, -1, *near_pool.shape[2:])
    )
    near_usable = pool_usable.gather(1, nearest)
    near_history = torch.where(near_usable[:, :, None, None], near_history, 0.0)
    eigenvectors = _laplacian_eigenvectors(near_history, near_usable, config)
    track = windows[scene, target].to(torch.float64)
    origin = track[:, config.obs_frames - 1]
    past = track[:, config.history_frames[:-1]] - origin[:, None]
    future = track[:, config.future_frames] - origin[:, None]
    condition = torch.cat([past.flatten(1), eigenvectors.flatten(1)], dim=1)
    return condition.to(torch.float32), future.flatten(1).to(torch.float32)


@dataclass(eq=False)
class GaussianMixture:
    """Mixtures of diagonal Gaussians, one per leading index (models, conditions): log weights
    [..., K], means and scales [..., K, D]."""

    log_weights: torch.Tensor
    means: torch.Tensor
    scales: torch.Tensor

    def log_prob_many(self, y: torch.Tensor) -> torch.Tensor:
        """log p(y) [..., m] (float64) in nats per unit^D of y, for points y [..., m, D].

        The squared Mahalanobis distance is expanded as y^2 . P - 2 y . (mu P) + mu^2 . P with
        P = 1 / scale^2 and evaluated with batched matrix products in float64, so no
        [..., m, K, D] tensor is formed and the expansion loses no precision.
        """
        lead, (m, dims) = y.shape[:-2], y.shape[-2:]
        k = self.log_weights.shape[-1]
        y = y.reshape(-1, m, dims).to(torch.float64)
        means = self.means.reshape(-1, k, dims).to(torch.float64)
        precision = self.scales.reshape(-1, k, dims).to(torch.float64).pow(-2)
        weighted_means = means * precision
        mahalanobis = (
            torch.bmm(y.square(), precision.transpose(1, 2))
            - 2.0 * torch.bmm(y, weighted_means.transpose(1, 2))
            + (means * weighted_means).sum(-1)[:, None]
        )
        log_norm = self._log_norm().reshape(-1, k).to(torch.float64)
        per_component = log_norm[:, None] - 0.5 * mahalanobis.clamp_min(0.0)
        log_weights = self.log_weights.reshape(-1, k).to(torch.float64)[:, None]
        return torch.logsumexp(log_weights + per_component, dim=-1).reshape(*lead, m)

    def _log_norm(self) -> torch.Tensor:
        """Log normalising constant of each component [..., K]."""
        dims = self.means.shape[-1]
        return -self.scales.log().sum(-1) - 0.5 * dims * math.log(2 * math.pi)

    def sample(self, m: int, generator: torch.Generator) -> torch.Tensor:
        """``m`` draws per mixture [..., m, D], same units as the means."""
        lead, (k, dims) = self.log_weights.shape[:-1], self.means.shape[-2:]
        component = torch.multinomial(
            self.log_weights.reshape(-1, k).exp(), m, replacement=True, generator=generator
        )
        index = component[:, :, None].expand(-1, m, dims)
        noise = torch.randn(
            component.shape[0], m, dims, generator=generator, dtype=self.means.dtype
        )
        means, scales = self.means.reshape(-1, k, dims), self.scales.reshape(-1, k, dims)
        return (means.gather(1, index) + scales.gather(1, index) * noise).reshape(*lead, m, dims)


def _head_parts(out: torch.Tensor, n_components: int) -> tuple[torch.Tensor, ...]:
    """An MDN head's output [..., K (1 + 2 D)] as (logits [..., K], means [..., K, D], log scales
    [..., K, D] before their floor at log(min_scale))."""
    k = n_components
    d = (out.shape[-1] // k - 1) // 2
    logits, means, log_scales = out.split([k, k * d, k * d], dim=-1)
    lead = out.shape[:-1]
    return logits, means.reshape(*lead, k, d), log_scales.reshape(*lead, k, d)


def _mixture(out: torch.Tensor, n_components: int, min_scale: float) -> GaussianMixture:
    """The mixture of an MDN head's output, in the units the head works in."""
    logits, means, log_scales = _head_parts(out, n_components)
    scales = log_scales.clamp_min(math.log(min_scale)).exp()
    return GaussianMixture(F.log_softmax(logits, dim=-1), means, scales)


_LOG_NEGLIGIBLE = -30.0
"""Components whose share of a density is below e^-30 (1e-13) count as zero in the MDN's loss
and its gradient: their exponentials would otherwise underflow to subnormal floats, on which
the CPU's arithmetic runs about ten times slower (the loss changes by less than 1e-11)."""


class _HeadLogProb(torch.autograd.Function):
    """log p(y) [N] of the mixtures an MDN head's output ``out`` [N, K (1 + 2 D)] stands for
    (see _head_parts) at one point y [N, D] each, with a hand-written backward: the MDN's
    training loss in a third of the elementwise passes over [N, K, D] that autograd makes, and
    its gradient in one tensor like ``out``."""

    @staticmethod
    def forward(ctx, out, y, n_components, min_scale):
        logits, means, raw_log_scales = _head_parts(out, n_components)
        inverse = raw_log_scales.clamp_min(math.log(min_scale))
        log_scale_sum = inverse.sum(-1)
        inverse.neg_().exp_()
        z = torch.sub(y[:, None], means).mul_(inverse)
        log_weights = F.log_softmax(logits, dim=-1)
        dims = means.shape[-1]
        norm = 0.5 * dims * math.log(2 * math.pi)
        joint = log_weights - log_scale_sum - 0.5 * torch.linalg.vecdot(z, z) - norm
        top = joint.amax(-1, keepdim=True)
        shifted = (joint - top).clamp_min_(_LOG_NEGLIGIBLE)
        log_prob = (top + shifted.exp().sum(-1, keepdim=True).log())[:, 0]
        ctx.save_for_backward(z, inverse, joint - log_prob[:, None], log_weights, raw_log_scales)
        ctx.floor = math.log(min_scale)
        return log_prob

    @staticmethod
    def backward(ctx, grad):
        z, inverse, log_resp, log_weights, raw_log_scales = ctx.saved_tensors
        n, k, d = z.shape
        grad_out = torch.empty(n, k * (1 + 2 * d), dtype=z.dtype)
        negligible = log_resp < _LOG_NEGLIGIBLE
        responsibility = log_resp.clamp_min(_LOG_NEGLIGIBLE).exp_().masked_fill_(negligible, 0.0)
        grad_logits, grad_means, grad_log_scales = grad_out.split([k, k * d, k * d], dim=-1)
        per_component = (grad[:, None] * responsibility)[..., None]
        torch.mul(grad[:, None], responsibility - log_weights.exp(), out=grad_logits)
        scaled = z * per_component
        grad_log_scales = grad_log_scales.view(n, k, d)
        torch.addcmul(-per_component, scaled, z, out=grad_log_scales)
        grad_log_scales.masked_fill_(raw_log_scales < ctx.floor, 0.0)
        torch.mul(scaled, inverse, out=grad_means.view(n, k, d))
        return grad_out, None, None, None


def _layers(weights: Sequence[torch.Tensor], biases: Sequence[torch.Tensor], h: torch.Tensor):
    """The stacked networks' output [M, n, out] for inputs [M, n, in]: tanh between layers."""
    for index, (weight, bias) in enumerate(zip(weights, biases, strict=True)):
        h = torch.baddbmm(bias, h, weight)
        if index < len(weights) - 1:
            h = torch.tanh(h)
    return h


class MixtureDensityNetwork:
    """M independent MDNs evaluated as one: a condition [n, Dx] -> M mixtures over the future.

    Model m's layer l is ``weights[l][m]`` [in, out] plus ``biases[l][m]`` [1, out] (tanh hidden
    layers, as in the reference code); its head gives per component a logit, D means and D raw
    scales. Each model works on futures and conditions standardised by the statistics of its own
    training cases (``x_mean``, ``x_std``, ``y_mean``, ``y_std`` [M, 1, size]) and reports
    densities in metres.
    """

    def __init__(
        self,
        weights: list[torch.Tensor],
        biases: list[torch.Tensor],
        normalisation: dict[str, torch.Tensor],
        n_components: int,
        min_scale: float,
    ) -> None:
        self.weights, self.biases = weights, biases
        self.normalisation = normalisation
        self.n_components, self.min_scale = n_components, min_scale

    @classmethod
    def initial(
        cls,
        training: Sequence[DivergenceCases],
        config: DivergenceConfig,
        init_seeds: Sequence[int],
    ) -> MixtureDensityNetwork:
        """Untrained models, model m standardised by ``training[m]`` and initialised (uniform in
        +-1/sqrt(fan-in), like torch's Linear) from ``init_seeds[m]``."""
        dx, dy = training[0].condition.shape[1], training[0].future.shape[1]
        sizes = [dx, *config.hidden_sizes, config.n_components * (1 + 2 * dy)]
        weights: list[list[torch.Tensor]] = [[] for _ in sizes[1:]]
        biases: list[list[torch.Tensor]] = [[] for _ in sizes[1:]]
        for seed in init_seeds:
            generator = torch.Generator().manual_seed(seed)
            for layer, (fan_in, fan_out) in enumerate(zip(sizes, sizes[1:], strict=False)):
                bound = 1.0 / math.sqrt(fan_in)
                for store, shape in ((weights, (fan_in, fan_out)), (biases, (1, fan_out))):
                    store[layer].append((torch.rand(shape, generator=generator) * 2 - 1) * bound)
        normalisation = {}
        for name, field_name in (("x", "condition"), ("y", "future")):
            values = [getattr(cases, field_name) for cases in training]
            normalisation[f"{name}_mean"] = torch.stack([v.mean(0) for v in values])[:, None]
            spread = torch.stack([v.std(0) for v in values])[:, None]
            normalisation[f"{name}_std"] = torch.where(spread > 1e-6, spread, 1.0)
        return cls(
            [torch.stack(w) for w in weights],
            [torch.stack(b) for b in biases],
            normalisation,
            config.n_components,
            config.min_scale,
        )

    def __len__(self) -> int:
        return self.weights[0].shape[0]

    def select(self, index: Sequence[int]) -> MixtureDensityNetwork:
        """The models ``index`` of this stack, as a stack of their own."""
        rows = torch.as_tensor(list(index), dtype=torch.long)
        return MixtureDensityNetwork(
            [w[rows] for w in self.weights],
            [b[rows] for b in self.biases],
            {name: value[rows] for name, value in self.normalisation.items()},
            self.n_components,
            self.min_scale,
        )

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Every tensor of the stack by name."""
        tensors = {f"weight{i}": w for i, w in enumerate(self.weights)}
        tensors |= {f"bias{i}": b for i, b in enumerate(self.biases)}
        return tensors | self.normalisation

    def standardise(self, condition: torch.Tensor, future: torch.Tensor | None = None):
        """Condition [n, Dx] (or [M, n, Dx]) and future as each model sees them, [M, n, size]."""
        norm = self.normalisation
        x = (condition - norm["x_mean"]) / norm["x_std"]
        return x if future is None else (x, (future - norm["y_mean"]) / norm["y_std"])

    def __call__(self, condition: torch.Tensor) -> GaussianMixture:
        """The M mixtures [M, n] over futures in metres for ``condition`` [n, Dx]."""
        out = _layers(self.weights, self.biases, self.standardise(condition))
        unit = _mixture(out, self.n_components, self.min_scale)
        y_mean, y_std = (self.normalisation[name][:, :, None] for name in ("y_mean", "y_std"))
        return GaussianMixture(unit.log_weights, y_mean + y_std * unit.means, y_std * unit.scales)


@dataclass(eq=False)
class MdnFit:
    """M MDNs fitted together, and how each training went.

    ``heldout_nll[m]``: mean negative log density (nats, futures in metres) of model m's held-out
    cases at its best epoch ``best_epoch[m]`` (1-based), the state it keeps; ``converged[m]``:
    early stopping ended its training (``patience`` epochs without improvement) before
    ``DivergenceConfig.epochs``.
    """

    model: MixtureDensityNetwork
    heldout_nll: np.ndarray
    best_epoch: np.ndarray
    converged: np.ndarray


def _split(
    cases: DivergenceCases, config: DivergenceConfig, seed: int, resample: bool
) -> tuple[DivergenceCases, DivergenceCases]:
    """(training, held-out) cases: a seeded held-out ``holdout_fraction``; with ``resample`` the
    training part is a bootstrap resample (with replacement) of the rest."""
    generator = torch.Generator().manual_seed(derived_seed(seed, seeds.MDN_SPLIT, bits=63))
    order = torch.randperm(len(cases), generator=generator)
    n_held = min(max(1, round(config.holdout_fraction * len(cases))), len(cases) - 1)
    held, kept = order[:n_held], order[n_held:]
    if resample:
        kept = kept[torch.randint(len(kept), (len(kept),), generator=generator)]
    return (
        DivergenceCases(cases.condition[kept], cases.future[kept]),
        DivergenceCases(cases.condition[held], cases.future[held]),
    )


def _padded(
    parts: Sequence[tuple[torch.Tensor, torch.Tensor]], size: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, np.ndarray]:
    """Models' rows (x, y) stacked [G, S * size, ...], zero-padded to whole batches of ``size``:
    (x, y, valid [G, S * size], batches per model [G]). Padding to whole batches keeps each
    batch's arithmetic the same whatever the other models hold."""
    batches = np.array([-(-len(x) // size) for x, _ in parts])
    rows = int(batches.max()) * size
    x_all = torch.zeros(len(parts), rows, parts[0][0].shape[1])
    y_all = torch.zeros(len(parts), rows, parts[0][1].shape[1])
    valid = torch.zeros(len(parts), rows)
    for g, (x, y) in enumerate(parts):
        x_all[g, : len(x)], y_all[g, : len(x)], valid[g, : len(x)] = x, y, 1.0
    return x_all, y_all, valid, batches


class _Adam:
    """Adam (torch's defaults) over stacked parameters [M, ...]; ``step`` moves all models or the
    rows given, so a model's trajectory does not depend on which others train beside it."""

    def __init__(self, params: list[torch.Tensor], learning_rate: float) -> None:
        self.params, self.learning_rate = params, learning_rate
        self.first = [torch.zeros_like(p) for p in params]
        self.second = [torch.zeros_like(p) for p in params]
        self.steps = torch.zeros(len(params[0]))

    def step(self, rows: torch.Tensor | None, grads: Sequence[torch.Tensor]) -> None:
        beta1, beta2, eps = 0.9, 0.999, 1e-8
        pick = slice(None) if rows is None else rows
        self.steps[pick] += 1
        t = self.steps[pick][:, None, None]
        correction1, correction2 = 1 - beta1**t, 1 - beta2**t
        for param, first, second, grad in zip(
            self.params, self.first, self.second, grads, strict=True
        ):
            m = first[pick].mul_(beta1).add_(grad, alpha=1 - beta1)
            v = second[pick].mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
            if rows is not None:
                first[rows], second[rows] = m, v
            param[pick] -= (
                self.learning_rate * (m / correction1) / (v / correction2).sqrt_().add_(eps)
            )

    def keep(self, rows: torch.Tensor) -> None:
        """Drop every model but ``rows`` (parameters and state)."""
        for store in (self.params, self.first, self.second):
            store[:] = [p[rows] for p in store]
        self.steps = self.steps[rows]


def _mean_nll(
    params: Sequence[torch.Tensor],
    n_layers: int,
    x: torch.Tensor,
    y: torch.Tensor,
    valid: torch.Tensor,
    config: DivergenceConfig,
) -> torch.Tensor:
    """Per model [G], the mean NLL of its valid rows (standardised units) under ``params``."""
    out = _layers(params[:n_layers], params[n_layers:], x)
    n = out.shape[0] * out.shape[1]
    log_prob = _HeadLogProb.apply(
        out.reshape(n, -1), y.reshape(n, -1), config.n_components, config.min_scale
    )
    return -(log_prob.reshape(valid.shape) * valid).sum(1) / valid.sum(1)


def fit_mdns(
    case_sets: Sequence[DivergenceCases],
    config: DivergenceConfig,
    fit_seeds: Sequence[int],
    resample: bool = False,
) -> MdnFit:
    """MDNs trained together, model m on ``case_sets[m]`` from seed ``fit_seeds[m]``.

    Each model holds out a seeded ``holdout_fraction`` of its cases (with ``resample`` its
    training cases are a bootstrap resample of the rest), trains with Adam on seeded minibatches
    of ``batch_size`` (learning rate times ``lr_decay`` after each epoch) and keeps the state of
    its lowest held-out NLL; from ``min_epochs`` on it stops after ``patience`` epochs without
    an improvement of ``min_improvement`` nats, or at ``epochs``. A model's result depends only
    on its cases, seed and the config, not on the models trained beside it.
    """
    if any(len(cases) < 2 for cases in case_sets):
        raise DgsmError(
            f"fit_mdns: need at least 2 cases per MDN, got {[len(c) for c in case_sets]}"
        )
    splits = [_split(c, config, s, resample) for c, s in zip(case_sets, fit_seeds, strict=True)]
    init = [derived_seed(s, seeds.MDN_INIT, bits=63) for s in fit_seeds]
    model = MixtureDensityNetwork.initial([train for train, _ in splits], config, init)
    train, held = [], []
    for m, (train_cases, held_cases) in enumerate(splits):
        one = model.select([m])
        train.append(
            tuple(t[0] for t in one.standardise(train_cases.condition, train_cases.future))
        )
        held.append(tuple(t[0] for t in one.standardise(held_cases.condition, held_cases.future)))
    n_layers = len(model.weights)
    best = [p.clone() for p in (*model.weights, *model.biases)]
    adam = _Adam([p.clone() for p in best], config.learning_rate)
    shuffles = [
        torch.Generator().manual_seed(derived_seed(s, seeds.MDN_SHUFFLE, bits=63))
        for s in fit_seeds
    ]
    ids = np.arange(len(case_sets))
    best_nll = np.full(len(ids), np.inf)
    best_epoch = np.zeros(len(ids), dtype=np.int64)
    converged = np.zeros(len(ids), dtype=bool)
    first_stop = min(config.min_epochs, config.epochs)
    for epoch in range(1, config.epochs + 1):
        orders = [torch.randperm(len(train[m][0]), generator=shuffles[m]) for m in ids]
        x_all, y_all, valid_all, batches = _padded(
            [(train[m][0][o], train[m][1][o]) for m, o in zip(ids, orders, strict=True)],
            config.batch_size,
        )
        for step in range(int(batches.max())):
            rows = slice(step * config.batch_size, (step + 1) * config.batch_size)
            live = np.flatnonzero(batches > step)
            pick = None if len(live) == len(ids) else torch.as_tensor(live)
            select = slice(None) if pick is None else pick
            mine = [p[select].detach().requires_grad_() for p in adam.params]
            x, y, valid = x_all[select, rows], y_all[select, rows], valid_all[select, rows]
            loss = _mean_nll(mine, n_layers, x, y, valid, config).sum()
            adam.step(pick, torch.autograd.grad(loss, mine))
        adam.learning_rate *= config.lr_decay
        nll = _heldout_nll(adam.params, n_layers, [held[m] for m in ids], config)
        for row, m in enumerate(ids):
            if nll[row] < best_nll[m] - config.min_improvement:
                best_nll[m], best_epoch[m] = nll[row], epoch
                for kept, param in zip(best, adam.params, strict=True):
                    kept[m] = param[row]
            elif epoch - best_epoch[m] >= config.patience and epoch >= first_stop:
                converged[m] = True
        training = np.flatnonzero(~converged[ids])
        if len(training) < len(ids):
            adam.keep(torch.as_tensor(training))
            ids = ids[training]
        if not len(ids):
            break
    model.weights, model.biases = best[:n_layers], best[n_layers:]
    offset = model.normalisation["y_std"][:, 0].log().sum(-1).numpy().astype(np.float64)
    return MdnFit(model, best_nll + offset, best_epoch, converged)


def _heldout_nll(
    params: Sequence[torch.Tensor],
    n_layers: int,
    held: Sequence[tuple[torch.Tensor, torch.Tensor]],
    config: DivergenceConfig,
) -> np.ndarray:
    """Mean held-out NLL (standardised units) of each model [G], in padded batches."""
    x_all, y_all, valid_all, batches = _padded(held, config.batch_size)
    total = torch.zeros(len(held), dtype=torch.float64)
    with torch.no_grad():
        for step in range(int(batches.max())):
            rows = slice(step * config.batch_size, (step + 1) * config.batch_size)
            live = torch.as_tensor(np.flatnonzero(batches > step))
            mine = [p[live] for p in params]
            valid = valid_all[live, rows]
            mean = _mean_nll(mine, n_layers, x_all[live, rows], y_all[live, rows], valid, config)
            total[live] += (mean * valid.sum(1)).to(torch.float64)
    return (total / torch.tensor([len(x) for x, _ in held])).numpy()


@dataclass(frozen=True)
class Spread:
    """Estimates over the repeats: their ``mean`` and the central interval [``low``, ``high``]
    that holds ``DivergenceConfig.interval`` of them (linear quantiles), arrays of one shape."""

    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray

    @classmethod
    def of(cls, repeats: np.ndarray, interval: float) -> Spread:
        """The spread of ``repeats`` [..., R] (the last axis the repeats)."""
        tail = (1.0 - interval) / 2.0
        low, high = np.quantile(repeats, [tail, 1.0 - tail], axis=-1)
        return cls(repeats.mean(-1), low, high)

    def intervals(self, digits: int = 5) -> list:
        """[low, high] per entry (nested like the arrays), rounded to ``digits``."""
        pairs = np.stack([self.low, self.high], axis=-1).round(digits)
        return pairs.tolist()


@dataclass(eq=False)
class ScenarioEstimate:
    """A scenario's conditional density fitted ``repeats`` times (one MDN per repeat, each on its
    own bootstrap resample when there are several) and the conditions CKLDs average over.

    ``enough_cases``: at least ``min_cases`` cases; ``converged[r]``: repeat r's MDN stopped
    early on its held-out NLL ``heldout_nll[r]`` (nats, futures in metres). Only an estimate with
    enough cases whose every repeat converged is ``reliable``; ``best_epoch[r]`` the epoch whose
    state repeat r keeps.
    """

    name: str
    model: MixtureDensityNetwork
    condition: torch.Tensor
    n_cases: int
    enough_cases: bool
    heldout_nll: tuple[float, ...]
    converged: tuple[bool, ...]
    best_epoch: tuple[int, ...]

    @property
    def reliable(self) -> bool:
        return self.enough_cases and all(self.converged)

    def problem(self, config: DivergenceConfig) -> str:
        """Why this estimate is not reliable, in a few words ("" when it is)."""
        if not self.enough_cases:
            return too_few_cases(self.name, self.n_cases, config)
        if not all(self.converged):
            return (
                f"{self.name}: its MDN did not converge in {config.epochs} epochs "
                f"({self.converged.count(False)} of {len(self.converged)} repeats)"
            )
        return ""


def too_few_cases(name: str, n_cases: int, config: DivergenceConfig) -> str:
    """Why the estimate of ``name`` from ``n_cases`` cases is not reliable, in a few words."""
    return f"{name}: {n_cases} divergence cases < min_cases={config.min_cases}"


def fit_scenarios(
    case_sets: Sequence[DivergenceCases],
    config: DivergenceConfig,
    scenario_seeds: Sequence[int],
    names: Sequence[str],
) -> list[ScenarioEstimate]:
    """The estimates of several scenarios, all their repeats' MDNs trained together.

    Warns (DivergenceWarning) for each that is not reliable (below ``min_cases`` cases, or an
    MDN that did not converge). Repeat r of a scenario with seed s fits from
    ``derived_seed(s, MDN_REPEAT, r)``, so a scenario's estimate does not depend on the others.
    """
    for cases, name in zip(case_sets, names, strict=True):
        if len(cases) < config.min_cases:
            warnings.warn(
                f"divergence of {name}: {len(cases)} cases < min_cases={config.min_cases}; "
                f"its CKLD is unreliable (paper, Appendix B)",
                DivergenceWarning,
                stacklevel=2,
            )
    repeats = config.repeats
    fit = fit_mdns(
        [cases for cases in case_sets for _ in range(repeats)],
        config,
        [
            derived_seed(s, seeds.MDN_REPEAT, r, bits=63)
            for s in scenario_seeds
            for r in range(repeats)
        ],
        resample=repeats > 1,
    )
    estimates = []
    for index, (cases, name) in enumerate(zip(case_sets, names, strict=True)):
        rows = list(range(index * repeats, (index + 1) * repeats))
        estimate = ScenarioEstimate(
            name,
            fit.model.select(rows),
            cases.condition,
            len(cases),
            len(cases) >= config.min_cases,
            tuple(round(float(v), 5) for v in fit.heldout_nll[rows]),
            tuple(bool(v) for v in fit.converged[rows]),
            tuple(int(v) for v in fit.best_epoch[rows]),
        )
        if estimate.enough_cases and not estimate.reliable:
            warnings.warn(
                f"divergence of {estimate.problem(config)}; its CKLD is unreliable",
                DivergenceWarning,
                stacklevel=2,
            )
        estimates.append(estimate)
    return estimates


def fit_scenario(
    cases: DivergenceCases, config: DivergenceConfig, seed: int, name: str = "scenario"
) -> ScenarioEstimate:
    """The estimate of one scenario (see fit_scenarios)."""
    return fit_scenarios([cases], config, [seed], [name])[0]


class EstimateCache:
    """Fitted estimates by scenario name, refitted only when a scenario's cases (or config) change.

    The fit seed is derived from the cache's seed and a digest of the cases, so an estimate is
    the same whether it comes from the cache or a fresh fit, alone or beside others (a resumed
    run gets the same MDNs). Only the latest estimate of each name is kept.
    """

    def __init__(self, seed: int) -> None:
        self.seed = int(seed)
        self._fits: dict[str, tuple[bytes, DivergenceConfig, ScenarioEstimate]] = {}

    def estimates(
        self, names: Sequence[str], case_sets: Sequence[DivergenceCases], config: DivergenceConfig
    ) -> list[ScenarioEstimate]:
        """The estimate of each named scenario: cached where fitted on the same cases, the others
        fitted together."""
        keys = [_digest(cases) for cases in case_sets]
        stale = [
            i
            for i, (name, key) in enumerate(zip(names, keys, strict=True))
            if self._fits.get(name, (None, None))[:2] != (key, config)
        ]
        fitted = (
            fit_scenarios(
                [case_sets[i] for i in stale],
                config,
                [
                    derived_seed(self.seed, *np.frombuffer(keys[i], np.uint32).tolist(), bits=63)
                    for i in stale
                ],
                [names[i] for i in stale],
            )
            if stale
            else []
        )
        for i, estimate in zip(stale, fitted, strict=True):
            self._fits[names[i]] = (keys[i], config, estimate)
        return [self._fits[name][2] for name in names]


def _digest(cases: DivergenceCases) -> bytes:
    """A digest of the cases' shapes and values."""
    digest = hashlib.blake2b(digest_size=16)
    for values in (cases.condition, cases.future):
        digest.update(repr(tuple(values.shape)).encode())
        digest.update(values.contiguous().numpy().tobytes())
    return digest.digest()


def log_ratios(
    p: GaussianMixture, qs: Sequence[GaussianMixture], n_mc: int, generator: torch.Generator
) -> list[torch.Tensor]:
    """log p(y) - log q(y) [..., n_mc] (float64) at ``n_mc`` draws y from p, per mixture q of
    ``qs``; the draws and log p are shared by all of them. The mean over the draws is the
    Monte-Carlo KL(p || q) of each mixture."""
    draws = p.sample(n_mc, generator)
    own = p.log_prob_many(draws)
    return [own - q.log_prob_many(draws) for q in qs]


def _ckld_from(
    source: ScenarioEstimate,
    targets: Sequence[ScenarioEstimate],
    config: DivergenceConfig,
    seed: int,
) -> tuple[np.ndarray, np.ndarray]:
    """CKLD(p_source || p_target) per target and repeat [T, R] in nats, averaged over the
    source's conditions: from ``n_mc`` draws per condition, and from the first half of them.

    Repeat r of the source meets repeat r of each target; the draws of the source are shared by
    all targets (one Monte-Carlo pass per source).
    """
    repeats = len(source.model)
    if any(len(target.model) != repeats for target in targets):
        raise DgsmError(
            f"CKLD from {source.name}: every estimate needs {repeats} repeats, got "
            f"{[len(t.model) for t in targets]}"
        )
    generator = torch.Generator().manual_seed(derived_seed(seed, seeds.MONTE_CARLO, bits=63))
    full = torch.zeros(len(targets), repeats, dtype=torch.float64)
    half = torch.zeros_like(full)
    n_half = max(1, config.n_mc // 2)
    with torch.no_grad():
        for chunk in source.condition.split(config.mc_chunk):
            others = [target.model(chunk) for target in targets]
            ratios = log_ratios(source.model(chunk), others, config.n_mc, generator)
            for t, ratio in enumerate(ratios):
                full[t] += ratio.mean(-1).sum(-1)
                half[t] += ratio[..., :n_half].mean(-1).sum(-1)
    count = len(source.condition)
    return (full / count).numpy(), (half / count).numpy()


def ckld(p: ScenarioEstimate, q: ScenarioEstimate, config: DivergenceConfig, seed: int) -> Spread:
    """CKLD(p || q) in nats over the conditions of ``p``: the spread of its repeats."""
    full, _ = _ckld_from(p, [q], config, seed)
    return Spread.of(full[0], config.interval)


def _mc_change(full: np.ndarray, half: np.ndarray) -> np.ndarray:
    """|estimate - estimate from half the draws| / |estimate| of the mean over repeats [...]."""
    whole, part = full.mean(-1), half.mean(-1)
    return np.abs(whole - part) / np.maximum(np.abs(whole), 1e-12)


@dataclass(frozen=True)
class CkldMatrix:
    """CKLD(p_i || p_j) between scenarios (row i over i's conditions), zero diagonal, nats.

    ``repeats`` [n, n, R] per repeat, ``half_draws`` the same from half the Monte-Carlo draws;
    ``ckld`` and ``weighted`` (w_c CKLD(p_i || p_j) + w_r CKLD(p_j || p_i), row i current) are
    their spreads; ``mc_change`` [n, n] the relative change of the weighted CKLD between half
    and all the draws.
    """

    repeats: np.ndarray
    half_draws: np.ndarray
    config: DivergenceConfig

    @property
    def ckld(self) -> Spread:
        return Spread.of(self.repeats, self.config.interval)

    def _weigh(self, values: np.ndarray) -> np.ndarray:
        return self.config.weigh(values, values.transpose(1, 0, 2))

    @property
    def weighted(self) -> Spread:
        return Spread.of(self._weigh(self.repeats), self.config.interval)

    @property
    def mc_change(self) -> np.ndarray:
        return _mc_change(self._weigh(self.repeats), self._weigh(self.half_draws))


def ckld_matrix(
    estimates: Sequence[ScenarioEstimate], config: DivergenceConfig, seed: int
) -> CkldMatrix:
    """The CKLDs between every two of ``estimates``: one Monte-Carlo pass per row."""
    n, repeats = len(estimates), config.repeats
    full = np.zeros((n, n, repeats))
    half = np.zeros((n, n, repeats))
    for i, source in enumerate(estimates):
        others = [j for j in range(n) if j != i]
        row, row_half = _ckld_from(
            source, [estimates[j] for j in others], config, derived_seed(seed, i, bits=63)
        )
        full[i, others], half[i, others] = row, row_half
    return CkldMatrix(full, half, config)


@dataclass(frozen=True)
class DivergenceReport:
    """Weighted CKLD of the current scenario to each past one, both directions, and reliability.

    ``to_past`` = CKLD(p_c || p_r), ``from_past`` = CKLD(p_r || p_c), ``weighted`` = w_c to_past
    + w_r from_past (nats), each the Spread of its repeats over the past scenarios [P];
    ``mc_change`` [P] the weighted CKLD's relative change between half and all the Monte-Carlo
    draws; ``n_cases``, ``heldout_nll`` (mean over repeats) current first, then the past ones.
    ``reliable`` is False when any estimate is not (``reason`` says which): allocate equally.
    """

    weighted: Spread
    to_past: Spread
    from_past: Spread
    mc_change: np.ndarray
    n_cases: tuple[int, ...]
    heldout_nll: tuple[float, ...]
    reliable: bool
    reason: str


def measure_divergence(
    current: DivergenceCases | ScenarioEstimate,
    past: Sequence[DivergenceCases | ScenarioEstimate],
    config: DivergenceConfig,
    seed: int,
) -> DivergenceReport:
    """Weighted CKLD (nats) of the current scenario to each past one, with a reliability flag.

    Each scenario is given as its cases (their MDNs are fitted here together, seeded from
    ``seed``) or as an estimate fitted before (e.g. by an EstimateCache), used as it is.
    """
    if not past:
        raise DgsmError("measure_divergence: need at least one past scenario")
    given = [current, *past]
    names = ["current scenario"] + [f"past scenario {r}" for r in range(len(past))]
    to_fit = [i for i, g in enumerate(given) if not isinstance(g, ScenarioEstimate)]
    fitted = dict(
        zip(
            to_fit,
            fit_scenarios(
                [given[i] for i in to_fit],
                config,
                [derived_seed(seed, seeds.MEASURE_FIT, i, bits=63) for i in to_fit],
                [names[i] for i in to_fit],
            )
            if to_fit
            else [],
            strict=True,
        )
    )
    estimates = [fitted.get(i, g) for i, g in enumerate(given)]
    head, rest = estimates[0], estimates[1:]
    pair_seed = derived_seed(seed, seeds.MEASURE_PAIR, bits=63)
    to_full, to_half = _ckld_from(head, rest, config, pair_seed)
    back = [
        _ckld_from(e, [head], config, derived_seed(pair_seed, r, bits=63))
        for r, e in enumerate(rest, 1)
    ]
    from_full = np.concatenate([b[0] for b in back])
    from_half = np.concatenate([b[1] for b in back])
    weighted = config.weigh(to_full, from_full)
    problems = [e.problem(config) for e in estimates if not e.reliable]
    return DivergenceReport(
        weighted=Spread.of(weighted, config.interval),
        to_past=Spread.of(to_full, config.interval),
        from_past=Spread.of(from_full, config.interval),
        mc_change=_mc_change(weighted, config.weigh(to_half, from_half)),
        n_cases=tuple(e.n_cases for e in estimates),
        heldout_nll=tuple(round(float(np.mean(e.heldout_nll)), 5) for e in estimates),
        reliable=not problems,
        reason="; ".join(problems),
    )
