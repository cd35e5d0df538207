"""A user's strategy for the tests, named on the command line as
``tests.dgsm.user_strategy:CountingStrategy``."""

from dataclasses import dataclass
from typing import ClassVar

from dgsm.strategies import Strategy


@dataclass
class CountingStrategy(Strategy):
    """Vanilla fine-tuning that records, class-wide, the scenes of each batch it trained on."""

    name: str = "counting"
    batches: ClassVar[list[int]] = []

    def backward(self, model, batch, ctx):
        CountingStrategy.batches.append(len(batch.mask))
        return super().backward(model, batch, ctx)


class NotAStrategy:
    """Has the name, but is no Strategy."""
