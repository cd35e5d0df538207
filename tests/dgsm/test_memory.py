"""Dynamic memory allocation: m_max to the most divergent past scenario, the rest in proportion."""

import warnings
from dataclasses import replace

import numpy as np
import pytest

from dgsm import divergence as div
from dgsm.errors import DgsmError
from dgsm.memory import allocate_memory, equal_memory, plan_memory
from dgsm.repository import ScenarioRepository
from dgsm.strategies import make_strategy
from dgsm.trainer import TrainConfig
from tests.dgsm.scripted import divergence_report


def test_most_divergent_scenario_gets_m_max_and_others_in_proportion():
    # m_max = 3500 // 3 = 1166 to the most divergent (8.0); 1166 * 2/8 = 291.5 rounds half up
    # to 292; 1166 * 4/8 = 583 exactly.
    assert allocate_memory([2.0, 8.0, 4.0], m_cl=3500) == [292, 1166, 583]


def test_allocation_never_exceeds_the_budget_and_gives_each_at_least_one():
    divergence = [1e-9, 3.0, 0.0, 2.999, 1.5]
    allocation = allocate_memory(divergence, m_cl=101)
    assert sum(allocation) <= 101
    assert min(allocation) >= 1
    assert all(isinstance(m, int) for m in allocation)


def test_rounding_is_half_up():
    # m_max = 10; 10 * 1/4 = 2.5 rounds to 3, 10 * 3/4 = 7.5 rounds to 8
    assert allocate_memory([1.0, 3.0, 4.0], m_cl=30) == [3, 8, 10]


def test_negative_monte_carlo_noise_counts_as_zero_divergence():
    assert allocate_memory([-0.2, 5.0], m_cl=100) == [1, 50]


def test_all_equal_or_all_zero_divergence_gives_equal_allocation():
    assert allocate_memory([2.0, 2.0, 2.0], m_cl=3500) == equal_memory(3, 3500)
    assert allocate_memory([0.0, -0.1], m_cl=100) == [50, 50]


def test_equal_memory_is_gsm_allocation():
    assert equal_memory(4, 3500) == [875, 875, 875, 875]
    assert equal_memory(3, 100) == [33, 33, 33]
    assert equal_memory(3, 3) == [1, 1, 1]  # the smallest budget: one sample each


def test_a_column_of_divergences_counts_as_one_per_past_scenario():
    # [[2], [1]] is two past scenarios: m_max = 10 // 2 = 5, then 5 and 5 * 1 / 2 + 0.5 -> 3.
    assert allocate_memory([[2.0], [1.0]], 10) == [5, 3]


@pytest.mark.parametrize(
    ("divergence", "m_cl", "fragment"),
    [
        ([], 100, "at least one past scenario"),
        ([1.0, 2.0], 1, "m_cl=1"),
        ([1.0, float("nan")], 100, "weighted_ckld[1]"),
        ([1.0, float("inf")], 100, "weighted_ckld[1]"),
        ([1.0], 10.5, "m_cl=10.5"),
    ],
)
def test_bad_input_raises_one_line_naming_the_parameter(divergence, m_cl, fragment):
    with pytest.raises(DgsmError, match=r"^[^\n]*$") as error:
        allocate_memory(divergence, m_cl)
    assert fragment in str(error.value)


# plan_memory: which past scenarios get memory, how much, and why, with the divergence stubbed


def _repository() -> ScenarioRepository:
    """a (30 samples), c (the current scenario) and b (10 samples), 40 cases each."""
    repository = ScenarioRepository(total_samples=120, seed=0)
    cases = {"condition": np.zeros((40, 3)), "future": np.zeros((40, 2))}
    for name, n in (("a", 30), ("c", 5), ("b", 10)):
        repository.add(name, {"x": np.zeros((n, 1))}, cases)
    return repository


class _Estimates:
    def __init__(self, config):
        self.asked, self.config = [], config

    def estimates(self, names, case_sets, config):
        assert config is self.config
        self.asked.extend((n, len(c.condition)) for n, c in zip(names, case_sets, strict=True))
        return list(names)


def _plan(strategy: str, monkeypatch, report=None, current_cases=True, **train):
    calls = []

    def measure(current, past, config, seed):
        assert current == "c" and config is cfg.divergence and seed == 3
        calls.append(past)
        warnings.warn(div.DivergenceWarning("a scripted warning"), stacklevel=1)
        return report

    monkeypatch.setattr(div, "measure_divergence", measure)
    cfg = TrainConfig(strategy=strategy, memory_cl=40, **train)
    logged: list[str] = []
    cases = div.DivergenceCases(np.zeros((50, 3)), np.zeros((50, 2))) if current_cases else None
    estimates = _Estimates(cfg.divergence)
    plan = plan_memory(
        make_strategy(strategy),
        _repository(),
        "c",
        cases,
        cfg,
        cfg.divergence,
        seed=3,
        log=logged.append,
        estimates=estimates,
    )
    return plan, calls, logged, estimates


def _report(weighted, reliable=True):
    reason = "" if reliable else "a: 30 divergence cases < min_cases=6000"
    report = divergence_report(weighted, (50, 40, 40), reliable, reason)
    half, double = (div.Spread(report.weighted.mean * f, 0, 0) for f in (0.5, 2.0))
    return replace(report, to_past=half, from_past=double, heldout_nll=(-3.0, -2.0, -1.0))


def test_dgsm_allocates_by_the_measured_divergence_capped_by_what_each_scenario_kept(monkeypatch):
    plan, calls, logged, estimates = _plan("dgsm", monkeypatch, _report([1.2345678, 4.0]))
    # the current scenario (slot 1) gets none; b, the most divergent, gets m_max = 40 // 2 = 20
    # but kept only 10; a gets 20 * 1.23457 / 4 = 6.17, rounded to 6
    assert plan.past == [0, 2] and plan.allocation == [6, 10]
    # divergences to 5 decimals: 1.2345678, its half 0.6172839 and double 2.4691356
    assert plan.weighted_ckld == [1.23457, 4.0] and plan.to_past == [0.61728, 2.0]
    assert plan.from_past == [2.46914, 8.0]
    assert plan.weighted_interval == [[1.11111, 1.35802], [3.6, 4.4]]
    assert plan.heldout_nll == -3.0
    assert not plan.fallback and plan.reason == ""
    assert calls == [["a", "b"]] and estimates.asked == [("c", 50), ("a", 40), ("b", 40)]
    assert logged == ["    warning: a scripted warning"]


def test_dgsm_splits_equally_and_says_why_when_the_divergence_is_unreliable(monkeypatch):
    plan, _, logged, _ = _plan("dgsm", monkeypatch, _report([1.0, 4.0], reliable=False))
    # equal: 40 // 2 = 20 each, b capped at the 10 it kept
    assert plan.allocation == [20, 10] and plan.weighted_ckld == [1.0, 4.0]
    assert plan.fallback and plan.reason == "a: 30 divergence cases < min_cases=6000"
    assert logged[-1] == "    a: 30 divergence cases < min_cases=6000: equal memory allocation"


def test_dgsm_without_cases_splits_equally_and_measures_nothing(monkeypatch):
    plan, calls, logged, _ = _plan("dgsm", monkeypatch, current_cases=False)
    assert plan.allocation == [20, 10] and plan.weighted_ckld == [] and calls == []
    assert plan.fallback and plan.reason == "divergence not measured yet" and logged == []


def test_gsm_splits_equally_without_measuring_and_memory_per_task_overrides(monkeypatch):
    plan, calls, _, _ = _plan("gsm", monkeypatch)
    assert plan.allocation == [20, 10] and calls == []
    assert not plan.fallback and plan.reason == "" and plan.weighted_ckld == []
    plan, _, _, _ = _plan("gsm", monkeypatch, memory_per_task=7)
    assert plan.allocation == [7, 7]
    plan, _, _, _ = _plan("vanilla", monkeypatch, memory_per_task=7)
    assert plan.allocation == [0, 0]
