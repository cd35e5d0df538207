"""``simloop/Prediction-v0``: the online loop stepped by a predictor through gymnasium."""

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import simloop
from simloop.envs import ENV_ID, PredictionEnv
from simloop.errors import SimloopError

STREAM = "highway:merge,highway:roundabout"
SECONDS = 13


def drive(env: PredictionEnv, seed: int, policy) -> list[tuple[float, dict, dict]]:
    """(reward, info, observation) of every step of one episode, ``policy(obs, info)`` acting."""
    observation, info = env.reset(seed=seed)
    steps = [(0.0, info, observation)]
    while True:
        observation, reward, terminated, truncated, info = env.step(policy(observation, info))
        steps.append((reward, info, observation))
        if terminated or truncated:
            return steps


def cv_policy(observation, info):
    return info["cv_prediction"]


@pytest.fixture(scope="module")
def env():
    made = gymnasium.make(ENV_ID, stream=STREAM, seconds_per_scenario=SECONDS)
    yield made.unwrapped
    made.close()


def test_the_environment_passes_gymnasiums_checker(env):
    check_env(env, skip_render_check=True)


def test_an_episode_is_the_stream_and_cv_is_scored_as_the_loop_scores_it(env):
    steps = drive(env, 3, cv_policy)
    ticks = SECONDS * 10
    # the reset and a step for every frame of both scenarios: the step after the last one
    # terminates (its action, made at the stream's end, is never scored)
    assert len(steps) == 2 * ticks + 1
    assert [i for i, (_, info, _) in enumerate(steps) if info["scenario_changed"]] == [0, ticks]
    assert {info["scenario"] for _, info, _ in steps[:ticks]} == {"highway:merge"}
    assert {info["scenario"] for _, info, _ in steps[ticks:]} == {"highway:roundabout"}
    scored = [(r, info) for r, info, _ in steps if info["ade"] is not None]
    assert scored and all(r == -info["ade"] and info["ade"] == info["cv_ade"] for r, info in scored)
    # the first prediction needs a whole history (frame 19), its score its whole future
    first = next(i for i, (_, info, _) in enumerate(steps) if info["ade"] is not None)
    assert first == env.cfg.obs_frames - 1 + env.cfg.fut_frames
    # the agents scored, pooled, give the ADE `simloop run --predictor cv` reports
    run = simloop.run(STREAM, predictor="cv", seed=3, seconds_per_scenario=SECONDS)
    for name in ("highway:merge", "highway:roundabout"):
        agents = [
            (len(i["ground_truth"]["track_ids"]), i["ade"])
            for _, i in scored
            if i["scenario"] == name
        ]
        pooled = sum(n * ade for n, ade in agents) / sum(n for n, _ in agents)
        assert run["online"][name]["cv_ade"] == pytest.approx(pooled, abs=1e-4)
        assert run["online"][name]["scored_agents"] == sum(n for n, _ in agents)


def test_observations_hold_the_perceived_agents_and_the_map(env):
    for _, info, observation in drive(env, 0, cv_policy)[::25]:
        n = int(observation["mask"].sum())
        assert observation["mask"][:n].all() and (info["track_ids"][:n] >= 0).all()
        assert (info["track_ids"][n:] == -1).all() and not observation["history"][n:].any()
        assert n == 0 or np.isfinite(observation["history"][:n]).all()
        m = int(observation["map_mask"].sum())
        assert m == min(info["map_segments"], env.max_map_segments) and m > 0


def test_a_worse_prediction_earns_less_and_the_same_seed_gives_the_same_episode(env):
    def sideways(observation, info):
        return info["cv_prediction"] + np.array([0.0, 2.0], dtype=np.float32)

    cv, off = drive(env, 5, cv_policy), drive(env, 5, sideways)
    assert [info["cv_ade"] for _, info, _ in cv] == [info["cv_ade"] for _, info, _ in off]
    assert sum(r for r, _, _ in off) < sum(r for r, _, _ in cv)
    assert all(info["ade"] is None or info["ade"] > info["cv_ade"] - 2.0 for _, info, _ in off)


def test_a_wrong_action_or_setting_is_one_line(env):
    env.reset(seed=0)
    with pytest.raises(SimloopError, match=r"action of shape \(3, 40, 2\), want \(16, 40, 2\)"):
        env.step(np.zeros((3, 40, 2)))
    with pytest.raises(SimloopError, match="unknown setting 'seconds': not a LoopConfig field"):
        PredictionEnv(seconds=3)
