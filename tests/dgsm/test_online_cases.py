"""The online learner's divergence cases, MDN cache and Joint training, driven window by window."""

import numpy as np
import pytest

from dgsm import divergence as div
from dgsm.online import OnlineConfig, OnlineLearner, _CaseReservoir
from dgsm.trainer import TrainConfig

TINY_MDN = {"epochs": 1, "n_mc": 8, "n_components": 2, "hidden_sizes": (8,)}


def scene_windows(n: int, agents: int, x: float, seed: int) -> list[np.ndarray]:
    """``n`` windows [agents, 60, 2] of straight driving near (x, 0) m, random starts."""
    rng = np.random.default_rng(seed)
    t = np.arange(60) * 0.1
    out = []
    for _ in range(n):
        start = rng.uniform(-20, 20, (agents, 1, 2)) + np.array([x, 0.0])
        velocity = rng.uniform(3, 8, (agents, 1, 2))
        out.append((start + velocity * t[:, None]).astype(np.float32))
    return out


def learner(strategy: str, online: dict, **train) -> OnlineLearner:
    options = dict(strategy=strategy, memory=1000, min_cases=30, divergence=TINY_MDN)
    return OnlineLearner(
        TrainConfig(**(options | train)),
        OnlineConfig(
            **(
                {
                    "reallocate_every": 5,
                    "holdout_windows": 4,
                    "recent_windows": 100,
                    "warmup_windows": 2,
                }
                | online
            )
        ),
    )


def feed(model: OnlineLearner, windows: list[np.ndarray]) -> None:
    """Each window is the tick's traffic and then, as in the loop, a training window."""
    for window in windows:
        model.add_traffic(window)
        model.add_window(window, np.ones(len(window), dtype=bool), holdout=False)


def test_reallocation_waits_for_min_cases_counted_per_agent(monkeypatch):
    measured = []

    def fake_measure(current, past, config, seed):
        measured.append(len(current))
        weighted = np.ones(len(past))
        return div.DivergenceReport(weighted, weighted, weighted, (len(current), 1), True)

    monkeypatch.setattr(div, "measure_divergence", fake_measure)
    model = learner("dgsm", {})
    model.begin_scenario("a")
    feed(model, scene_windows(12, 3, 0.0, seed=0))
    model.begin_scenario("b")
    windows = scene_windows(12, 3, 0.0, seed=1)
    feed(model, windows[:9])
    assert measured == []  # 9 windows of 3 agents: 27 cases < min_cases = 30
    feed(model, windows[9:10])
    assert measured == [30]
    assert model.plan.weighted_ckld == [1.0] and not model.plan.fallback


def test_a_re_measurement_refits_only_the_current_scenario_and_changed_past_ones(fit_counts):
    fits = fit_counts
    model = learner("dgsm", {})
    for visit, name in enumerate("abab"):
        model.begin_scenario(name)
        start = len(fits)
        feed(model, scene_windows(20, 3, 0.0, seed=visit))
        if visit == 0:
            assert fits == []
        elif visit < 3:
            # first at 10 windows' traffic (30 cases), then every 5 training windows (after
            # 14 and 19 windows' traffic): the past scenario's 60 cases only at the first
            # re-measurement, then only the current scenario's
            assert fits[start:] == [60, 30, 42, 57]
        else:
            # a came back at visit 2: its 120 kept cases differ, so b's first re-measurement
            # fits a again, and only the current scenario after that
            assert fits[start:] == [120, 30, 42, 57]
    assert model.repository.kept("a", "cases") == 120


def joint_learner(recent_windows: int) -> OnlineLearner:
    return learner(
        "joint", {"recent_windows": recent_windows, "batch_size": 4, "memory_batch": 64}, memory=20
    )


def keys(scenes) -> set[tuple[float, float]]:
    """The focal agent's first observed position of each scene (unique per window here)."""
    return {tuple(row) for row in scenes.obs[:, 0, 0].tolist()}


def test_online_joint_trains_on_every_past_scenarios_full_training_windows(backward_batches):
    batches = backward_batches
    model = joint_learner(recent_windows=100)
    a_windows = scene_windows(50, 2, 1000.0, seed=0)
    model.begin_scenario("a")
    feed(model, a_windows)
    model.begin_scenario("b")
    feed(model, scene_windows(10, 3, -1000.0, seed=1))
    assert model.repository.kept("a") == 20  # of a's 50 windows the repository keeps M = 20
    assert model.train_step() is not None
    batch = batches[-1]
    from_a = batch[batch.obs[:, 0, 0, 0] > 500]
    assert len(batch) == 4 + 50
    assert keys(from_a) == {tuple(w[0, 0].tolist()) for w in a_windows}


def test_online_joint_keeps_every_visit_of_a_recurring_scenario_within_recent_windows(
    backward_batches,
):
    batches = backward_batches
    model = joint_learner(recent_windows=60)
    a_visits = [scene_windows(50, 2, 1000.0, seed=seed) for seed in (0, 1, 2)]
    for visit, windows in enumerate(a_visits):
        model.begin_scenario("a")
        feed(model, windows)
        model.begin_scenario("b")
        feed(model, scene_windows(10, 3, -1000.0, seed=10 + visit))
    assert model.train_step() is not None
    batch = batches[-1]
    from_a = keys(batch[batch.obs[:, 0, 0, 0] > 500])
    assert len(from_a) == 60
    visits = [{tuple(w[0, 0].tolist()) for w in windows} for windows in a_visits]
    assert from_a <= set.union(*visits)
    assert all(from_a & visit for visit in visits)


@pytest.mark.parametrize("strategy", ["vanilla", "gsm"])
def test_other_strategies_train_on_no_past_training_windows(strategy, backward_batches):
    batches = backward_batches
    model = learner(strategy, {"batch_size": 4}, min_cases=10_000)
    model.begin_scenario("a")
    feed(model, scene_windows(10, 2, 1000.0, seed=0))
    model.begin_scenario("b")
    feed(model, scene_windows(10, 3, -1000.0, seed=1))
    assert model.train_step() is not None
    assert len(batches[-1]) == 4 and (batches[-1].obs[:, 0, 0, 0] < 0).all()
    assert model.past_training == {}  # no copy of past windows beyond the repository


def test_the_traffic_reservoir_keeps_a_seeded_uniform_sample_of_every_case_offered():
    def kept(seed: int) -> np.ndarray:
        reservoir = _CaseReservoir(200, 3, 2, seed)
        for tick in range(100):
            cases = np.full((20, 3), tick, dtype=np.float32)
            reservoir.add(div.DivergenceCases(cases, np.zeros((20, 2), np.float32)))
        assert reservoir.seen == 2000
        return reservoir.cases().condition[:, 0].numpy()

    ticks = kept(seed=0)
    assert len(ticks) == 200 and np.array_equal(ticks, kept(seed=0))
    assert not np.array_equal(ticks, kept(seed=1))
    early, late = (ticks < 50).sum(), (ticks >= 50).sum()
    assert 70 <= early <= 130 and 70 <= late <= 130  # uniform: about 100 each, not the first 200
