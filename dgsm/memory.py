"""Dynamic memory (paper, Sec. III-C): how many memory samples each past scenario gets.

D-GSM gives ``m_max = M_cl // (c - 1)`` samples to the past scenario most divergent from the
current one and ``m_r = m_max * wCKLD_{c,r} / max_r wCKLD_{c,r}`` to the others; GSM (and
D-GSM whenever the divergence is unreliable) gives every past scenario ``M_cl // (c - 1)``.

Rounding: ``m_max`` is floored, so the allocations never sum to more than ``M_cl``; each
``m_r`` is rounded half up (``floor(x + 0.5)``), so the most divergent scenario gets exactly
``m_max``; every past scenario gets at least one sample. A weighted CKLD below zero (Monte
Carlo noise around identical scenarios) counts as zero divergence.

``plan_memory`` is where a learner (offline ``ContinualRunner``, online ``OnlineLearner``)
measures the divergence and turns it into a ``MemoryPlan``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from dgsm import divergence as div
from dgsm import seeds
from dgsm.errors import DgsmError
from dgsm.repository import ScenarioRepository
from dgsm.seeds import derived_seed

if TYPE_CHECKING:
    from dgsm.strategies import Strategy
    from dgsm.trainer import TrainConfig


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


@dataclass
class MemoryPlan:
    """Memory for the past scenarios (repository slots ``past``) and the divergence behind it.

    ``to_past[r]`` = CKLD(p_c || p_r), ``from_past[r]`` = CKLD(p_r || p_c) and
    ``weighted_ckld[r]`` in nats (means over the divergence repeats), empty when the strategy
    measures no divergence; ``weighted_interval[r]`` = [low, high] over the repeats;
    ``heldout_nll`` the current scenario's MDN held-out NLL (nats); ``fallback`` is True when the
    divergence was not measured or unreliable and memory was split equally instead, and
    ``reason`` says which.
    """

    past: list[int]
    allocation: list[int]
    weighted_ckld: list[float] = field(default_factory=list)
    to_past: list[float] = field(default_factory=list)
    from_past: list[float] = field(default_factory=list)
    weighted_interval: list[list[float]] = field(default_factory=list)
    heldout_nll: float | None = None
    fallback: bool = False
    reason: str = ""


@dataclass(frozen=True)
class DivergenceRequest:
    """What measuring the divergence for an allocation takes: the cases of the current scenario
    and of each past one (``names`` and ``case_sets`` current first), the config and the seed.
    Plain data, so that another process can measure it (``measure_request``)."""

    names: tuple[str, ...]
    case_sets: tuple[div.DivergenceCases, ...]
    config: div.DivergenceConfig
    seed: int


@dataclass(frozen=True)
class DivergenceMeasurement:
    """What an allocation needs of a measured divergence (see ``MemoryPlan`` for the fields;
    ``warnings``: the DivergenceWarnings the measurement raised, as text)."""

    weighted_ckld: list[float]
    weighted_interval: list[list[float]]
    to_past: list[float]
    from_past: list[float]
    heldout_nll: float
    reliable: bool
    reason: str
    warnings: list[str]


def divergence_request(
    repository: ScenarioRepository,
    current: str,
    current_cases: div.DivergenceCases,
    div_cfg: div.DivergenceConfig,
    seed: int,
) -> DivergenceRequest:
    """The measurement of ``current`` (its cases given) against every other stored scenario."""
    past = [r for r, name in enumerate(repository.names) if name != current]
    return DivergenceRequest(
        (current, *(repository.names[r] for r in past)),
        (current_cases, *(div.DivergenceCases(**repository.cases(r)) for r in past)),
        div_cfg,
        seed,
    )


def measure_request(
    request: DivergenceRequest, estimates: div.EstimateCache
) -> DivergenceMeasurement:
    """Measure a request, with the MDNs from ``estimates`` (only changed cases are refitted).
    The result depends on the request alone: an estimate's seed derives from its cases."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", div.DivergenceWarning)
        fitted = estimates.estimates(request.names, request.case_sets, request.config)
        report = div.measure_divergence(fitted[0], fitted[1:], request.config, request.seed)
    return DivergenceMeasurement(
        report.weighted.mean.round(5).tolist(),
        report.weighted.intervals(),
        report.to_past.mean.round(5).tolist(),
        report.from_past.mean.round(5).tolist(),
        report.heldout_nll[0],
        report.reliable,
        report.reason,
        [str(warning.message) for warning in caught],
    )


def plan_memory(
    strategy: Strategy,
    repository: ScenarioRepository,
    current: str,
    current_cases: div.DivergenceCases | None,
    cfg: TrainConfig,
    div_cfg: div.DivergenceConfig,
    seed: int,
    log: Callable[[str], None] | None = None,
    estimates: div.EstimateCache | None = None,
) -> MemoryPlan:
    """Measure divergence (D-GSM) and allocate memory to every stored scenario but ``current``.

    Without ``current_cases`` nothing is measured and D-GSM takes its equal-split fallback.
    The MDNs come from ``estimates`` (a fresh cache when None: the same result, since an
    estimate's seed derives from its cases), so only changed cases are refitted, all together.
    """
    measurement = None
    past = any(name != current for name in repository.names)
    if past and strategy.uses_divergence and current_cases is not None:
        if estimates is None:
            estimates = div.EstimateCache(derived_seed(cfg.seed, seeds.ESTIMATES))
        request = divergence_request(repository, current, current_cases, div_cfg, seed)
        measurement = measure_request(request, estimates)
    return plan_from(strategy, repository, current, measurement, cfg, log)


def plan_from(
    strategy: Strategy,
    repository: ScenarioRepository,
    current: str,
    measurement: DivergenceMeasurement | None,
    cfg: TrainConfig,
    log: Callable[[str], None] | None = None,
) -> MemoryPlan:
    """The allocation to every stored scenario but ``current``: from ``measurement`` when it is
    reliable, else (or when None: not measured yet) D-GSM's equal-split fallback."""
    log = log or (lambda message: None)
    past = [r for r, name in enumerate(repository.names) if name != current]
    plan = MemoryPlan(past, [], fallback=bool(past) and strategy.uses_divergence)
    if plan.fallback:
        plan.reason = "divergence not measured yet"
    measured = None
    if past and strategy.uses_divergence and measurement is not None:
        for warning in measurement.warnings:
            log(f"    warning: {warning}")
        plan.weighted_ckld = measurement.weighted_ckld
        plan.weighted_interval = measurement.weighted_interval
        plan.to_past = measurement.to_past
        plan.from_past = measurement.from_past
        plan.heldout_nll = measurement.heldout_nll
        plan.fallback = not measurement.reliable
        if plan.fallback:
            plan.reason = measurement.reason
            log(f"    {plan.reason}: equal memory allocation")
        else:
            plan.reason = ""
            measured = plan.weighted_ckld
    allocation = strategy.allocate(len(past), cfg.memory_cl, measured)
    if cfg.memory_per_task is not None and strategy.uses_memory:
        allocation = [cfg.memory_per_task] * len(past)
    plan.allocation = [min(m, repository.kept(r)) for m, r in zip(allocation, past, strict=True)]
    return plan
