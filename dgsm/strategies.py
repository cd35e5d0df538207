"""Continual-learning strategies: one small class each, behind ``STRATEGIES``.

A strategy decides three things: how much memory each past scenario gets (``allocate``),
what the current scenario trains on (``training_set``), and how one optimiser step's
gradient is formed from the current batch and the memories (``backward``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from dgsm.data import Scenes
from dgsm.errors import DgsmError
from dgsm.gem import (
    Constrain,
    GemConfig,
    ProjectionCounters,
    agem_project,
    flat_gradient,
    past_gradients,
    project_gradient,
    trainable_parameters,
    write_flat_gradient,
)
from dgsm.memory import allocate_memory, equal_memory
from dgsm.model import SocialSTGCNN
from dgsm.plugins import named_class


def concat_scenes(parts: Sequence[Scenes]) -> Scenes:
    """One Scenes holding ``parts`` in order, padded to the widest agent count."""
    width = max(p.obs.shape[1] for p in parts)

    def pad(x: torch.Tensor) -> torch.Tensor:
        extra = width - x.shape[1]
        return x if extra == 0 else torch.nn.functional.pad(x, (0, 0, 0, 0, 0, extra))

    return Scenes(
        torch.cat([pad(p.obs) for p in parts]),
        torch.cat([pad(p.fut) for p in parts]),
        torch.cat([torch.nn.functional.pad(p.mask, (0, width - p.mask.shape[1])) for p in parts]),
    )


@dataclass
class StepContext:
    """What a strategy may use in one step: memories of past scenarios and its counters."""

    memories: list[Scenes]
    gem: GemConfig
    counters: ProjectionCounters
    generator: torch.Generator
    batch_size: int
    constrain: Constrain | None = None
    """Set by a projecting strategy's ``backward``: the same projection for the optimiser's
    final update direction (``ProjectedAdam``), against this step's past gradients."""


@dataclass
class Strategy:
    """Vanilla fine-tuning: the current scenario only, no memory."""

    name: str = "vanilla"
    uses_memory: bool = False
    uses_divergence: bool = False
    trains_on_past: bool = False
    """True when ``training_set`` takes the past scenarios' full training sets (joint)."""
    notes: list[str] = field(default_factory=list)

    def allocate(self, n_past: int, m_cl: int, weighted_ckld: Sequence[float] | None) -> list[int]:
        """Memory samples per past scenario (none for strategies without memory)."""
        return [0] * n_past

    def training_set(self, current: Scenes, past_train: Sequence[Scenes]) -> Scenes:
        """What the current scenario trains on: its own training samples."""
        return current

    def backward(self, model: SocialSTGCNN, batch: Scenes, ctx: StepContext) -> torch.Tensor:
        """Fill ``.grad`` for one step; returns the batch loss (before any projection)."""
        loss = model.loss(batch)
        loss.backward()
        return loss


@dataclass
class Joint(Strategy):
    """Joint training: every seen scenario's full training set (an upper bound, no memory limit)."""

    name: str = "joint"
    trains_on_past: bool = True

    def training_set(self, current: Scenes, past_train: Sequence[Scenes]) -> Scenes:
        """All training samples of every scenario seen so far."""
        return concat_scenes([*past_train, current])


@dataclass
class Replay(Strategy):
    """Experience replay: GSM's equal memory mixed into every batch, no projection."""

    name: str = "replay"
    uses_memory: bool = True

    def allocate(self, n_past, m_cl, weighted_ckld):
        """``M_cl / (c - 1)`` samples per past scenario."""
        return equal_memory(n_past, m_cl) if n_past else []

    def backward(self, model, batch, ctx):
        """Loss over the batch plus an equal number of seeded memory samples."""
        if not ctx.memories:
            return super().backward(model, batch, ctx)
        pool = concat_scenes(ctx.memories)
        pick = torch.randint(len(pool), (len(batch),), generator=ctx.generator)
        loss = model.loss(concat_scenes([batch, pool[pick.to(pool.device)].trimmed()]))
        loss.backward()
        return loss


@dataclass
class AGem(Replay):
    """A-GEM: the step may not increase the loss on a seeded batch of the pooled memory."""

    name: str = "agem"

    def backward(self, model, batch, ctx):
        """Gradient of the batch, projected against the mean memory gradient if they conflict."""
        loss = Strategy.backward(self, model, batch, ctx)
        if not ctx.memories:
            return loss
        pool = concat_scenes(ctx.memories)
        pick = torch.randint(len(pool), (min(len(pool), ctx.batch_size),), generator=ctx.generator)
        reference = pool[pick.to(pool.device)].trimmed()
        params = trainable_parameters(model)
        past = past_gradients(model, [lambda: model.loss(reference)], params)
        g = flat_gradient(params)
        ctx.counters.calls += 1
        if torch.dot(g, past[0]) < 0:
            ctx.counters.projections += 1
            write_flat_gradient(params, agem_project(g, past))
        ctx.constrain = lambda direction: agem_project(direction, past)
        return loss


@dataclass
class Gsm(Replay):
    """GSM: GEM projection with one constraint per past scenario on equal memory."""

    name: str = "gsm"

    def backward(self, model, batch, ctx):
        """Gradient of the batch projected so no past scenario's memory loss increases."""
        loss = Strategy.backward(self, model, batch, ctx)
        if not ctx.memories:
            return loss
        params = trainable_parameters(model)
        closures = [lambda m=m: model.loss(m) for m in ctx.memories]
        past = past_gradients(model, closures, params)
        g = flat_gradient(params)
        projected = project_gradient(
            g, past, ctx.gem.margin, ctx.gem.eps, ctx.gem.solver, ctx.counters
        )
        if projected is not g:
            write_flat_gradient(params, projected)
        ctx.constrain = lambda direction: project_gradient(
            direction, past, ctx.gem.margin, ctx.gem.eps, ctx.gem.solver
        )
        return loss


@dataclass
class DGsm(Gsm):
    """D-GSM: GSM whose memory per past scenario follows its weighted CKLD to the current one."""

    name: str = "dgsm"
    uses_divergence: bool = True

    def allocate(self, n_past, m_cl, weighted_ckld):
        """m_r = m_max * wCKLD_r / max wCKLD; equal memory when the divergence is unreliable."""
        if not n_past:
            return []
        if weighted_ckld is None:
            return equal_memory(n_past, m_cl)
        return allocate_memory(weighted_ckld, m_cl)


STRATEGIES: dict[str, type[Strategy]] = {
    "vanilla": Strategy,
    "joint": Joint,
    "replay": Replay,
    "agem": AGem,
    "gsm": Gsm,
    "dgsm": DGsm,
}


def make_strategy(name: str) -> Strategy:
    """The strategy registered as ``name``, or a user's named ``package.module:Class`` (a
    subclass of Strategy, made with no arguments); DgsmError saying what is wrong otherwise."""
    if ":" in name:
        return _user_strategy(name)
    if name not in STRATEGIES:
        raise DgsmError(
            f"unknown strategy {name!r}; valid strategies: {', '.join(STRATEGIES)}, or "
            f"package.module:Class"
        )
    return STRATEGIES[name]()


def _user_strategy(name: str) -> Strategy:
    """The Strategy subclass ``package.module:Class`` names, made with no arguments."""
    found = named_class(name, "strategy")
    if not issubclass(found, Strategy):
        raise DgsmError(f"strategy {name!r}: {found.__name__} is not a dgsm.strategies.Strategy")
    return found()
