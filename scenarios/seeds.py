"""Seeds of the scenarios package: every random choice derives its own seed from the user's
seed and a named tag, so the same command with the same seed gives the same scenarios and no
two uses share a stream of random numbers.

``derive_seed(seed, *tags)`` hashes with numpy's ``SeedSequence``; ``rng(seed, tag)`` is a
generator for one use. Stream items and highway-env episodes are numbered, not tagged: item
``i`` of a stream seeded ``s`` has seed ``derive_seed(s, i)``, and so has episode ``i`` of a
highway-env run seeded ``s``.
"""

from __future__ import annotations

import numpy as np

VARIATION = 0x5CE7
"""Drawing a spec's unset parameters (``Spec.resolve``)."""
WINDOW_CHOICE = 0x57A
"""Choosing which windows a scenario keeps when it has more than ``samples_per_scenario``."""
ENDLESS_CHOICE = 0xE5D
"""The random scenario choices of an endless stream."""
SUMO_DEMAND = 0xDE3A
"""SUMO demand generation (routes, vehicle types)."""
SUMO_RUN = 0x5E3D
"""One SUMO run (``--seed``), numbered by restart."""


def derive_seed(seed: int, *tags: int, bits: int = 32) -> int:
    """A seed in [0, 2**bits) derived from ``seed`` and ``tags``; SUMO takes ``bits=31``."""
    return int(np.random.SeedSequence([seed, *tags]).generate_state(1)[0] >> (32 - bits))


def rng(seed: int, tag: int) -> np.random.Generator:
    """The random generator of the use ``tag`` for ``seed``."""
    return np.random.default_rng([seed, tag])
