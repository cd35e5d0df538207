"""Spies shared by the learner's tests."""

import pytest

from dgsm import divergence as div
from dgsm.strategies import Strategy


@pytest.fixture
def fit_counts(monkeypatch) -> list[int]:
    """Every fit_mdn call (one per MDN trained), recorded by its number of cases."""
    calls: list[int] = []
    original = div.fit_mdn

    def counted(cases, config, seed):
        calls.append(len(cases))
        return original(cases, config, seed)

    monkeypatch.setattr(div, "fit_mdn", counted)
    return calls


@pytest.fixture
def backward_batches(monkeypatch) -> list:
    """Every batch a strategy's backward receives, in order."""
    batches = []
    original = Strategy.backward

    def spy(self, model, batch, ctx):
        batches.append(batch)
        return original(self, model, batch, ctx)

    monkeypatch.setattr(Strategy, "backward", spy)
    return batches


@pytest.fixture
def backward_memories(monkeypatch) -> list:
    """The memories (``ctx.memories``) of every step a strategy's backward takes, in order."""
    memories = []
    original = Strategy.backward

    def spy(self, model, batch, ctx):
        memories.append(list(ctx.memories))
        return original(self, model, batch, ctx)

    monkeypatch.setattr(Strategy, "backward", spy)
    return memories
