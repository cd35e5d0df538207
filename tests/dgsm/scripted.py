"""A scripted divergence measurement for the learner's tests."""

import numpy as np

from dgsm import divergence as div


def divergence_report(
    weighted, n_cases: tuple[int, ...], reliable: bool = True, reason: str = ""
) -> div.DivergenceReport:
    """A report of ``weighted`` (nats per past scenario) in every direction, its intervals
    +-10 %, held-out NLL -1 for every scenario."""
    weighted = np.asarray(weighted, dtype=float)
    spread = div.Spread(weighted, 0.9 * weighted, 1.1 * weighted)
    return div.DivergenceReport(
        spread,
        spread,
        spread,
        np.zeros(len(weighted)),
        tuple(n_cases),
        (-1.0,) * len(n_cases),
        reliable,
        reason,
    )
