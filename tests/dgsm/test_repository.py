"""Scenario repository: M // c per scenario, nested seeded subsets, recurrence, checkpoints."""

import numpy as np
import pytest

from dgsm.errors import DgsmError
from dgsm.repository import ScenarioRepository


def samples(n: int, offset: int = 0) -> dict[str, np.ndarray]:
    """Rows whose content identifies them: ``row`` [n] and ``obs`` [n, 2, 2] = row id."""
    ids = np.arange(offset, offset + n)
    return {"row": ids, "obs": np.repeat(ids[:, None, None], 4, axis=1).reshape(n, 2, 2) * 1.0}


def kept_ids(repo: ScenarioRepository, scenario) -> set[int]:
    return set(repo.samples(scenario)["row"].tolist())


def test_each_scenario_keeps_m_over_c_samples():
    repo = ScenarioRepository(total_samples=1000, seed=0)
    repo.add("a", samples(800))
    assert repo.kept("a") == 800
    repo.add("b", samples(700, 10_000))
    assert [repo.kept(n) for n in "ab"] == [500, 500]
    repo.add("c", samples(200, 20_000))
    assert repo.capacity() == 333
    assert [repo.kept(n) for n in "abc"] == [333, 333, 200]
    assert repo.names == ["a", "b", "c"]


def test_shrinking_keeps_a_subset_of_what_was_kept():
    repo = ScenarioRepository(total_samples=900, seed=4)
    repo.add("a", samples(2000))
    history = [kept_ids(repo, "a")]
    for name in "bcd":
        repo.add(name, samples(2000, 10_000 * (len(history) + 1)))
        history.append(kept_ids(repo, "a"))
    for before, after in zip(history, history[1:], strict=False):
        assert after < before
    assert len(history[-1]) == 900 // 4


def test_rows_stay_aligned_across_arrays_and_origins_point_at_the_input():
    repo = ScenarioRepository(total_samples=50, seed=1)
    data = samples(120, offset=7)
    repo.add("a", data)
    kept = repo.samples("a")
    np.testing.assert_array_equal(kept["obs"][:, 0, 0], kept["row"])
    origin = repo.origin("a")
    np.testing.assert_array_equal(origin[:, 0], 0)
    np.testing.assert_array_equal(data["row"][origin[:, 1]], kept["row"])


@pytest.mark.determinism
def test_same_seed_same_subset_other_seed_differs():
    def build(seed):
        repo = ScenarioRepository(total_samples=100, seed=seed)
        repo.add("a", samples(500))
        repo.add("b", samples(500, 1000))
        return repo

    assert kept_ids(build(3), "a") == kept_ids(build(3), "a")
    assert kept_ids(build(3), "a") != kept_ids(build(4), "a")


def test_memory_is_a_fixed_prefix_of_the_kept_samples():
    repo = ScenarioRepository(total_samples=300, seed=2)
    repo.add("a", samples(1000))
    repo.add("b", samples(1000, 5000))
    first = repo.memory("a", 40)
    assert len(first["row"]) == 40
    np.testing.assert_array_equal(first["row"], repo.memory(0, 40)["row"])
    np.testing.assert_array_equal(repo.memory("a", 10)["row"], first["row"][:10])
    assert set(first["row"].tolist()) <= kept_ids(repo, "a")
    first["row"][:] = -1
    assert (repo.memory("a", 40)["row"] >= 0).all()


@pytest.mark.parametrize(("scenario", "m"), [("a", 151), ("a", -1), ("a", 2.5), ("zz", 1), (5, 1)])
def test_bad_memory_requests_raise(scenario, m):
    repo = ScenarioRepository(total_samples=300, seed=2)
    repo.add("a", samples(1000))
    repo.add("b", samples(1000, 5000))
    with pytest.raises(DgsmError, match=r"^[^\n]*$"):
        repo.memory(scenario, m)


def test_recurring_scenario_merges_into_its_slot():
    repo = ScenarioRepository(total_samples=400, seed=5)
    repo.add("a", samples(1000))
    repo.add("b", samples(1000, 10_000))
    before = kept_ids(repo, "a")
    slot = repo.add("a", samples(1000, 20_000))
    assert slot == 0 and len(repo) == 2 and repo.names == ["a", "b"]
    after = kept_ids(repo, "a")
    assert len(after) == 200
    old_after = {i for i in after if i < 10_000}
    assert old_after <= before
    assert old_after and len(old_after) < len(after)
    visits = repo.origin("a")[:, 0]
    assert set(visits.tolist()) == {0, 1}


def test_recurrence_keeps_each_pool_row_equally_likely():
    fractions = []
    for seed in range(40):
        repo = ScenarioRepository(total_samples=100, seed=seed)
        repo.add("a", samples(100))
        repo.add("a", samples(300, 1000))
        fractions.append(np.mean(repo.samples("a")["row"] < 1000))
    assert np.mean(fractions) == pytest.approx(100 / 400, abs=0.03)


def test_recurrence_with_other_arrays_raises_and_leaves_the_repository_unchanged():
    repo = ScenarioRepository(total_samples=100, seed=0)
    repo.add("a", samples(50), cases={"condition": np.zeros((80, 3))})
    state = repo.state_dict()
    with pytest.raises(DgsmError, match="differ"):
        repo.add("a", samples(50), cases={"condition": np.zeros((80, 4))})
    with pytest.raises(DgsmError, match="row counts"):
        repo.add("c", {"row": np.arange(3), "obs": np.zeros((4, 2, 2))})
    assert repo.names == ["a"]
    after = repo.state_dict()
    assert state.keys() == after.keys()
    for key in state:
        np.testing.assert_array_equal(state[key], after[key])


def test_cases_have_their_own_limit():
    repo = ScenarioRepository(total_samples=100, seed=0, total_cases=12_000)
    cases = {"condition": np.zeros((9000, 3), np.float32), "future": np.zeros((9000, 4))}
    repo.add("a", samples(500), cases=cases)
    repo.add("b", samples(500, 1000), cases=cases)
    assert repo.kept("a") == 50
    assert repo.kept("a", "cases") == 6000
    assert repo.cases("b")["condition"].shape == (6000, 3)
    assert ScenarioRepository(total_samples=10, seed=0).capacity("cases") == 10


def test_state_dict_round_trips_through_npz_without_pickle(tmp_path):
    repo = ScenarioRepository(total_samples=200, seed=9, total_cases=300)
    repo.add("a", samples(500), cases={"condition": np.random.default_rng(0).normal(size=(400, 5))})
    repo.add("b", samples(500, 1000))
    path = tmp_path / "repo.npz"
    np.savez(path, **repo.state_dict())
    with np.load(path, allow_pickle=False) as stored:
        restored = ScenarioRepository.from_state_dict(stored)
    assert restored.names == repo.names
    for name in repo.names:
        for key, values in repo.samples(name).items():
            np.testing.assert_array_equal(restored.samples(name)[key], values)
        np.testing.assert_array_equal(restored.origin(name, "cases"), repo.origin(name, "cases"))
    repo.add("a", samples(100, 5000))
    restored.add("a", samples(100, 5000))
    np.testing.assert_array_equal(restored.samples("a")["row"], repo.samples("a")["row"])
    with pytest.raises(DgsmError, match="missing entry"):
        ScenarioRepository.from_state_dict({"total_samples": np.array(3)})


@pytest.mark.parametrize(
    ("args", "fragment"),
    [((0, 1), "total_samples=0"), ((10.5, 1), "total_samples=10.5"), ((10, 1, 0), "total_cases")],
)
def test_bad_limits_raise(args, fragment):
    with pytest.raises(DgsmError, match=fragment):
        ScenarioRepository(*args)
