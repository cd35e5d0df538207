"""Calibration of the weighted CKLD on seeded synthetic traffic (small and fast; the full-size
checks on simulated scenarios are ``python -m bench divergence``): it grows monotonically with a
controlled shift, and two samples of one distribution sit at a noise floor below every shift."""

from dataclasses import replace

import numpy as np
import pytest

from bench.divergence import HIGHWAY, synthetic_windows
from dgsm import divergence as div
from simloop.report import spearman

CONFIG = div.DivergenceConfig(
    n_components=5, hidden_sizes=(32, 32), min_cases=0, repeats=3, epochs=60, batch_size=128
)
"""A smaller MDN than the paper's, with the default repeats and early stopping."""
SHIFTS = (0.0, 4.0, 8.0, 12.0, 16.0)
"""Added to the speed range of the synthetic highway (m/s): the controlled shift."""


def _cases(shift: float, seed: int, n_windows: int = 300) -> div.DivergenceCases:
    traffic = replace(HIGHWAY, speed=(HIGHWAY.speed[0] + shift, HIGHWAY.speed[1] + shift))
    frames = CONFIG.obs_frames + CONFIG.fut_frames
    return div.build_cases(*synthetic_windows(traffic, n_windows, frames, seed), CONFIG, seed)


@pytest.fixture(scope="module")
def matrix():
    """The CKLD matrix of the 5 shifted variants (seed 0) and of the first and last again with
    seed 1 (no shift to their seed-0 twins)."""
    cases = [_cases(shift, seed=0) for shift in SHIFTS] + [
        _cases(SHIFTS[0], seed=1),
        _cases(SHIFTS[-1], seed=1),
    ]
    names = [f"shift {s}" for s in SHIFTS] + ["first again", "last again"]
    estimates = div.fit_scenarios(cases, CONFIG, list(range(len(cases))), names)
    assert all(all(e.converged) for e in estimates)
    return div.ckld_matrix(estimates, CONFIG, seed=0).weighted


def test_the_weighted_ckld_grows_monotonically_with_a_controlled_shift(matrix):
    to_first = matrix.mean[1 : len(SHIFTS), 0]
    assert spearman(SHIFTS[1:], to_first.tolist()) >= 0.9
    assert (np.diff(to_first) > 0).all()


def test_two_samples_of_one_distribution_sit_at_a_noise_floor_below_every_shift(matrix):
    n = len(SHIFTS)
    floor, other_floor = (
        (matrix.low[n, 0], matrix.high[n, 0]),
        (
            matrix.low[n + 1, n - 1],
            matrix.high[n + 1, n - 1],
        ),
    )
    assert floor[0] <= other_floor[1] and other_floor[0] <= floor[1]
    assert floor[1] < matrix.low[1:n, 0].min()
    assert matrix.low[n, 0] <= matrix.mean[n, 0] <= matrix.high[n, 0]
