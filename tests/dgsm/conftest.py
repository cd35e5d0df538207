"""Spies shared by the learner's tests."""

import pytest

from dgsm import divergence as div
from dgsm.strategies import Strategy


@pytest.fixture
def fit_counts(monkeypatch) -> list[int]:
    """Every MDN fit_mdns trains, recorded by its number of cases."""
    calls: list[int] = []
    original = div.fit_mdns

    def counted(case_sets, config, fit_seeds, resample=False):
        calls.extend(len(cases) for cases in case_sets)
        return original(case_sets, config, fit_seeds, resample)

    monkeypatch.setattr(div, "fit_mdns", counted)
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
