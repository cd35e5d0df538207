"""The online learner's divergence cases, MDN cache and Joint training, driven window by window."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from dgsm import divergence as div
from dgsm.errors import DgsmError
from dgsm.online import OnlineConfig, OnlineLearner, _CaseReservoir, _scenes
from dgsm.trainer import TrainConfig
from tests.dgsm.scripted import divergence_report

TINY_MDN = div.DivergenceConfig(epochs=1, n_mc=8, n_components=2, hidden_sizes=(8,))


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


def learner(strategy: str, online: dict, min_cases: int = 30, **train) -> OnlineLearner:
    options = dict(strategy=strategy, memory=1000)
    divergence = dataclasses.replace(TINY_MDN, min_cases=min_cases)
    return OnlineLearner(
        TrainConfig(**(options | train), divergence=divergence),
        OnlineConfig(
            **(
                {
                    "reallocate_every": 5,
                    "holdout_windows": 4,
                    "recent_windows": 100,
                    "warmup_windows": 2,
                    "divergence_delay": 0,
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


def stub_divergence(monkeypatch, weighted: list[float], reliable: bool = True) -> list[int]:
    """Every weighted-CKLD measurement returns ``weighted`` (one per past scenario, in
    repository order) and ``reliable``; the list returned records each call's current case
    count."""
    calls = []

    def fake_measure(current, past, config, seed):
        calls.append(current.n_cases)
        n_cases = (current.n_cases, *[current.n_cases] * len(past))
        reason = "" if reliable else "b: scripted, unreliable"
        return divergence_report(weighted[: len(past)], n_cases, reliable, reason)

    monkeypatch.setattr(div, "measure_divergence", fake_measure)
    return calls


def test_reallocation_waits_for_min_cases_counted_per_agent(monkeypatch):
    measured = stub_divergence(monkeypatch, [1.0])
    model = learner("dgsm", {})
    model.begin_scenario("a")
    feed(model, scene_windows(12, 3, 0.0, seed=0))
    model.begin_scenario("b")
    windows = scene_windows(12, 3, 0.0, seed=1)
    feed(model, windows[:9])
    assert measured == []  # 9 windows of 3 agents: 27 cases < min_cases = 30
    assert model.plan.fallback and model.plan.reason == "divergence not measured yet"
    feed(model, windows[9:10])
    assert measured == [30]
    assert model.plan.weighted_ckld == [1.0] and not model.plan.fallback
    assert model.plan.reason == ""


def test_nothing_is_fitted_while_a_past_scenario_holds_too_few_cases(monkeypatch):
    """A past scenario stored with fewer than min_cases cases makes every measurement
    unreliable: the learner neither warms its MDNs nor measures, and says why memory is split
    equally. Once the past ones hold enough (a recurs: b is then the past), it measures."""
    measured = stub_divergence(monkeypatch, [1.0])
    model = learner("dgsm", {})
    warmed = []
    monkeypatch.setattr(model.planner, "warm", lambda name, *rest: warmed.append(name))
    model.begin_scenario("a")
    feed(model, scene_windows(9, 3, 0.0, seed=0))  # a: 27 cases < min_cases = 30
    model.begin_scenario("b")
    feed(model, scene_windows(20, 3, 0.0, seed=1))  # b: 60 cases
    assert measured == [] and warmed == []
    assert model.plan.fallback
    assert model.plan.reason == "a: 27 divergence cases < min_cases=30"
    model.begin_scenario("a")  # a recurs; its past is b, with 60 cases
    assert warmed == ["b"]
    feed(model, scene_windows(12, 3, 0.0, seed=2))
    assert measured == [30] and not model.plan.fallback


def delayed_b(monkeypatch, delay: int) -> tuple[OnlineLearner, list, list]:
    """A D-GSM learner with ``divergence_delay`` ticks: scenario a for 12 ticks (0-11), then b
    for 9 ticks (12-20, 27 cases: none measured yet); the measurements' case counts, and
    b's windows after those 9."""
    measured = stub_divergence(monkeypatch, [1.0])
    model = learner("dgsm", {"divergence_delay": delay})
    model.begin_scenario("a")
    feed(model, scene_windows(12, 3, 0.0, seed=0))
    model.begin_scenario("b")
    windows = scene_windows(20, 3, 0.0, seed=1)
    feed(model, windows[:9])
    return model, measured, windows[9:]


def test_a_measurement_takes_effect_a_fixed_delay_after_it_was_asked_for(monkeypatch):
    model, measured, windows = delayed_b(monkeypatch, delay=3)
    feed(model, windows[:1])  # tick 21: 30 cases, the measurement is asked for
    assert model.pending == 21 == model.ticks
    for _ in range(2):  # ticks 22 and 23: still the equal split of b's start
        feed(model, windows[:1])
        assert model.plan.fallback and model.plan.reason == "divergence not measured yet"
    assert measured == []  # the inline planner measures when the result is due
    feed(model, windows[1:2])  # tick 24 = 21 + 3
    assert measured == [30]  # the cases of tick 21, not of the 39 there are at tick 24
    assert model.plan.weighted_ckld == [1.0] and not model.plan.fallback
    assert model.plan_tick == 21 and model.pending is None and model.plan_waits == 0


def test_a_scenario_change_drops_the_measurement_it_had_asked_for(monkeypatch):
    model, measured, windows = delayed_b(monkeypatch, delay=3)
    feed(model, windows[:1])  # tick 21: asked for
    model.begin_scenario("c")
    feed(model, windows[1:4])  # ticks 22-24: c has 9 cases, b's measurement was dropped
    assert measured == [] and model.pending is None and model.plan_tick is None
    assert model.plan.fallback and model.plan.reason == "divergence not measured yet"


class SlowPlanner:
    """A planner that is never ready before its result is asked for; it records the calls."""

    def __init__(self, inner):
        self.inner, self.calls = inner, []

    def submit(self, request):
        self.calls.append("submit")
        self.inner.submit(request)

    def ready(self):
        self.calls.append("ready")
        return False

    def result(self):
        self.calls.append("result")
        return self.inner.result()

    def close(self):
        self.inner.close()


def test_a_measurement_not_done_at_its_tick_is_waited_for_there_and_counted(monkeypatch):
    model, measured, windows = delayed_b(monkeypatch, delay=2)
    model.planner = SlowPlanner(model.planner)
    feed(model, windows[:2])  # ticks 21 (asked for) and 22
    assert model.planner.calls == ["submit"] and model.plan.fallback
    feed(model, windows[2:3])  # tick 23: due, not ready, waited for
    assert model.planner.calls == ["submit", "ready", "result"]
    assert model.plan_waits == 1 and model.plan_wait_seconds >= 0 and not model.plan.fallback
    assert measured == [30] and model.plan_tick == 21


def test_an_unreliable_divergence_says_why_memory_was_split_equally(monkeypatch):
    stub_divergence(monkeypatch, [1.0], reliable=False)
    model = learner("dgsm", {})
    model.begin_scenario("a")
    feed(model, scene_windows(12, 3, 0.0, seed=0))
    model.begin_scenario("b")
    feed(model, scene_windows(12, 3, 0.0, seed=1))
    assert model.plan.fallback and model.plan.reason == "b: scripted, unreliable"


def test_a_re_measurement_refits_only_the_current_scenario_and_changed_past_ones(fit_counts):
    fits = fit_counts
    model = learner("dgsm", {})
    repeats = model.div_cfg.repeats
    assert repeats > 1
    for visit, name in enumerate("abab"):
        model.begin_scenario(name)
        start = len(fits)
        feed(model, scene_windows(20, 3, 0.0, seed=visit))
        if visit == 0:
            assert fits == []
        elif visit < 3:
            # first at 10 windows' traffic (30 cases), then every 5 training windows (after
            # 14 and 19 windows' traffic): the past scenario's 60 cases only at the first
            # re-measurement (fitted beside the current one), then only the current scenario's;
            # every scenario's MDN once per divergence repeat
            assert fits[start:] == [n for n in (30, 60, 42, 57) for _ in range(repeats)]
        else:
            # a came back at visit 2: its 120 kept cases differ, so b's first re-measurement
            # fits a again, and only the current scenario after that
            assert fits[start:] == [n for n in (30, 120, 42, 57) for _ in range(repeats)]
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


@pytest.mark.parametrize(
    ("strategy", "measured_allocation", "measured_at"),
    [
        # M_cl = 18, c = 3: m_max = 18 // 2 = 9; wCKLD [3, 1] -> a: 9 * 3/3 = 9,
        # b: floor(9 * 1/3 + 0.5) = floor(3.5) = 3. Measured in b at 10 windows (30 cases),
        # then every reallocate_every = 5 training windows (14, 19 windows: 42, 57 cases);
        # in c at its 10th window (30 cases)
        ("dgsm", {"a": 9, "b": 3}, [30, 42, 57, 30]),
        ("gsm", {"a": 9, "b": 9}, []),  # GSM measures nothing: 18 // 2 each
    ],
)
def test_memory_starts_equally_split_and_dgsm_re_allocates_once_min_cases_arrive(
    strategy, measured_allocation, measured_at, monkeypatch
):
    calls = stub_divergence(monkeypatch, [3.0, 1.0])
    model = learner(strategy, {}, memory_cl=18)  # min_cases = 30, repository M = 1000
    model.begin_scenario("a")
    feed(model, scene_windows(20, 3, 0.0, seed=0))
    model.begin_scenario("b")
    assert model.memory_per_past() == {"a": 18}  # c = 2: M_cl // 1 = 18 (a keeps 20 >= 18)
    feed(model, scene_windows(20, 3, 0.0, seed=1))
    assert model.memory_per_past() == {"a": 18}  # one past scenario: m_max = 18 = its share
    model.begin_scenario("c")
    assert model.memory_per_past() == {"a": 9, "b": 9}  # c = 3, no case yet: 18 // 2 each
    windows = scene_windows(12, 3, 0.0, seed=2)
    feed(model, windows[:9])
    assert model.memory_per_past() == {"a": 9, "b": 9}  # 9 windows x 3 agents = 27 < 30 cases
    feed(model, windows[9:])
    assert model.memory_per_past() == measured_allocation
    assert calls == measured_at


def test_each_memory_minibatch_holds_only_its_past_scenarios_allocated_samples(
    monkeypatch, backward_memories
):
    stub_divergence(monkeypatch, [3.0, 1.0])
    model = learner("dgsm", {"batch_size": 4, "memory_batch": 5}, memory_cl=18)
    fed = {}
    for name, x, seed in (("a", 1000.0, 0), ("b", -1000.0, 1), ("c", 0.0, 2)):
        # each scenario drives near its own x (a: +1000 m, b: -1000 m, c: 0 m) and the focal
        # agent's first position (random start) names both the scenario and the window
        model.begin_scenario(name)
        windows = scene_windows(20, 3, x, seed=seed)
        fed[name] = {tuple(w[0, 0].tolist()) for w in windows}
        feed(model, windows)
    # c's 60 cases are measured: m_max = 18 // 2 = 9, b gets floor(9 * 1/3 + 0.5) = 3
    allocation = {"a": 9, "b": 3}
    assert model.memory_per_past() == allocation
    assert model.train_step() is not None
    memories = backward_memories[-1]
    assert len(memories) == 2  # one per past scenario, a then b
    # min(allocated, memory_batch): a min(9, 5) = 5 samples, b min(3, 5) = 3
    assert [len(m) for m in memories] == [5, 3]
    for name, memory in zip("ab", memories, strict=True):
        rows = model.repository.memory(name, allocation[name])["obs"][:, 0, 0].tolist()
        allocated = {tuple(row) for row in rows}
        assert keys(memory) <= allocated <= fed[name]  # its own allocated training windows
        assert not keys(memory) & fed["c"]
    b_rows = model.repository.memory("b", 3)["obs"][:, 0, 0].tolist()
    assert keys(memories[1]) == {tuple(row) for row in b_rows}  # all 3: 3 < memory_batch


HELD_OUT_Y = 500.0
"""Held-out windows drive at y >= 480 m; training ones (``scene_windows``) stay below 70 m."""


def held_out_windows(n: int, seed: int, accel: float = 0.0) -> list[np.ndarray]:
    """``n`` windows [2, 60, 2] near (0, HELD_OUT_Y) m: integer starts, 0.5 m per frame along x
    (exact in float32, so constant velocity predicts them exactly), plus ``accel`` * k**2 m at
    frame k."""
    rng = np.random.default_rng(seed)
    k = np.arange(60, dtype=np.float64)
    path = np.stack([0.5 * k + accel * k**2, np.zeros(60)], axis=-1)
    starts = rng.integers(-20, 20, (n, 2, 1, 2)) + np.array([0.0, HELD_OUT_Y])
    return list((starts + path).astype(np.float32))


def highest_y(positions) -> float:
    return float(np.asarray(positions)[..., 1].max())


def test_held_out_windows_never_reach_training_and_are_all_the_holdout_scores(
    backward_batches, backward_memories
):
    model = learner("gsm", {"batch_size": 8, "memory_batch": 8})
    two_agents = np.ones(2, dtype=bool)
    for name, seed in (("a", 0), ("b", 1)):
        model.begin_scenario(name)
        training = scene_windows(10, 3, 0.0, seed=seed)
        held_out = held_out_windows(3, seed=seed)
        for i, window in enumerate(training):
            model.add_traffic(window)
            model.add_window(window, np.ones(3, dtype=bool), holdout=False)
            if i < len(held_out):
                model.add_window(held_out[i], two_agents, holdout=True)
        assert len(model.recent) == 10 and highest_y(model.recent.arrays()[0]) < 100
        assert model.train_step() is not None
    assert model.repository.kept("a") == 10  # a's 10 training windows, none of its held-out
    assert highest_y(model.repository.samples("a")["obs"]) < 100
    assert highest_y(model.repository.samples("a")["fut"]) < 100
    assert len(backward_batches) == 2 and len(backward_memories[-1]) == 1  # a's memory in b
    for batch in backward_batches:
        assert highest_y(batch.obs) < 100 and highest_y(batch.fut) < 100
    assert highest_y(backward_memories[-1][0].obs) < 100
    assert highest_y(backward_memories[-1][0].fut) < 100

    # the held-out windows move at constant velocity: CV's error on them is exactly 0
    scores = model.evaluate_holdout()
    assert scores["cv_ade"] == {"a": 0.0, "b": 0.0}
    accelerating = held_out_windows(1, seed=2, accel=0.01)[0]  # CV misses it (below)
    model.add_window(accelerating, two_agents, holdout=False)
    assert model.evaluate_holdout() == scores  # a training window is not scored
    model.add_window(accelerating, two_agents, holdout=True)
    # x_k = x0 + 0.5 k + 0.01 k^2: CV from frame 19 with velocity x19 - x18 = 0.5 + 0.01 * 37
    # misses future step j by 0.01 ((19 + j)^2 - 19^2 - 37 j) = 0.01 (j^2 + j); over j = 1..40,
    # mean(j^2 + j) = (22140 + 820) / 40 = 574, so 5.74 m for each of its 2 agents; b's held-out
    # buffer now holds 3 * 2 exact agents + 2 of these: (0 * 6 + 5.74 * 2) / 8 = 1.435 m
    after = model.evaluate_holdout()
    assert after["cv_ade"]["a"] == 0.0
    assert after["cv_ade"]["b"] == pytest.approx(1.435, abs=1e-3)
    assert after["ade"]["a"] == scores["ade"]["a"] and after["ade"]["b"] != scores["ade"]["b"]


def test_the_held_out_buffer_keeps_a_seeded_uniform_sample_of_holdout_windows():
    def kept(seed: int) -> np.ndarray:
        model = learner("vanilla", {"holdout_windows": 40}, seed=seed)
        model.begin_scenario("a")
        for i in range(400):  # window i is all i: its id
            model.add_window(np.full((2, 60, 2), i, np.float32), np.ones(2, bool), holdout=True)
        positions, mask = model.holdout["a"].arrays()
        ids = positions[:, 0, 0, 0]
        # whole windows: both agents of window i, nothing else (the buffer is 16 agents wide)
        assert mask[:, :2].all() and not mask[:, 2:].any()
        assert (positions[:, :2] == ids[:, None, None, None]).all()
        return np.sort(ids)

    ids = kept(seed=0)
    assert len(ids) == 40 and len(set(ids.tolist())) == 40  # exactly holdout_windows, distinct
    assert np.array_equal(ids, kept(seed=0))
    assert not np.array_equal(ids, kept(seed=1))
    early, late = (ids < 200).sum(), (ids >= 200).sum()
    assert 10 <= early <= 30 and 10 <= late <= 30  # uniform: about 20 each, not the first 40


COUNTS = [f.name for f in dataclasses.fields(OnlineConfig) if f.name != "divergence_delay"]


@pytest.mark.parametrize("name", COUNTS)
def test_every_online_count_must_be_at_least_one(name):
    with pytest.raises(DgsmError) as error:
        OnlineConfig(**{name: 0})
    assert str(error.value) == f"online option {name.replace('_', '-')} must be at least 1"
    OnlineConfig(**{name: 1})  # 1 is allowed


def test_the_divergence_delay_may_be_zero_not_negative():
    with pytest.raises(DgsmError, match="^online option divergence-delay must be at least 0$"):
        OnlineConfig(divergence_delay=-1)
    assert OnlineConfig(divergence_delay=0).divergence_delay == 0


def test_an_unknown_predictor_is_named_with_the_valid_ones():
    with pytest.raises(
        DgsmError,
        match="unknown predictor 'lstm'; valid predictors: "
        "social-stgcnn, cv, or package.module:Class",
    ):
        TrainConfig(predictor="lstm")


def test_steps_start_at_the_warmup_count_and_are_counted_one_by_one():
    model = learner("vanilla", {"warmup_windows": 3, "batch_size": 2})
    model.begin_scenario("a")
    windows = scene_windows(5, 2, 0.0, 0)
    feed(model, windows[:2])
    assert model.train_step() is None and model.train_steps == 0  # 2 < 3 windows
    feed(model, windows[2:3])
    before = [p.detach().clone() for p in model.predictor.model.parameters()]
    loss = model.train_step()
    assert loss is not None and np.isfinite(loss) and model.last_loss == loss
    assert any(
        (p - b).abs().max() > 0
        for p, b in zip(model.predictor.model.parameters(), before, strict=True)
    )
    model.train_step()
    assert (model.train_steps, model.skipped_steps) == (2, 0)


def test_the_warmup_is_at_least_two_windows():
    model = learner("vanilla", {"warmup_windows": 1})
    model.begin_scenario("a")
    feed(model, scene_windows(1, 2, 0.0, 0))
    assert model.train_step() is None
    feed(model, scene_windows(1, 2, 0.0, 1))
    assert model.train_step() is not None


def test_a_non_finite_step_is_skipped_counted_and_leaves_the_weights(monkeypatch):
    model = learner("vanilla", {"warmup_windows": 2})
    model.begin_scenario("a")
    feed(model, scene_windows(4, 2, 0.0, 0))
    before = [p.detach().clone() for p in model.predictor.model.parameters()]
    original = type(model.predictor.model).loss
    monkeypatch.setattr(
        type(model.predictor.model), "loss", lambda self, s: original(self, s) * math.nan
    )
    assert model.train_step() is None and model.train_step() is None
    assert (model.train_steps, model.skipped_steps) == (0, 2)
    for p, b in zip(model.predictor.model.parameters(), before, strict=True):
        torch.testing.assert_close(p.detach(), b)


def test_a_nan_gradient_with_a_finite_loss_is_skipped_too(monkeypatch):
    model = learner("vanilla", {"warmup_windows": 2})
    model.begin_scenario("a")
    feed(model, scene_windows(4, 2, 0.0, 0))
    original = type(model.predictor.model).loss

    def poisoned(self, scenes):
        loss = original(self, scenes)
        p = next(self.parameters())
        return loss + torch.sqrt((p - p.detach()).abs().sum())  # adds 0, its gradient is NaN

    monkeypatch.setattr(type(model.predictor.model), "loss", poisoned)
    assert model.train_step() is None
    assert (model.train_steps, model.skipped_steps) == (0, 1)


def test_strategies_without_divergence_keep_no_traffic_cases():
    for strategy, kept in (("gsm", 0), ("dgsm", 2)):
        model = learner(strategy, {})
        model.begin_scenario("a")
        model.add_traffic(scene_windows(1, 2, 0.0, 0)[0])
        model.add_traffic(np.zeros((0, 60, 2), dtype=np.float32))
        assert model.traffic.seen == kept


def test_an_empty_held_out_buffer_is_not_scored_and_the_others_still_are():
    model = learner("vanilla", {})
    model.begin_scenario("a")
    model.begin_scenario("b")
    model.add_window(scene_windows(1, 2, 0.0, 0)[0], np.ones(2, bool), holdout=True)
    model.begin_scenario("c")
    scores = model.evaluate_holdout()
    assert set(scores["ade"]) == {"b"} and set(scores["cv_ade"]) == {"b"}


def test_measured_divergence_and_memory_are_reported_per_past_scenario_by_name(monkeypatch):
    stub_divergence(monkeypatch, [3.0, 1.0])
    model = learner("dgsm", {}, memory_cl=18)
    for name in ("a", "b", "c"):
        model.begin_scenario(name)
        feed(model, scene_windows(12, 3, 0.0, ord(name)))
    assert model.weighted_ckld_per_past() == {"a": 3.0, "b": 1.0}
    assert model.memory_per_past() == {"a": 9, "b": 3}
    state = model.state_dict()
    assert set(state) == {"model", "variant", "repository", "current", "predictor"}
    assert state["current"] == "c" and state["variant"] == model.predictor.model.config.variant


def test_joint_keeps_a_seeded_subset_when_a_scenarios_visits_exceed_recent_windows():
    kept = []
    for seed in (0, 0, 1):
        model = learner("joint", {"recent_windows": 5}, seed=seed)
        for visit, name in enumerate(("a", "b", "a", "b")):
            model.begin_scenario(name)
            feed(model, scene_windows(5, 2, 0.0, visit))
        model.end_scenario()
        a = model.past_training["a"]
        assert len(a) == 5  # 10 windows over two visits, bound 5
        kept.append(a.obs[:, 0, 0].numpy().copy())
    np.testing.assert_array_equal(kept[0], kept[1])
    assert not np.array_equal(kept[0], kept[2])


def test_the_learner_starts_from_init_from_weights(tmp_path):
    source = learner("vanilla", {})
    with torch.no_grad():
        for p in source.predictor.model.parameters():
            p.add_(0.5)  # weights no fresh learner starts from
    path = tmp_path / "weights.pt"
    torch.save({"model": source.predictor.model.state_dict(), "variant": "paper"}, path)
    fresh = learner("vanilla", {})
    started = learner("vanilla", {}, init_from=str(path))
    state, loaded = source.predictor.model.state_dict(), started.predictor.model.state_dict()
    assert all(torch.equal(state[k], loaded[k]) for k in state)
    assert not all(torch.equal(state[k], v) for k, v in fresh.predictor.model.state_dict().items())


def test_divergence_and_projection_settings_follow_the_learners_config():
    model = OnlineLearner(
        TrainConfig(
            strategy="dgsm",
            solver="quadprog",
            divergence=dataclasses.replace(TINY_MDN, min_cases=77),
        ),
        OnlineConfig(),
        obs_frames=10,
        fut_frames=30,
    )
    cfg = model.div_cfg
    assert (cfg.obs_frames, cfg.fut_frames, cfg.min_cases, cfg.epochs) == (10, 30, 77, 1)
    assert model.gem.solver == "quadprog"


def test_the_training_buffer_keeps_the_latest_windows_once_full():
    model = learner("vanilla", {"recent_windows": 3})
    model.begin_scenario("a")
    windows = scene_windows(5, 2, 0.0, 0)
    feed(model, windows)
    kept = {float(w[0, 0, 0]) for w in model.recent.arrays()[0]}
    assert kept == {float(w[0, 0, 0]) for w in windows[2:]}


def test_present_agents_are_moved_first_in_their_order():
    positions = np.stack([np.full((60, 2), float(k), dtype=np.float32) for k in range(4)])[None]
    mask = np.array([[False, True, False, True]])
    scenes = _scenes(positions, mask, 20, "cpu")
    assert scenes.mask.tolist() == [[True, True]]
    assert scenes.obs[0, :, 0, 0].tolist() == [1.0, 3.0]


def test_a_constrained_online_step_is_counted(monkeypatch):
    model = learner("gsm", {"warmup_windows": 2}, memory_cl=8)
    model.begin_scenario("a")
    feed(model, scene_windows(6, 2, 0.0, 0))
    model.begin_scenario("b")
    feed(model, scene_windows(6, 2, 50.0, 1))
    assert len(model.memories) == 1
    assert model.train_step() is not None
    assert model.counters.calls == 1


def test_the_run_seed_sets_the_initial_weights():
    weights = [learner("vanilla", {}, seed=seed).predictor.model.state_dict() for seed in (0, 0, 1)]
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    assert not all(torch.equal(weights[0][k], weights[2][k]) for k in weights[0])


def test_a_divergence_config_given_as_a_dict_is_refused_in_one_line():
    with pytest.raises(
        DgsmError, match="^TrainConfig.divergence: want a DivergenceConfig, got dict$"
    ):
        TrainConfig(divergence={"epochs": 1})


def test_a_window_wider_than_max_agents_is_refused_not_cut():
    model = learner("vanilla", {"max_agents": 2})
    model.begin_scenario("a")
    window = scene_windows(1, 3, 0.0, seed=0)[0]
    with pytest.raises(DgsmError, match="online window of 3 agents: more than .*max_agents=2"):
        model.add_window(window, np.ones(3, dtype=bool), holdout=False)


def test_training_draws_its_batches_from_the_learners_own_seeded_generator():
    def trained(global_seed: int) -> torch.Tensor:
        model = learner("gsm", {"batch_size": 4, "memory_batch": 4})
        for name in "ab":
            model.begin_scenario(name)
            feed(model, scene_windows(12, 3, 0.0, ord(name)))
        torch.manual_seed(global_seed)  # whatever else drew from torch's global generator
        for _ in range(3):
            assert model.train_step() is not None
        return torch.cat([p.detach().flatten() for p in model.predictor.model.parameters()])

    assert torch.equal(trained(1), trained(2))


def test_held_out_errors_are_reported_to_a_tenth_of_a_millimetre():
    model = learner("vanilla", {})
    model.begin_scenario("a")
    for window in held_out_windows(3, seed=0, accel=0.01):  # CV misses accelerating agents
        model.add_window(window, np.ones(2, bool), holdout=True)
    scores = model.evaluate_holdout()
    values = [scores["ade"]["a"], scores["cv_ade"]["a"]]
    assert all(v > 0 and v == round(v, 4) for v in values)
    assert any(v != round(v, 3) for v in values)


def test_strategies_without_divergence_report_memory_but_no_weighted_ckld():
    model = learner("gsm", {}, memory_cl=18)
    for name in ("a", "b"):
        model.begin_scenario(name)
        feed(model, scene_windows(12, 3, 0.0, ord(name)))
    assert model.memory_per_past() == {"a": 12} and model.weighted_ckld_per_past() == {}
