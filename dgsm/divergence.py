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
  change, with a seed derived from those cases, so caching never changes a result.
Below ``min_cases`` cases (Appendix B: about 6,000) the CKLD is unreliable: a
DivergenceWarning is issued and the result is flagged so that callers fall back to equal
memory allocation.
"""

from __future__ import annotations

import hashlib
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import nn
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
    learning_rate: float = 2e-3
    """Adam learning rate of the MDN (the reference used 4e-4 with batches of 4,096)."""
    batch_size: int = 1024
    """MDN training cases per optimiser step."""
    epochs: int = 60
    """MDN training epochs: within a few percent of the CKLD after 120, at half the time."""
    n_mc: int = 128
    """Monte-Carlo samples of Y per condition (MC error ~1e-4 relative over 6,000 conditions;
    the reference drew 20,480 per condition)."""
    mc_chunk: int = 1024
    """Conditions per Monte-Carlo pass: bounds memory (~150 MB at 1024); changes only the draws."""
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
    _, vectors = torch.linalg.eigh(laplacian)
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
    """Per-condition mixtures of diagonal Gaussians: log weights [n, K], means/scales [n, K, D]."""

    log_weights: torch.Tensor
    means: torch.Tensor
    scales: torch.Tensor

    def log_prob(self, y: torch.Tensor) -> torch.Tensor:
        """log p(y) [n, m] in nats per unit^D of y, for y [n, m, D]; direct (training, small m)."""
        standard = (y[:, :, None, :] - self.means[:, None]) / self.scales[:, None]
        per_component = self._log_norm()[:, None] - 0.5 * standard.square().sum(-1)
        return torch.logsumexp(self.log_weights[:, None] + per_component, dim=-1)

    def log_prob_many(self, y: torch.Tensor) -> torch.Tensor:
        """log p(y) [n, m] (float64) like ``log_prob``, fast for many points y [n, m, D].

        The squared Mahalanobis distance is expanded as y^2 . P - 2 y . (mu P) + mu^2 . P with
        P = 1 / scale^2 and evaluated with batched matrix products in float64, so no
        [n, m, K, D] tensor is formed and the expansion loses no precision.
        """
        y = y.to(torch.float64)
        means = self.means.to(torch.float64)
        precision = self.scales.to(torch.float64).pow(-2)
        weighted_means = means * precision
        mahalanobis = (
            torch.bmm(y.square(), precision.transpose(1, 2))
            - 2.0 * torch.bmm(y, weighted_means.transpose(1, 2))
            + (means * weighted_means).sum(-1)[:, None]
        )
        per_component = self._log_norm().to(torch.float64)[:, None] - 0.5 * mahalanobis.clamp_min(
            0.0
        )
        log_weights = self.log_weights.to(torch.float64)[:, None]
        return torch.logsumexp(log_weights + per_component, dim=-1)

    def _log_norm(self) -> torch.Tensor:
        """Log normalising constant of each component [n, K]."""
        dims = self.means.shape[-1]
        return -self.scales.log().sum(-1) - 0.5 * dims * math.log(2 * math.pi)

    def sample(self, m: int, generator: torch.Generator) -> torch.Tensor:
        """``m`` draws per condition [n, m, D], same units as the means."""
        n, _, dims = self.means.shape
        component = torch.multinomial(
            self.log_weights.exp(), m, replacement=True, generator=generator
        )
        index = component[:, :, None].expand(n, m, dims)
        noise = torch.randn(n, m, dims, generator=generator, dtype=self.means.dtype)
        return self.means.gather(1, index) + self.scales.gather(1, index) * noise


class MixtureDensityNetwork(nn.Module):
    """MDN: condition [n, Dx] -> mixture of K diagonal Gaussians over the future [n, Dy]."""

    def __init__(self, condition_size: int, future_size: int, config: DivergenceConfig) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = condition_size
        for hidden in config.hidden_sizes:
            layers += [nn.Linear(width, hidden), nn.Tanh()]
            width = hidden
        self.body = nn.Sequential(*layers)
        self.n_components = config.n_components
        self.future_size = future_size
        self.min_scale = config.min_scale
        self.head = nn.Linear(width, config.n_components * (1 + 2 * future_size))
        for name, size in (("x", condition_size), ("y", future_size)):
            self.register_buffer(f"{name}_mean", torch.zeros(size))
            self.register_buffer(f"{name}_std", torch.ones(size))

    def set_normalisation(self, cases: DivergenceCases) -> None:
        """Standardise with the mean and std of ``cases`` (std 1 for constant features)."""
        for name, values in (("x", cases.condition), ("y", cases.future)):
            std = values.std(0) if len(values) > 1 else torch.zeros(values.shape[1])
            getattr(self, f"{name}_mean").copy_(values.mean(0))
            getattr(self, f"{name}_std").copy_(torch.where(std > 1e-6, std, 1.0))

    def standardised(self, condition: torch.Tensor) -> GaussianMixture:
        """The mixture over standardised futures (y - y_mean) / y_std for ``condition`` [n, Dx]."""
        out = self.head(self.body((condition - self.x_mean) / self.x_std))
        k, d = self.n_components, self.future_size
        logits, means, raw_scales = out.split([k, k * d, k * d], dim=-1)
        return GaussianMixture(
            F.log_softmax(logits, dim=-1),
            means.reshape(-1, k, d),
            self.min_scale + F.softplus(raw_scales.reshape(-1, k, d)),
        )

    def forward(self, condition: torch.Tensor) -> GaussianMixture:
        """The mixture over futures in metres for ``condition`` [n, Dx]."""
        unit = self.standardised(condition)
        return GaussianMixture(
            unit.log_weights,
            self.y_mean + self.y_std * unit.means,
            self.y_std * unit.scales,
        )


def fit_mdn(cases: DivergenceCases, config: DivergenceConfig, seed: int) -> MixtureDensityNetwork:
    """An MDN trained (Adam, seeded init and shuffling) on ``cases``; in eval mode, no grads."""
    if len(cases) < 2:
        raise DgsmError(f"fit_mdn: need at least 2 cases, got {len(cases)}")
    condition, future = cases.condition, cases.future
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(derived_seed(seed, seeds.MDN_INIT, bits=63))
        model = MixtureDensityNetwork(condition.shape[1], future.shape[1], config)
    model.set_normalisation(cases)
    target = (future - model.y_mean) / model.y_std
    optimiser = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    shuffle = torch.Generator().manual_seed(derived_seed(seed, seeds.MDN_SHUFFLE, bits=63))
    model.train()
    for _ in range(config.epochs):
        order = torch.randperm(len(cases), generator=shuffle)
        for batch in order.split(config.batch_size):
            mixture = model.standardised(condition[batch])
            loss = -mixture.log_prob(target[batch, None]).mean()
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
    model.eval()
    model.requires_grad_(False)
    return model


def monte_carlo_kld(
    p: GaussianMixture, q: GaussianMixture, n_mc: int, generator: torch.Generator
) -> torch.Tensor:
    """KL(p || q) per condition [n] in nats: mean of log p - log q over n_mc draws from p."""
    draws = p.sample(n_mc, generator)
    return (p.log_prob_many(draws) - q.log_prob_many(draws)).mean(dim=1)


@dataclass(eq=False)
class ScenarioEstimate:
    """A scenario's fitted conditional density and the conditions it is averaged over."""

    model: MixtureDensityNetwork
    condition: torch.Tensor
    n_cases: int
    reliable: bool


def fit_scenario(
    cases: DivergenceCases, config: DivergenceConfig, seed: int, name: str = "scenario"
) -> ScenarioEstimate:
    """The MDN of one scenario; warns (DivergenceWarning) and flags it below ``min_cases``."""
    reliable = len(cases) >= config.min_cases
    if not reliable:
        warnings.warn(
            f"divergence of {name}: {len(cases)} cases < min_cases={config.min_cases}; "
            f"its CKLD is unreliable (paper, Appendix B)",
            DivergenceWarning,
            stacklevel=2,
        )
    model = fit_mdn(cases, config, seed)
    return ScenarioEstimate(model, cases.condition, len(cases), reliable)


class EstimateCache:
    """Fitted estimates by scenario name, refitted only when a scenario's cases (or config) change.

    The fit seed is derived from the cache's seed and a digest of the cases, so an estimate is
    the same whether it comes from the cache or a fresh fit (a resumed run gets the same MDNs).
    Only the latest estimate of each name is kept.
    """

    def __init__(self, seed: int) -> None:
        self.seed = int(seed)
        self._fits: dict[str, tuple[bytes, DivergenceConfig, ScenarioEstimate]] = {}

    def estimate(
        self, name: str, cases: DivergenceCases, config: DivergenceConfig
    ) -> ScenarioEstimate:
        """The estimate of scenario ``name`` from ``cases``: cached if fitted on the same cases."""
        digest = hashlib.blake2b(digest_size=16)
        for values in (cases.condition, cases.future):
            digest.update(repr(tuple(values.shape)).encode())
            digest.update(values.contiguous().numpy().tobytes())
        key = digest.digest()
        cached = self._fits.get(name)
        if cached is not None and cached[0] == key and cached[1] == config:
            return cached[2]
        words = np.frombuffer(key, dtype=np.uint32).tolist()
        estimate = fit_scenario(cases, config, derived_seed(self.seed, *words, bits=63), name)
        self._fits[name] = (key, config, estimate)
        return estimate


def ckld(p: ScenarioEstimate, q: ScenarioEstimate, config: DivergenceConfig, seed: int) -> float:
    """CKLD(p || q) in nats: Monte-Carlo KL averaged over the conditions of ``p``."""
    generator = torch.Generator().manual_seed(derived_seed(seed, seeds.MONTE_CARLO, bits=63))
    total = torch.zeros((), dtype=torch.float64)
    with torch.no_grad():
        for chunk in p.condition.split(config.mc_chunk):
            kld = monte_carlo_kld(p.model(chunk), q.model(chunk), config.n_mc, generator)
            total += kld.to(torch.float64).sum()
    return float(total / len(p.condition))


def ckld_matrix(
    estimates: Sequence[ScenarioEstimate], config: DivergenceConfig, seed: int
) -> np.ndarray:
    """[n, n] matrix of CKLD(p_i || p_j) in nats (row i over i's conditions), zero diagonal."""
    n = len(estimates)
    matrix = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            if i != j:
                matrix[i, j] = ckld(
                    estimates[i], estimates[j], config, derived_seed(seed, i, j, bits=63)
                )
    return matrix


def _both_directions(
    current: ScenarioEstimate, past: ScenarioEstimate, config: DivergenceConfig, seed: int
) -> tuple[float, float]:
    """(CKLD(p_c || p_r), CKLD(p_r || p_c)) in nats, each with its own derived seed."""
    return (
        ckld(current, past, config, derived_seed(seed, 0, 1, bits=63)),
        ckld(past, current, config, derived_seed(seed, 1, 0, bits=63)),
    )


def weighted_ckld(
    current: ScenarioEstimate, past: ScenarioEstimate, config: DivergenceConfig, seed: int
) -> float:
    """w_c CKLD(p_c || p_r) + w_r CKLD(p_r || p_c) in nats."""
    return float(config.weigh(*_both_directions(current, past, config, seed)))


@dataclass(frozen=True)
class DivergenceReport:
    """Weighted CKLD of the current scenario to each past one, both directions, and reliability.

    ``to_past[r]`` = CKLD(p_c || p_r), ``from_past[r]`` = CKLD(p_r || p_c), ``weighted[r]`` =
    w_c to_past[r] + w_r from_past[r] (nats); ``n_cases`` = current first, then the past ones.
    ``reliable`` is False when any of them has fewer than min_cases cases: allocate equally.
    """

    weighted: np.ndarray
    to_past: np.ndarray
    from_past: np.ndarray
    n_cases: tuple[int, ...]
    reliable: bool


def measure_divergence(
    current: DivergenceCases | ScenarioEstimate,
    past: Sequence[DivergenceCases | ScenarioEstimate],
    config: DivergenceConfig,
    seed: int,
) -> DivergenceReport:
    """Weighted CKLD (nats) of the current scenario to each past one, with a reliability flag.

    Each scenario is given as its cases (its MDN is fitted here, seeded from ``seed``) or as an
    estimate fitted before (e.g. by an EstimateCache), which is used as it is.
    """
    if not past:
        raise DgsmError("measure_divergence: need at least one past scenario")
    names = ["current scenario"] + [f"past scenario {r}" for r in range(len(past))]
    estimates = [
        given
        if isinstance(given, ScenarioEstimate)
        else fit_scenario(
            given, config, derived_seed(seed, seeds.MEASURE_FIT, index, bits=63), name
        )
        for index, (given, name) in enumerate(zip([current, *past], names, strict=True))
    ]
    directions = np.array(
        [
            _both_directions(
                estimates[0], estimate, config, derived_seed(seed, seeds.MEASURE_PAIR, r, bits=63)
            )
            for r, estimate in enumerate(estimates[1:])
        ]
    ).reshape(-1, 2)
    to_past, from_past = directions[:, 0], directions[:, 1]
    return DivergenceReport(
        weighted=config.weigh(to_past, from_past),
        to_past=to_past,
        from_past=from_past,
        n_cases=tuple(e.n_cases for e in estimates),
        reliable=all(e.reliable for e in estimates),
    )
