"""Seeds of the learner: every random part of a run (model initialisation, minibatches, memory
sampling, divergence fits...) derives its seed from the run's seed and a named tag, so the same
command with the same seed gives the same results and no two parts share random numbers.

``derived_seed(seed, TAG, *index)`` hashes with numpy's ``SeedSequence``; the index words
(scenario, epoch, pair...) tell the repeats of one use apart.
"""

from __future__ import annotations

import numpy as np

MODEL_INIT = 0
"""Initial weights of the base model."""
REPOSITORY = 1
"""Which samples and cases the scenario repository keeps."""
MEMORY_PLAN = 2
"""Divergence measurement and memory allocation for one scenario."""
EVALUATION = 3
"""Sampled paths of the offline test evaluation (minADE@K)."""
TRAIN_DRAWS = 4
"""Random draws of training (memory batches)."""
MINIBATCHES = 5
"""Minibatch order of one epoch."""
DIVERGENCE_MATRIX = 7
"""The weighted CKLD of one scenario against the others (``simloop divergence``)."""
ESTIMATES = 8
"""Fitting the MDN of one scenario."""
HOLDOUT_BUFFER = 9
"""Which held-out windows of one scenario are kept."""
CASES = 10
"""Building the divergence cases of one scenario."""
RECENT_WINDOWS = 11
"""Which recent training windows an online step keeps."""
TRAFFIC_RESERVOIR = 12
"""The reservoir of the current scenario's divergence cases online."""


def derived_seed(seed: int, *path: int, bits: int = 32) -> int:
    """A seed in [0, 2**bits) for one part of the run (``path``: tag, then index words);
    ``bits=63`` for torch generators that take 64-bit seeds."""
    if bits <= 32:
        return int(np.random.SeedSequence([seed, *path]).generate_state(1)[0] >> (32 - bits))
    state = np.random.SeedSequence([seed, *path]).generate_state(2, np.uint64)[0]
    return int(state >> np.uint64(64 - bits))


MDN_INIT = 0
"""Within one MDN fit: the initial weights."""
MDN_SHUFFLE = 1
"""Within one MDN fit: the minibatch order."""
MONTE_CARLO = 2
"""Within one CKLD: the Monte-Carlo draws."""
MEASURE_FIT = 0
"""Within one divergence measurement: fitting scenario ``index`` (0 the current one)."""
MEASURE_PAIR = 1
"""Within one divergence measurement: the CKLDs between the current and past scenario ``r``."""
MDN_SPLIT = 3
"""Within one MDN fit: the held-out cases and the bootstrap resample of the rest."""
MDN_REPEAT = 4
"""Within one scenario's estimate: repeat r (its MDN fit)."""
