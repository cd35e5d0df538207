"""Dynamic memory allocation: m_max to the most divergent past scenario, the rest in proportion."""

import pytest

from dgsm.errors import DgsmError
from dgsm.memory import allocate_memory, equal_memory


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
