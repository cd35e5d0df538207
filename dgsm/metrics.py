"""Displacement metrics (ADE/FDE, minADE/minFDE over K samples) and a constant-velocity baseline.

All errors are Euclidean distances in metres, averaged over valid agents pooled across scenes
(each agent counts once), as the paper's protocol and the reference's evaluation do.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from dgsm.data import Scenes
from dgsm.model import SocialSTGCNN

if TYPE_CHECKING:
    from dgsm.predictor import Predictor


def forgetting(errors: Sequence[float]) -> float | None:
    """Forgetting of one scenario (m), from its test or held-out errors in time order: the last
    error minus the lowest before it; positive means it was forgotten. None before a second
    measurement. Offline and online runs report this one definition."""
    if len(errors) < 2:
        return None
    return float(errors[-1]) - float(min(errors[:-1]))


def backward_transfer(after_learning: float | None, last: float | None) -> float | None:
    """Backward transfer of one scenario (m): its error right after it was learned minus its
    last error, ``after_learning - last``. This is Lopez-Paz and Ranzato's BWT (Gradient
    Episodic Memory, NeurIPS 2017: R_T,i - R_i,i on accuracy) taken on negative error, so the
    sign is theirs: negative means the error grew (forgetting), positive means later learning
    helped. Runs report its mean over earlier scenarios as ``bwt``. None when either is
    missing."""
    if after_learning is None or last is None:
        return None
    return float(after_learning) - float(last)


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation protocol: K samples per agent (20 in the paper), seed, scenes per forward."""

    n_samples: int = 20
    seed: int = 0
    batch_size: int = 512
    focal_only: bool = False

    def __post_init__(self) -> None:
        if self.n_samples < 1:
            raise ValueError(f"EvalConfig.n_samples={self.n_samples} must be at least 1")
        if self.batch_size < 1:
            raise ValueError(f"EvalConfig.batch_size={self.batch_size} must be at least 1")


def agent_errors(pred: torch.Tensor, truth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-agent ADE and FDE [..., S, A] (m) of paths ``pred`` [..., S, A, T, 2] vs ``truth``."""
    distance = torch.linalg.vector_norm(pred - truth, dim=-1)
    return distance.mean(dim=-1), distance[..., -1]


def agent_min_errors(
    samples: torch.Tensor, truth: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-agent minADE and minFDE [S, A] (m): minima over samples [K, S, A, T, 2], each apart."""
    ade, fde = agent_errors(samples, truth)
    return ade.amin(dim=0), fde.amin(dim=0)


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> float:
    """Mean of ``values`` [S, A] over the agents where ``mask`` [S, A] is True."""
    weights = mask.to(values.dtype)
    return float((values * weights).sum() / weights.sum())


def ade_fde(pred: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor) -> tuple[float, float]:
    """ADE and FDE (m) of paths ``pred`` [S, A, T, 2] over the agents in ``mask`` [S, A]."""
    ade, fde = agent_errors(pred, truth)
    return masked_mean(ade, mask), masked_mean(fde, mask)


def min_ade_fde(
    samples: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor
) -> tuple[float, float]:
    """minADE and minFDE (m) of ``samples`` [K, S, A, T, 2] over the agents in ``mask``."""
    ade, fde = agent_min_errors(samples, truth)
    return masked_mean(ade, mask), masked_mean(fde, mask)


def constant_velocity(obs: torch.Tensor, fut_frames: int) -> torch.Tensor:
    """Future positions [S, A, fut_frames, 2] (m) extrapolating the last observed per-step
    velocity."""
    velocity = obs[:, :, -1] - obs[:, :, -2]
    steps = torch.arange(1, fut_frames + 1, dtype=obs.dtype, device=obs.device)
    return obs[:, :, -1, None] + steps[:, None] * velocity[:, :, None]


def evaluate(
    model: SocialSTGCNN | Predictor,
    scenes: Scenes,
    config: EvalConfig | None = None,
    device: str | torch.device | None = None,
) -> dict[str, float]:
    """ADE/FDE of the mean, minADE/minFDE over K samples and CV-baseline ADE/FDE, in metres.

    ``model``: a SocialSTGCNN, or a predictor (``dgsm.predictor``): the K samples come from its
    ``sample`` when it has one, else they are its ``predict``'s own. Runs on ``device`` (a
    module is moved there; the model's own, else the scenes', when None), in scene batches of
    ``config.batch_size``, with one generator seeded by ``config.seed``: the same seed gives
    the same figures.
    """
    config = config or EvalConfig()
    if device is not None:
        model = model.to(device)
    device = getattr(model, "device", scenes.device)
    draw = getattr(model, "sample", None)
    generator = torch.Generator(device=device).manual_seed(config.seed)
    names = ("ade", "fde", "min_ade", "min_fde", "cv_ade", "cv_fde")
    totals = dict.fromkeys(names, 0.0)
    n_agents = 0
    for batch in scenes.to(device).minibatches(config.batch_size, config.seed, shuffle=False):
        mask = batch.focal_mask() if config.focal_only else batch.mask
        weights = mask.to(batch.obs.dtype)
        prediction = (
            draw(batch, config.n_samples, generator) if callable(draw) else model.predict(batch)
        )
        cv = constant_velocity(batch.obs, batch.fut_frames)
        per_agent = (
            *agent_errors(prediction.mean, batch.fut),
            *agent_min_errors(prediction.samples, batch.fut),
            *agent_errors(cv, batch.fut),
        )
        for name, values in zip(names, per_agent, strict=True):
            totals[name] += float((values * weights).sum())
        n_agents += int(weights.sum())
    if n_agents == 0:
        raise ValueError("evaluate: scenes hold no agent to score")
    return {**{name: total / n_agents for name, total in totals.items()}, "n_agents": n_agents}
