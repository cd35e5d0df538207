"""The continual runner: results layout, resume, strategies, allocation and faults."""

import json

import numpy as np
import pytest
import torch

from dgsm import divergence as div
from dgsm import trainer as trainer_module
from dgsm.data import Scenes
from dgsm.errors import DgsmError
from dgsm.model import ModelConfig, SocialSTGCNN
from dgsm.predictor import load_model_weights
from dgsm.strategies import STRATEGIES, make_strategy
from dgsm.trainer import (
    ContinualRunner,
    OfflineMetrics,
    RunResults,
    ScenarioData,
    TrainConfig,
    finish_results,
)
from tests.dgsm.scripted import divergence_report


def straight_scenes(n: int, speed: float, heading: float, seed: int, agents: int = 3) -> Scenes:
    """Scenes of agents driving straight at ``speed`` m/s along ``heading``, with noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(60) * 0.1
    direction = np.array([np.cos(heading), np.sin(heading)])
    start = rng.uniform(-20, 20, size=(n, agents, 1, 2))
    speeds = speed * rng.uniform(0.8, 1.2, size=(n, agents, 1, 1))
    positions = start + speeds * t[None, None, :, None] * direction
    positions += rng.normal(0, 0.02, size=positions.shape)
    mask = np.ones((n, agents), dtype=bool)
    mask[: n // 2, -1] = False
    return Scenes.from_positions(positions.astype(np.float32), mask, 20)


def scenario(name: str, speed: float, heading: float, seed: int, n: int = 40) -> ScenarioData:
    return ScenarioData(
        name,
        straight_scenes(n, speed, heading, seed),
        straight_scenes(8, speed, heading, seed + 1),
        straight_scenes(8, speed, heading, seed + 2),
    )


STREAM = [scenario("a", 5.0, 0.0, 0), scenario("b", 12.0, 1.5, 10)]
FAST = dict(
    epochs=2,
    batch_size=16,
    memory=200,
    memory_cl=20,
    divergence=div.DivergenceConfig(min_cases=0),
    k_samples=5,
)


def run(tmp_path, strategy="gsm", scenarios=STREAM, **options):
    cfg = TrainConfig(strategy=strategy, **(FAST | options))
    return ContinualRunner(scenarios, cfg).run(tmp_path)


def test_results_have_the_documented_layout(tmp_path):
    metrics = run(tmp_path, "vanilla")
    for key in ("ade", "fde", "min_ade", "min_fde"):
        matrix = metrics[key]
        assert matrix[0][1] is None and all(v is not None for v in (matrix[0][0], *matrix[1]))
    assert metrics["scenarios"] == ["a", "b"]
    assert metrics["avg_ade"] == pytest.approx(np.mean(metrics["ade"][1]), abs=1e-4)
    assert len(metrics["forgetting"]) == 1
    assert metrics["min_ade"][1][1] <= metrics["ade"][1][1] + 1e-6
    json.dumps(metrics)
    assert set(metrics) == OfflineMetrics.__required_keys__


def test_results_hold_exactly_the_keys_of_their_types():
    results = trainer_module._empty_results(["a", "b"], TrainConfig())
    assert set(results) == RunResults.__required_keys__
    for key in ("ade", "fde", "min_ade", "min_fde"):
        results[key] = [[1.0, None], [1.5, 2.0]]
    final = finish_results(results)
    assert set(final) == OfflineMetrics.__required_keys__
    assert OfflineMetrics.__optional_keys__ == {"memory_per_task"}


@pytest.mark.determinism
def test_same_seed_same_results_other_seed_differs(tmp_path):
    first = run(tmp_path / "1", seed=3)
    second = run(tmp_path / "2", seed=3)
    other = run(tmp_path / "3", seed=4)
    assert first["ade"] == second["ade"] and first["min_ade"] == second["min_ade"]
    assert first["ade"] != other["ade"]


def test_resume_after_a_kill_ends_with_the_same_results(tmp_path, monkeypatch):
    scenarios = [*STREAM, scenario("c", 8.0, -1.0, 20)]
    whole = run(tmp_path / "whole", "gsm", scenarios)
    original = trainer_module.save_checkpoint
    calls = []

    def killed_after_first(out, state):
        original(out, state)
        calls.append(state.done)
        if state.done == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(trainer_module, "save_checkpoint", killed_after_first)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "killed", "gsm", scenarios)
    monkeypatch.setattr(trainer_module, "save_checkpoint", original)
    cfg = TrainConfig(strategy="gsm", **FAST)
    resumed = ContinualRunner(scenarios, cfg).run(tmp_path / "killed", resume=True)
    for key in ("ade", "fde", "min_ade", "min_fde", "allocation", "memory_samples_used"):
        assert resumed[key] == whole[key]


def test_resume_errors_are_clear(tmp_path):
    cfg = TrainConfig(strategy="gsm", **FAST)
    with pytest.raises(DgsmError, match="no checkpoint"):
        ContinualRunner(STREAM, cfg).run(tmp_path / "none", resume=True)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "checkpoint.pt").write_bytes(b"garbage")
    with pytest.raises(DgsmError, match="is corrupt"):
        ContinualRunner(STREAM, cfg).run(tmp_path / "bad", resume=True)
    assert (tmp_path / "bad" / "checkpoint.pt").read_bytes() == b"garbage"
    run(tmp_path / "other", "gsm")
    with pytest.raises(DgsmError, match="made with other options"):
        ContinualRunner(STREAM, TrainConfig(strategy="agem", **FAST)).run(
            tmp_path / "other", resume=True
        )


def test_unknown_strategy_and_tiny_scenarios_fail_before_training():
    with pytest.raises(DgsmError, match="unknown strategy 'gem'; valid strategies: vanilla"):
        TrainConfig(strategy="gem")
    tiny = ScenarioData("t", STREAM[0].train[:1], STREAM[0].val, STREAM[0].test)
    with pytest.raises(DgsmError, match="scenario t: 1 train samples, need at least 2"):
        ContinualRunner([tiny], TrainConfig(**FAST))


@pytest.mark.parametrize("name", sorted(STRATEGIES))
def test_every_strategy_runs_and_uses_memory_as_documented(tmp_path, name):
    metrics = run(tmp_path, name)
    used = metrics["memory_samples_used"]
    if make_strategy(name).uses_memory:
        assert used == [0, 20]
    else:
        assert used == [0, 0]


def sample_keys(scenes: Scenes) -> list[tuple[float, float]]:
    """One key per scene: the focal agent's first observed position (unique in these tests)."""
    return [tuple(row) for row in scenes.obs[:, 0, 0].tolist()]


def test_joint_trains_on_the_full_training_sets_of_every_visit_so_far(tmp_path, backward_batches):
    again = scenario("a", 5.0, 0.0, 30)
    scenarios = [*STREAM, again]
    batches = backward_batches
    metrics = run(tmp_path, "joint", scenarios, epochs=1, memory=12)
    keys = [key for batch in batches for key in sample_keys(batch)]
    a, b, a2 = (sample_keys(s.train) for s in scenarios)
    assert len(a) == len(b) == len(a2) == 40 and len(set(a + b + a2)) == 120
    assert sorted(keys[:40]) == sorted(a)
    assert sorted(keys[40:120]) == sorted(a + b)
    assert sorted(keys[120:]) == sorted(a + b + a2)
    assert metrics["memory_samples_used"] == [0, 0, 0]


def test_dgsm_fits_a_past_scenario_again_only_when_its_kept_cases_change(tmp_path, fit_counts):
    fits = fit_counts
    scenarios = [*STREAM, scenario("c", 8.0, -1.0, 20)]
    tiny = div.DivergenceConfig(min_cases=0, epochs=1, n_mc=8, n_components=2, repeats=1)
    run(tmp_path / "kept", "dgsm", scenarios, memory=400, divergence=tiny)
    # b and a; then only c: a's 100 cases and b's (fitted when b was current) are unchanged
    assert fits == [100, 100, 100]
    del fits[:]
    run(tmp_path / "cut", "dgsm", scenarios, memory=240, divergence=tiny)
    assert fits == [100, 100, 80, 80, 80]  # at c every scenario keeps 240 // 3 cases


def test_dgsm_allocation_follows_the_measured_divergence(tmp_path, monkeypatch):
    scenarios = [*STREAM, scenario("c", 8.0, -1.0, 20)]

    def fake_measure(current, past, config, seed):
        weighted = np.array([2.0, 0.5])[: len(past)]
        return divergence_report(weighted, (1,) * (len(past) + 1))

    monkeypatch.setattr(div, "measure_divergence", fake_measure)
    metrics = run(tmp_path, "dgsm", scenarios, memory_cl=40)
    assert metrics["allocation"][2] == [20, 5]
    assert metrics["weighted_ckld"][2] == [2.0, 0.5]
    assert metrics["weighted_ckld_interval"][2] == [[1.8, 2.2], [0.45, 0.55]]
    assert metrics["mdn_heldout_nll"][2] == -1.0
    assert metrics["divergence_fallback"] == [False, False, False]


def test_dgsm_falls_back_to_equal_memory_below_min_cases(tmp_path):
    scenarios = [*STREAM, scenario("c", 8.0, -1.0, 20)]
    metrics = run(
        tmp_path,
        "dgsm",
        scenarios,
        memory_cl=40,
        divergence=div.DivergenceConfig(min_cases=1000, epochs=1, n_mc=8, n_components=2),
    )
    assert metrics["allocation"][2] == [20, 20]
    assert metrics["divergence_fallback"][2] is True
    assert len(metrics["weighted_ckld"][2]) == 2


def test_non_finite_losses_are_skipped_counted_then_stop(tmp_path, monkeypatch):
    from dgsm.model import SocialSTGCNN

    original = SocialSTGCNN.loss
    state = {"n": 0}

    def sometimes_nan(self, scenes):
        state["n"] += 1
        loss = original(self, scenes)
        return loss * float("nan") if state["n"] % 3 == 0 else loss

    monkeypatch.setattr(SocialSTGCNN, "loss", sometimes_nan)
    metrics = run(tmp_path / "some", "vanilla")
    assert metrics["skipped_steps"] > 0
    monkeypatch.setattr(SocialSTGCNN, "loss", lambda self, s: original(self, s) * float("inf"))
    with pytest.raises(DgsmError, match="in a row with a non-finite loss"):
        run(tmp_path / "all", "vanilla", max_bad_steps=3)


def test_forgetting_and_bwt_follow_their_definitions():
    results = {
        "ade": [[1.0, None, None], [1.5, 2.0, None], [1.2, 2.5, 3.0]],
        "fde": [[1.0, None, None], [1.0, 1.0, None], [1.0, 1.0, 1.0]],
        "min_ade": [[1.0, None, None], [1.0, 1.0, None], [1.0, 1.0, 1.0]],
        "min_fde": [[1.0, None, None], [1.0, 1.0, None], [1.0, 1.0, 1.0]],
    }
    final = finish_results(results)
    assert final["forgetting"] == [pytest.approx(0.2), pytest.approx(0.5)]
    # GEM's sign on errors: ADE right after learning minus ADE at the end; both grew
    assert final["bwt"] == pytest.approx(((1.0 - 1.2) + (2.0 - 2.5)) / 2)
    assert final["avg_ade"] == pytest.approx((1.2 + 2.5 + 3.0) / 3, abs=1e-5)


def test_weights_without_a_readable_variant_count_as_paper_and_are_refused_by_name(tmp_path):
    """A hand-made file whose results.config is not a mapping: the paper variant is assumed,
    so loading it into a cv-residual model is a DgsmError naming the file, not a crash."""
    model = SocialSTGCNN(ModelConfig(obs_frames=20, fut_frames=40, variant="cv-residual"))
    path = tmp_path / "hand-made.pt"
    torch.save({"model": model.state_dict(), "results": {"config": "cv-residual"}}, path)
    with pytest.raises(DgsmError, match=f"--init-from {path}: weights of the paper model"):
        load_model_weights(path, model)
