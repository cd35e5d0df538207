"""Dynamic memory (paper, Sec. III-C): how many memory samples each past scenario gets.

D-GSM gives ``m_max = M_cl // (c - 1)`` samples to the past scenario most divergent from the
current one and ``m_r = m_max * wCKLD_{c,r} / max_r wCKLD_{c,r}`` to the others; GSM (and
D-GSM whenever the divergence is unreliable) gives every past scenario ``M_cl // (c - 1)``.

Rounding: ``m_max`` is floored, so the allocations never sum to more than ``M_cl``; each
``m_r`` is rounded half up (``floor(x + 0.5)``), so the most divergent scenario gets exactly
``m_max``; every past scenario gets at least one sample. A weighted CKLD below zero (Monte
Carlo noise around identical scenarios) counts as zero divergence.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


class DgsmError(ValueError):
    """Bad input to the learner; the message is one line naming the parameter and the problem."""


def _check_budget(n_past: int, m_cl: int) -> int:
    """``m_max = m_cl // n_past`` in samples, after checking both counts."""
    if int(n_past) != n_past or n_past < 1:
        raise DgsmError(f"memory allocation: need at least one past scenario, got {n_past}")
    if int(m_cl) != m_cl or m_cl < n_past:
        raise DgsmError(
            f"memory allocation: m_cl={m_cl} must be an integer >= the {n_past} past scenarios"
        )
    return int(m_cl) // int(n_past)


def equal_memory(n_past: int, m_cl: int) -> list[int]:
    """GSM allocation: ``M_cl // (c - 1)`` samples for each of the ``n_past`` past scenarios."""
    return [_check_budget(n_past, m_cl)] * int(n_past)


def allocate_memory(weighted_ckld: Sequence[float] | np.ndarray, m_cl: int) -> list[int]:
    """D-GSM allocation: samples per past scenario, proportional to its weighted CKLD (nats)."""
    divergence = np.asarray(weighted_ckld, dtype=np.float64).reshape(-1)
    m_max = _check_budget(len(divergence), m_cl)
    if not np.isfinite(divergence).all():
        bad = int(np.argmax(~np.isfinite(divergence)))
        raise DgsmError(f"memory allocation: weighted_ckld[{bad}]={divergence[bad]} is not finite")
    divergence = np.maximum(divergence, 0.0)
    largest = float(divergence.max())
    if largest == 0.0:
        return equal_memory(len(divergence), m_cl)
    return [max(1, math.floor(m_max * float(d) / largest + 0.5)) for d in divergence]
