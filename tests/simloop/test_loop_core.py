"""The online loop's bookkeeping, by value: which agents are predicted, scored, trained on or
held out at which tick, what the learner and the sink are handed, restarts and the clock.

The loop runs in-process on a scripted source whose positions are known in closed form, with a
scripted learner (it predicts constant velocity plus a known sideways offset and records what
it is given) and a sink that records every call, so each figure below is derived by hand.

Script geometry, frame f counted from the start of a (re)opened recording, 1 m per frame:
  track 0  (f, 0)                      the ego
  track 1  (10 + f, 3)
  track 2  (-20 + f + 0.002 f^2, -3)   accelerating: constant velocity misses by 0.002 k (k+1)
  track 3  (f, 200)                    always beyond the 50 m perception radius
  track 4  (5 + f, -1.5)               present for frames 30-99 only
  track 5  (30 + f, 40)                exactly 50 m from the ego; only with ``edge=yes``
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import simloop.loop as loop_module
from dgsm.online import OnlineConfig
from dgsm.trainer import TrainConfig
from scenarios import spec as spec_module
from scenarios.errors import ScenarioError, SimulatorError
from scenarios.seeds import derive_seed
from scenarios.spec import Param, ScenarioDef, parse_spec
from scenarios.tracks import Tracks
from simloop.errors import SimloopError
from simloop.loop import (
    CvGate,
    History,
    LoopConfig,
    OnlineLoop,
    ScenarioScore,
    loop_metrics,
    run_online,
    ticks_of,
    traffic_scenes,
)
from simloop.viz import VizConfig
from tests.scenarios.fake_source import car_tracks

K = np.arange(1, 41)
OFFSET = 0.1
"""The scripted learner's mean is constant velocity moved sideways by OFFSET * k at step k."""
ACCEL = 0.002
LIFE_4 = (30, 100)
TRACKS = (0, 1, 2, 3, 4)
OPENED: list[tuple[str, int]] = []
OPTIONS: list[dict] = []


def position(track: int, f: int) -> tuple[float, float]:
    """Closed-form position of ``track`` at frame ``f`` of a recording (module docstring)."""
    return {
        0: (f, 0.0),
        1: (10.0 + f, 3.0),
        2: (-20.0 + f + ACCEL * f * f, -3.0),
        3: (f, 200.0),
        4: (5.0 + f, -1.5),
        5: (30.0 + f, 40.0),
    }[track]


def present(track: int, f: int) -> bool:
    return track != 4 or LIFE_4[0] <= f < LIFE_4[1]


class _ScriptRun:
    """Chunks of the script; faults and switches as the scenario's parameters say."""

    def __init__(self, params, seed: int, chunk_frames: int) -> None:
        OPENED.append((params["label"], seed))
        self.params, self.chunk_frames = params, chunk_frames
        self.frame, self.chunks = 0, 0
        self.failing = len(OPENED) <= int(params["fail_runs"])
        self.faults = int(params["faults"])
        self.last_fault = "scripted survived fault" if self.faults else None

    def __iter__(self):
        return self

    def __next__(self) -> Tracks:
        self.chunks += 1
        if self.chunks == int(self.params["interrupt_chunk"]):
            raise KeyboardInterrupt
        if self.chunks == 2 and self.params["bad_data"] == "yes":
            raise ScenarioError("tracks.csv:51: column x='abc' is not a number")
        if self.failing and self.chunks == int(self.params["fail_chunk"]):
            raise RuntimeError("scripted simulator crash")
        if self.chunks == 1 and self.params["empty_first"] == "yes":
            return _chunk([], self.params)
        frames = range(self.frame, self.frame + self.chunk_frames)
        self.frame += self.chunk_frames
        return _chunk(frames, self.params)

    def close(self) -> None:
        pass


def _chunk(frames, params) -> Tracks:
    switch = int(params["switch_at"])
    cols: dict[str, list] = {k: [] for k in ("track_id", "frame", "x", "y", "ego")}
    recording = "r0"
    for frame in frames:
        local = frame % switch if switch else frame
        recording = f"r{frame // switch}" if switch else "r0"
        for track in (*TRACKS, 5) if params["edge"] == "yes" else TRACKS:
            if not present(track, local):
                continue
            x, y = position(track, local)
            flagged = {
                "all": track == 0,
                "first": track == 1 and frame == 0,
                "four": track == 4 and local == LIFE_4[0],
            }[params["ego"]]
            cols["track_id"].append(track)
            cols["frame"].append(frame)
            cols["x"].append(x)
            cols["y"].append(y)
            cols["ego"].append(flagged)
    lanes = tuple(np.array([[0.0, y], [300.0, y]]) for y in (-3.0, 0.0, 3.0))
    return car_tracks(
        cols,
        scenario="script",
        source="script",
        recording=recording,
        map_lines=lanes,
        dt=float(params["dt"]),
    )


class ScriptSource:
    name = "script"
    simulated = True

    def scenarios(self, options):
        params = (
            Param("label", "x", "which scenario opened a run"),
            Param("fail_runs", 0, "the first this many opened runs crash", 0, 100),
            Param("fail_chunk", 1, "the chunk at which a crashing run raises", 1, 100),
            Param("bad_data", "no", "the second chunk is a data error", choices=("no", "yes")),
            Param("faults", 0, "faults a run reports having survived itself", 0, 100),
            Param("interrupt_chunk", 0, "Ctrl-C at this chunk (0: never)", 0, 100),
            Param("switch_at", 0, "a new recording every this many frames (0: never)", 0, 1000),
            Param("ego", "all", "rows with the ego flag", choices=("all", "first", "four")),
            Param("edge", "no", "add track 5, 50 m from the ego", choices=("no", "yes")),
            Param("empty_first", "no", "the first chunk has no rows", choices=("no", "yes")),
            Param("dt", 0.1, "seconds between frames", 0.01, 1.0),
        )
        return {name: ScenarioDef(name, "scripted lanes", params) for name in ("a", "b", "c")}

    def open(self, scenario, params, seed, options, chunk_frames) -> _ScriptRun:
        OPTIONS.append(dict(options))
        return _ScriptRun(params, seed, chunk_frames)


SOURCE = ScriptSource()


class ScriptedLearner:
    """Stands in for OnlineLearner: predicts CV + OFFSET * k sideways, records its inputs."""

    def __init__(self, train, online, obs_frames, fut_frames, log, predictor, planner) -> None:
        self.online, self.fut_frames = online, fut_frames
        self.planner = SimpleNamespace(close=lambda: None)
        self.ticks = -1
        self.plan_tick: int | None = None
        self.plan_waits, self.plan_wait_seconds = 0, 0.0
        self.current: str | None = None
        self.events: list[tuple[str, str | None]] = []
        self.windows: list[tuple[str, np.ndarray, bool]] = []
        self.predicted: list[np.ndarray] = []
        self.traffic = SimpleNamespace(seen=0)
        self.plan = SimpleNamespace(fallback=False)
        self.counters = SimpleNamespace(projections=0, qp_failures=0)
        self.last_loss = math.nan
        self.train_steps = self.skipped_steps = 0
        self.evaluations: list[str] = []

    def begin_scenario(self, name: str) -> None:
        self.events.append(("begin", name))
        self.current = name
        self.scenario_traffic = 0
        self.plan = SimpleNamespace(fallback=True, reason="divergence not measured yet")
        self.plan_tick = None

    def end_scenario(self) -> None:
        self.events.append(("end", self.current))

    def _trained(self, past: bool) -> dict[str, int]:
        counts: dict[str, int] = {}
        for name, _, holdout in self.windows:
            if not holdout and (name != self.current) == past:
                counts[name] = counts.get(name, 0) + 1
        return counts

    def memory_per_past(self) -> dict[str, int]:
        return self._trained(past=True)

    def weighted_ckld_per_past(self) -> dict[str, float]:
        return {name: 1.5 for name in self._trained(past=True)}

    def weighted_ckld_interval_per_past(self) -> dict[str, list[float]]:
        return {name: [1.2, 1.9] for name in self._trained(past=True)}

    def add_traffic(self, paths: np.ndarray) -> None:
        assert paths.shape[1:] == (60, 2) and np.isfinite(paths).all()
        self.ticks += 1
        self.traffic.seen += len(paths)
        self.scenario_traffic += len(paths)
        if self.plan.fallback and self.scenario_traffic >= 100:  # "measured" from 100 cases,
            self.plan = SimpleNamespace(fallback=False, reason="")  # "asked for" 3 ticks ago
            self.plan_tick = self.ticks - 3

    def predict(self, obs: np.ndarray) -> SimpleNamespace:
        assert obs.dtype == np.float32  # what the model's weights take
        self.predicted.append(obs.copy())
        velocity = obs[:, -1] - obs[:, -2]
        mean = obs[:, -1, None] + K[:, None] * velocity[:, None]
        mean[..., 1] += OFFSET * K
        n = len(obs)
        return SimpleNamespace(
            mean=torch.from_numpy(mean[None].astype(np.float32)),
            sigma=torch.full((1, n, self.fut_frames, 2), 0.5),
            rho=torch.full((1, n, self.fut_frames), 0.3),
        )

    def add_window(self, positions: np.ndarray, mask: np.ndarray, holdout: bool) -> None:
        assert positions.dtype == np.float32 and mask.dtype == bool
        assert mask.all() and len(mask) == len(positions)
        self.windows.append((self.current, positions.copy(), holdout))

    def train_step(self) -> float | None:
        if self._trained(past=False).get(self.current, 0) < 2:
            return None
        self.train_steps += 1
        self.counters.projections += bool(self.memory_per_past())
        self.last_loss = 0.5
        return 0.5

    def evaluate_holdout(self) -> dict[str, dict[str, float]]:
        self.evaluations.append(self.current)
        names = sorted({name for name, _, holdout in self.windows if holdout})
        return {
            "ade": {n: 1.0 + i for i, n in enumerate(names)},
            "cv_ade": {n: 0.25 for n in names},
        }

    def state_dict(self) -> dict:
        return {"scripted": torch.ones(1)}


class SpySink:
    """Records every call the loop makes on its sink."""

    seconds = 1.23456
    failures = 0

    def __init__(self) -> None:
        self.maps: list[tuple] = []
        self.ticks: list[tuple] = []
        self.truth: list[tuple] = []
        self.scalars: list[tuple] = []
        self.events: list[tuple] = []

    def log_map(self, tick, sim_time, name, lines):
        self.maps.append((tick, round(sim_time, 6), name, len(lines)))

    def log_tick(self, tick, sim_time, agents, history=None, predictions=None):
        self.ticks.append((tick, sim_time, agents, history, predictions))

    def log_ground_truth(self, tick_made, sim_time_made, track_ids, paths):
        self.truth.append((tick_made, sim_time_made, np.asarray(track_ids), np.asarray(paths)))

    def log_scalars(self, tick, sim_time, values):
        self.scalars.append((tick, sim_time, dict(values)))

    def log_event(self, tick, sim_time, text, level="INFO"):
        self.events.append((tick, round(sim_time, 6), text, level))


@pytest.fixture(autouse=True)
def script(monkeypatch):
    monkeypatch.setitem(spec_module.SOURCES, "script", __name__)
    monkeypatch.setattr(loop_module, "OnlineLearner", ScriptedLearner)
    OPENED.clear()
    OPTIONS.clear()


LOOP = dict(eval_every=40, train_every=4, seconds_per_scenario=15, cv_gate=False)


def run_loop(
    specs=("script:a?label=a", "script:b?label=b"),
    loop: dict | None = None,
    online: dict | None = None,
    seed0: int = 11,
) -> tuple[OnlineLoop, SpySink]:
    sink = SpySink()
    variants = iter([(parse_spec(s), seed0 + i) for i, s in enumerate(specs)])
    logged: list[str] = []
    engine = OnlineLoop(
        variants,
        LoopConfig(**(LOOP | (loop or {}))),
        TrainConfig(seed=5),
        OnlineConfig(**(online or {})),
        sink,
        log=logged.append,
    )
    engine.logged = logged
    engine.run()
    return engine, sink


def window_frames(positions: np.ndarray) -> np.ndarray:
    """The recording frames of a window, read from its first agent, the ego (x = f)."""
    return positions[0, :, 0].round().astype(int)


def test_traffic_scenes_put_each_agent_in_one_scene_with_its_neighbours_within_the_radius():
    """Agents at x = 0, 5, 10, 200, 205 and 400 m at the last observed frame (later frames
    elsewhere: only that one counts), their windows as the scenes' rows, nearest first."""
    xs = np.array([10.0, 0.0, 5.0, 205.0, 200.0, 400.0])
    windows = np.zeros((6, 60, 2))
    windows[:, :20, 0] = xs[:, None]
    windows[:, 20:, 0] = 1000.0 - xs[:, None]

    def scene_xs(**limits):
        scenes = traffic_scenes(windows, 20, radius=50.0, **limits)
        return [scene[:, 19, 0].tolist() for scene in scenes]

    assert scene_xs(max_agents=16, min_agents=2) == [[10.0, 5.0, 0.0], [205.0, 200.0]]
    # at most 2 a scene: 0 joins no scene (alone within 50 m of what is left), nor does 400
    assert scene_xs(max_agents=2, min_agents=2) == [[10.0, 5.0], [205.0, 200.0]]
    assert scene_xs(max_agents=2, min_agents=1) == [[10.0, 5.0], [0.0], [205.0, 200.0], [400.0]]
    assert traffic_scenes(windows[:0], 20, 50.0, 16, 2) == []


def test_ticks_round_seconds_to_whole_frames_and_never_give_zero():
    assert [ticks_of(s) for s in (15, 0.26, 0.24, 0.01, 60)] == [150, 3, 2, 1, 600]


def test_block_lengths_follow_the_scenario_length():
    cfg = LoopConfig()
    assert (cfg.window, cfg.min_block) == (60, 64)
    # half the scenario, clamped to [one window + 4 ticks, block_ticks]
    assert [cfg.block_length(t) for t in (100, 128, 150, 200, 201, 600)] == [
        64,
        64,
        75,
        100,
        100,
        100,
    ]
    assert LoopConfig(min_holdout_windows=1, seconds_per_scenario=15).min_block == 60


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("perception_radius", 0.0, "--perception-radius 0.0: must be positive"),
        ("seconds_per_scenario", 0.0, "--seconds-per-scenario 0.0: must be positive"),
        ("duration", 0.0, "--duration 0.0: must be positive"),
        ("train_every", 0, "--train-every must be at least 1"),
        ("updates_per_tick", 0, "--updates-per-tick must be at least 1"),
        ("train_agents", "ego", "--train-agents 'ego': one of all, perceived"),
        ("eval_every", 0, "--eval-every must be at least 1"),
        ("block_ticks", 0, "--block-ticks must be at least 1"),
        ("min_holdout_windows", 0, "--min-holdout-windows must be at least 1"),
        ("chunk_frames", 0, "--chunk-frames must be at least 1"),
        ("scalars_every", 0, "--scalars-every must be at least 1"),
        ("holdout_every", 1, "holdout_every 1: must be at least 2"),
        ("block_ticks", 63, "block_ticks 63: must be at least 64 (one window plus"),
        ("seconds_per_scenario", 12.7, "--seconds-per-scenario 12.7: at least 12.8 s are needed"),
    ],
)
def test_each_bad_loop_setting_is_named(field, value, message):
    with pytest.raises(SimloopError) as error:
        LoopConfig(**{field: value})
    assert str(error.value).startswith(message)


def test_the_smallest_settings_are_accepted():
    cfg = LoopConfig(
        seconds_per_scenario=12.8,
        block_ticks=64,
        holdout_every=2,
        train_every=1,
        eval_every=1,
        min_holdout_windows=5,
        chunk_frames=1,
        scalars_every=1,
        duration=0.1,
    )
    assert cfg.min_block == 64
    assert "6.0 s after a training block" in _message(seconds_per_scenario=12.7)


def _message(**fields) -> str:
    with pytest.raises(SimloopError) as error:
        LoopConfig(**fields)
    return str(error.value)


def test_a_scenario_score_reports_means_per_scored_agent_rounded_to_a_tenth_of_a_mm():
    score = ScenarioScore(ade_sum=1.0, fde_sum=2.0, cv_ade_sum=0.5, cv_fde_sum=3.0, agents=3)
    score.gated_ade_sum, score.gated_fde_sum, score.cv_predictions = 0.8, 2.5, 1
    score.predictions, score.train_steps, score.windows, score.holdout = 7, 4, 5, 2
    score.seconds = 14.26
    assert score.as_dict() == {
        "ade": 0.3333,
        "fde": 0.6667,
        "cv_ade": 0.1667,
        "cv_fde": 1.0,
        "gated_ade": 0.2667,
        "gated_fde": 0.8333,
        "predictions": 7,
        "cv_predictions": 1,
        "scored_agents": 3,
        "train_steps": 4,
        "windows": 5,
        "holdout_windows": 2,
        "sim_seconds": 14.3,
    }
    assert ScenarioScore().as_dict()["ade"] is None


def test_history_keeps_the_last_window_of_each_agent_and_nan_where_it_was_absent():
    history = History(window=3, slots=2)
    a = history.write(0, np.array([0, 9]), np.array([[0.0, 0.0], [5.0, 5.0]]))
    b = history.write(1, np.array([9]), np.array([[6.0, 5.0]]))
    assert a.tolist() == [0, 1] and b.tolist() == [1]
    np.testing.assert_array_equal(
        history.paths(1, a, 2), [[[0, 0], [np.nan, np.nan]], [[5, 5], [6, 5]]]
    )
    history.write(2, np.array([9]), np.array([[7.0, 5.0]]))
    # tick 3: agent 0 was last seen a window ago (tick 0), so a new agent takes its slot, which
    # starts empty, and agent 0 is forgotten; agent 9 keeps its slot and its last 3 frames
    c = history.write(3, np.array([9, 4]), np.array([[8.0, 5.0], [1.0, 1.0]]))
    assert c.tolist() == [1, 0] and 0 not in history.slot_of and history.track_of[0] == 4
    assert len(history.last_seen) == 2
    np.testing.assert_array_equal(history.paths(3, c[1:], 3), [[[np.nan] * 2] * 2 + [[1, 1]]])
    np.testing.assert_array_equal(history.paths(3, c[:1], 3)[0, :, 0], [6, 7, 8])


def test_history_grows_when_every_slot_is_in_use():
    history = History(window=5, slots=2)
    ids = np.arange(5)
    slots = history.write(0, ids, np.stack([ids, ids], axis=1).astype(float))
    assert sorted(slots.tolist()) == [0, 1, 2, 3, 4] and len(history.last_seen) == 8
    np.testing.assert_array_equal(history.paths(0, slots, 1)[:, 0, 0], ids)
    assert history.track_of[slots].tolist() == ids.tolist()
    again = history.write(1, ids[::-1], np.zeros((5, 2)))
    assert again.tolist() == slots[::-1].tolist()
    # the grown slots start empty (NaN): frames before tick 0 are unknown
    assert np.isnan(history.paths(1, slots, 5)[:, :3]).all()


def test_one_run_of_two_scenarios_by_value():
    engine, sink = run_loop()
    learner, result = engine.learner, engine.result
    assert learner.events == [("begin", "script:a"), ("begin", "script:b"), ("end", "script:b")]
    assert OPENED == [("a", 11), ("b", 12)] and engine.tick == 300
    assert result.sim_seconds == pytest.approx(30.0) and not result.interrupted

    # predictions: tracks 0-2 from tick 19 of each scenario (20 frames seen), track 4 while its
    # 20 observed frames lie in its life 30-99; track 3 never (200 m away); nearest first
    ticks = {t: (agents, history, predictions) for t, _, agents, history, predictions in sink.ticks}
    assert sorted(ticks) == list(range(300))
    assert [round(sim_time, 6) for _, sim_time, *_ in sink.ticks] == [t / 10 for t in range(300)]
    for tick, (agents, history, predictions) in ticks.items():
        f = tick % 150
        alive = [t for t in TRACKS if present(t, f)]
        assert agents.track_ids.tolist() == alive
        assert agents.is_ego.tolist() == [t == 0 for t in alive]
        np.testing.assert_allclose(agents.positions, [position(t, f) for t in alive])
        # the sink sees the last 20 frames of every agent, in the order of the agents (track 3
        # beyond perception too): NaN before the recording starts and before track 4's life
        frames = np.arange(f - 19, f + 1)
        seen = [
            [position(t, g) if g >= 0 and present(t, g) else (math.nan, math.nan) for g in frames]
            for t in alive
        ]
        np.testing.assert_allclose(history, seen, atol=1e-4)
        if f < 19:
            assert predictions is None
            continue
        expected = [t for t in (0, 1, 2, 4) if t != 4 or LIFE_4[0] + 19 <= f < LIFE_4[1]]
        expected.sort(key=lambda t: math.dist(position(t, f), position(0, f)))
        assert predictions.track_ids.tolist() == expected, tick
        np.testing.assert_allclose(predictions.sigma, 0.5)
        np.testing.assert_allclose(predictions.rho, 0.3)
        # constant velocity from the last two observed frames: exact for tracks 0, 1 and 4, short
        # of track 2 by ACCEL k (k + 1) along x; the model's mean is it moved OFFSET k sideways
        future = np.array([[position(t, f + k) for k in K] for t in expected])
        miss = np.array(
            [[(ACCEL * k * (k + 1) if t == 2 else 0.0, 0.0) for k in K] for t in expected]
        )
        np.testing.assert_allclose(predictions.cv, future - miss, atol=1e-3)  # float32 obs
        np.testing.assert_allclose(
            predictions.mean, predictions.cv + np.stack([0 * K, OFFSET * K], -1), atol=1e-4
        )
    assert result.online["script:a"].predictions == result.online["script:b"].predictions == 131

    # scoring: a prediction made at f is scored at f + 40 if that is still in the scenario
    # (made 19-109: 91 per scenario); track 4 only where its future lies in its life (made
    # 49-59). Per-step errors: OFFSET k for tracks 0, 1, 4; CV is exact for them and misses
    # track 2 by ACCEL k (k + 1), the model by the hypotenuse of the two.
    cv2 = ACCEL * K * (K + 1)
    model2 = np.hypot(cv2, OFFSET * K)
    agents = 91 * 3 + 11
    expected = {
        "ade": (193 * OFFSET * K.mean() + 91 * model2.mean()) / agents,
        "fde": (193 * OFFSET * 40 + 91 * model2[-1]) / agents,
        "cv_ade": 91 * cv2.mean() / agents,
        "cv_fde": 91 * cv2[-1] / agents,
    }
    assert cv2.mean() == pytest.approx(1.148) and cv2[-1] == pytest.approx(3.28)
    for name in ("script:a", "script:b"):
        score = result.online[name].as_dict()
        assert score["scored_agents"] == agents
        assert {k: score[k] for k in expected} == pytest.approx(expected, abs=2e-4)
    made = [(m, ids.tolist()) for m, _, ids, _ in sink.truth]
    assert [m for m, _ in made] == [*range(19, 110), *range(169, 260)]
    for m, time_made, ids, future in sink.truth:
        f = m % 150
        assert time_made == pytest.approx(m * 0.1)
        assert sorted(ids.tolist()) == ([0, 1, 2, 4] if 49 <= f <= 59 else [0, 1, 2])
        truth = [[position(t, g) for g in range(f + 1, f + 41)] for t in ids]
        np.testing.assert_allclose(future, truth, atol=1e-4)

    # windows: block 75 ticks; training windows lie in block 0 (made 19-34), held-out ones in
    # block 1 (made 94-109); the 59 windows touching both are used for neither
    for name in ("script:a", "script:b"):
        kept = [(window_frames(p), h, p) for n, p, h in learner.windows if n == name]
        training = [frames for frames, h, _ in kept if not h]
        held = [frames for frames, h, _ in kept if h]
        assert [w[19] for w in training] == list(range(19, 35))
        assert [w[19] for w in held] == list(range(94, 110))
        for frames, _, positions in kept:
            assert frames.tolist() == list(range(frames[0], frames[0] + 60))
            ids = [0, 1, 2] if frames[19] < 71 else [0, 2, 1]
            truth = [[position(t, g) for g in frames] for t in ids]
            np.testing.assert_allclose(positions, truth, atol=1e-4)
        assert (result.online[name].windows, result.online[name].holdout) == (16, 16)

    # every complete 6 s path of every agent, the one beyond perception included, is traffic:
    # tracks 0-3 from tick 59 (91 ticks), track 4 at ticks 89-99 (11)
    first, second = result.segments
    assert first == {
        "index": 0,
        "scenario": "script:a",
        "spec": "script:a?label=a",
        "seed": 11,
        "start_tick": 0,
        "block_ticks": 75,
        "params": parse_spec("script:a?label=a").resolve(11),
        "end_tick": 150,
        "ticks": 150,
        "memory": {},
        "weighted_ckld": {},
        "weighted_ckld_interval": {},
        "divergence_fallback": False,
        "divergence_cases": 375,
        "allocation_tick": 80,
    }
    assert second["start_tick"] == 150 and second["end_tick"] == 300 and second["index"] == 1
    assert second["memory"] == {"script:a": 16} and second["weighted_ckld"] == {"script:a": 1.5}
    assert second["weighted_ckld_interval"] == {"script:a": [1.2, 1.9]}
    assert second["divergence_cases"] == 750 and second["allocation_tick"] == 230

    # training: one call every 4 ticks; it steps once two training windows arrived (tick 60 of
    # the first scenario, 210 of the second): 60-148 and 212-296
    assert (result.online["script:a"].train_steps, result.online["script:b"].train_steps) == (
        23,
        22,
    )
    assert learner.counters.projections == 22

    # held-out evaluations every 40 ticks and on each scenario's last tick
    curve = result.forgetting_curve
    assert [p["tick"] for p in curve] == [40, 80, 120, 149, 160, 200, 240, 280, 299]
    assert learner.evaluations == [p["current"] for p in curve]
    assert curve[3] == {
        "tick": 149,
        "sim_time": 14.9,
        "current": "script:a",
        "ade": {"script:a": 1.0},
        "cv_ade": {"script:a": 0.25},
    }
    assert curve[-1]["current"] == "script:b" and curve[-1]["ade"] == {
        "script:a": 1.0,
        "script:b": 2.0,
    }
    assert len(result.rss_mb) == 9 and all(50 < v < 50_000 for v in result.rss_mb)  # MB

    # scalars every 10 ticks; online figures once an agent was scored, memory in scenario 2
    assert all(round(t, 6) == tick / 10 for tick, t, _ in sink.scalars)
    scalars = {tick: values for tick, _, values in sink.scalars if "projections" in values}
    assert sorted(scalars) == list(range(0, 300, 10))
    assert set(scalars[50]) == {"projections"}
    assert scalars[60]["online_ade/script:a"] == pytest.approx(
        (2 * OFFSET * K.mean() + model2.mean()) / 3, abs=1e-4
    )
    assert scalars[60]["online_cv_fde/script:a"] == pytest.approx(cv2[-1] / 3, abs=1e-4)
    assert scalars[60]["online_fde/script:a"] == pytest.approx((2 * 4.0 + model2[-1]) / 3, abs=1e-4)
    assert scalars[60]["online_cv_ade/script:a"] == pytest.approx(cv2.mean() / 3, abs=1e-4)
    assert scalars[60]["loss"] == 0.5 and "loss" not in scalars[50]
    # scenario 2 steps (and projects) from tick 212 on: 212-288 by tick 290
    assert (scalars[160]["projections"], scalars[290]["projections"]) == (0.0, 20.0)
    assert scalars[160]["memory/script:a"] == 16.0 and scalars[160]["weighted_ckld/script:a"] == 1.5
    assert "online_ade/script:b" not in scalars[200] and "online_ade/script:b" in scalars[210]
    holdout = [(tick, values) for tick, _, values in sink.scalars if "projections" not in values]
    assert [t for t, _ in holdout] == [p["tick"] for p in curve]
    assert holdout[-1][1] == {
        "holdout_ade/script:a": 1.0,
        "holdout_ade/script:b": 2.0,
        "holdout_cv_ade/script:a": 0.25,
        "holdout_cv_ade/script:b": 0.25,
    }

    # the online curve: every 100 ticks and on the last tick, once an agent was scored
    assert [(p["tick"], p["scenario"]) for p in result.online_curve] == [
        (100, "script:a"),
        (149, "script:a"),
        (299, "script:b"),
    ]
    assert result.online_curve[1] == {
        "tick": 149,
        "sim_time": 14.9,
        "scenario": "script:a",
        "ade": result.online["script:a"].as_dict()["ade"],
        "cv_ade": result.online["script:a"].as_dict()["cv_ade"],
        "gated_ade": result.online["script:a"].as_dict()["gated_ade"],
    }

    # the sink: one map and one event per scenario, on its first tick
    assert sink.maps == [(0, 0.0, "script:a", 3), (150, 15.0, "script:b", 3)]
    # and an event for each new memory plan once there is a past scenario: split equally at
    # the start of scenario 2, by divergence once it has 100 traffic cases (4 a tick from its
    # tick 59: tick 150 + 83)
    assert sink.events == [
        (0, 0.0, "scenario 1: script:a?label=a", "INFO"),
        (150, 15.0, "scenario 2: script:b?label=b", "INFO"),
        (150, 15.0, "memory script:a 16: split equally, divergence not measured yet", "WARN"),
        (
            233,
            23.3,
            "memory script:a 16 (weighted CKLD 1.5 nats, 1.2-1.9), measured on the traffic "
            "until tick 230",
            "INFO",
        ),
    ]
    assert engine.logged[0] == f"social-stgcnn in {engine.train_cfg.precision} on cpu"
    assert engine.logged[1] == "[1] script:a?label=a (seed 11): 15 s, memory -"
    assert engine.logged[2] == "[2] script:b?label=b (seed 12): 15 s, memory {'script:a': 16}"


def test_blocks_are_counted_from_each_scenario_start():
    # 30 s scenarios: blocks of 100 ticks (capped), the second of every 4 held out, so in each
    # scenario held-out windows lie in ticks 100-199 (made 119-159) and training ones in 0-99
    # or 200-299 (made 19-59, 219-259); the second scenario starts 3 blocks in, on tick 300
    engine, _ = run_loop(loop={"seconds_per_scenario": 30})
    for name in ("script:a", "script:b"):
        kept = [(window_frames(p)[19], h) for n, p, h in engine.learner.windows if n == name]
        assert [m for m, h in kept if h] == list(range(119, 160))
        assert [m for m, h in kept if not h] == [*range(19, 60), *range(219, 260)]
        score = engine.result.online[name]
        assert (score.windows, score.holdout) == (82, 41)
    assert [s["block_ticks"] for s in engine.result.segments] == [100, 100]


def test_loop_metrics_reports_what_the_run_measured():
    engine, _ = run_loop(("script:a?faults=2",))
    engine.result.wall_seconds, engine.result.sim_seconds = 0.2468, 15.26
    engine.result.rss_mb = [101.26, 99.94]
    metrics = loop_metrics(engine, {"stream": "s"})
    assert metrics["online"] == {"script:a": engine.result.online["script:a"].as_dict()}
    assert metrics["segments"] is engine.result.segments
    assert metrics["forgetting_curve"] is engine.result.forgetting_curve
    assert metrics["online_curve"] is engine.result.online_curve
    # 15.26 s simulated in 0.2468 s: 61.8314... x real time; the sink's 1.23456 s are 5.00227
    # times the wall time (a made-up figure); rounded to 3, 1, 2, 3 and 4 decimals
    figures = ("realtime_factor", "sim_seconds", "seconds", "rerun_seconds", "rerun_share")
    assert [metrics[k] for k in figures] == [61.831, 15.3, 0.25, 1.235, 5.0023]
    # a run's own survived faults count as restarts
    assert metrics["faults"] == {"simulator_restarts": 2, "sink_failures": 0}
    assert (metrics["train_steps"], metrics["skipped_steps"]) == (23, 0)
    assert (metrics["projections"], metrics["qp_failures"]) == (0, 0)
    assert metrics["interrupted"] is False and metrics["rss_mb"] == [101.3, 99.9]
    assert metrics["config"] == {"stream": "s"}


def test_at_most_max_agents_nearest_the_ego_are_predicted():
    engine, sink = run_loop(("script:a",), online={"max_agents": 2})
    for tick, _, agents, history, predictions in sink.ticks:
        # every agent's observed path goes to the sink, the unpredicted ones' too
        assert history.shape == (len(agents.track_ids), 20, 2)
        if predictions is None:
            continue
        others = [t for t in (1, 2, 4) if t != 4 or LIFE_4[0] + 19 <= tick < LIFE_4[1]]
        nearest = min(others, key=lambda t: math.dist(position(t, tick), position(0, tick)))
        assert predictions.track_ids.tolist() == [0, nearest]
        assert predictions.mean.shape == predictions.cv.shape == (2, 40, 2)
        assert predictions.sigma.shape == (2, 40, 2) and predictions.rho.shape == (2, 40)
    assert all(len(obs) == 2 for obs in engine.learner.predicted)
    # two agents are enough for a window (min_agents)
    assert engine.learner.windows and all(len(p) == 2 for _, p, _ in engine.learner.windows)


def test_the_ego_stays_the_flagged_agent_while_it_is_there():
    engine, sink = run_loop(("script:a?ego=first",))
    for tick, _, agents, _, predictions in sink.ticks:
        assert agents.track_ids[agents.is_ego].tolist() == [1], tick
        if predictions is not None:
            assert predictions.track_ids[0] == 1


def test_a_new_recording_starts_a_fresh_history():
    # frames 0-79 are recording r0, then r1 restarts the script at its frame 0 (tick 80); a
    # chunk holds one recording, so chunks of 10 frames
    engine, sink = run_loop(("script:a?switch_at=80",), loop={"chunk_frames": 10})
    predicted = [tick for tick, _, _, _, p in sink.ticks if p is not None]
    assert predicted == [*range(19, 80), *range(99, 150)]
    # a prediction of r0 is never scored against r1: made 19-39 scored by tick 79, then r1's
    made = [m for m, _, _, _ in sink.truth]
    assert made == [*range(19, 40), *range(99, 110)]
    for _, positions, _ in engine.learner.windows:
        frames = window_frames(positions)
        assert frames.tolist() == list(range(frames[0], frames[0] + 60))


def test_the_ego_falls_back_to_the_first_agent_when_none_is_flagged():
    # only track 4 is flagged, on its first frame (30): before, no ego is known and the first
    # agent (track 0) is the ego; track 4 stays the ego while it lives, then track 0 again
    engine, sink = run_loop(("script:a?ego=four",))
    egos = [agents.track_ids[agents.is_ego].tolist() for _, _, agents, _, _ in sink.ticks]
    assert egos == [[0]] * 30 + [[4]] * 70 + [[0]] * 50
    assert engine.result.simulator_restarts == 0
    # the ego is predicted first once it has 20 frames of history (track 4: from frame 49)
    for tick, _, _, _, predictions in sink.ticks:
        if predictions is not None and not 30 <= tick < 49:
            assert predictions.track_ids[0] == egos[tick][0]


def test_an_agent_exactly_at_the_perception_radius_is_perceived():
    _, sink = run_loop(("script:a?edge=yes",))
    predicted = [p.track_ids.tolist() for *_, p in sink.ticks if p is not None]
    assert len(predicted) == 131 and all(ids[-1] == 5 for ids in predicted)


def test_an_empty_chunk_costs_no_tick():
    engine, sink = run_loop(("script:a?empty_first=yes",))
    assert len(sink.ticks) == 150 and engine.result.online["script:a"].predictions == 131


def test_a_crashed_simulator_is_reopened_with_a_derived_seed_and_a_fresh_history():
    # the first run crashes at its second chunk, after frames 0-49; the reopened run starts at
    # its frame 0 on tick 50, so predictions resume at tick 69 and none made before is scored
    engine, sink = run_loop(("script:a?fail_runs=1&fail_chunk=2",))
    assert OPENED == [("x", 11), ("x", derive_seed(11, 1))]
    assert engine.result.simulator_restarts == 1
    assert (
        engine.logged[2]
        == "    simulator fault (RuntimeError: scripted simulator crash); restart 1"
    )
    predicted = [tick for tick, _, _, _, p in sink.ticks if p is not None]
    assert predicted == [*range(19, 50), *range(69, 150)] and len(sink.ticks) == 150
    assert [m for m, _, _, _ in sink.truth] == list(range(69, 110))
    assert engine.result.segments[0]["ticks"] == 150
    for _, positions, _ in engine.learner.windows:
        frames = window_frames(positions)
        assert frames.tolist() == list(range(frames[0], frames[0] + 60))


def test_a_simulator_that_keeps_crashing_is_given_up_after_max_restarts():
    spec = "script:a?fail_runs=100&fail_chunk=2"  # each run crashes after its first chunk
    engine, sink = run_loop((spec, "script:b"), loop={"max_restarts": 1})
    seeds_tried = [seed for _, seed in OPENED]
    assert seeds_tried[:2] == [11, derive_seed(11, 1)]
    assert len(OPENED) == 2 + 1
    assert engine.result.simulator_restarts == 2
    assert f"    {spec}: 2 faults, moving on to the next scenario" in engine.logged
    first, second = engine.result.segments
    assert 0 < first["ticks"] < 150 and second["ticks"] == 150
    assert [name for _, _, name, _ in sink.maps] == ["script:a", "script:b"]


def test_a_simulator_that_crashes_before_simulating_anything_fails_the_run():
    with pytest.raises(SimulatorError) as error:
        run_loop(("script:a?fail_runs=100", "script:b"), loop={"max_restarts": 2})
    assert str(error.value) == (
        "script:a?fail_runs=100: the simulator failed 3 times in a row and simulated nothing, "
        "last: RuntimeError: scripted simulator crash"
    )
    assert len(OPENED) == 3


def test_an_error_of_the_learner_is_not_taken_for_a_simulator_fault(monkeypatch):
    def broken(self, obs):
        raise ValueError("a bug in the learner")

    monkeypatch.setattr(ScriptedLearner, "predict", broken)
    with pytest.raises(ValueError, match="a bug in the learner"):
        run_loop(("script:a",))
    assert len(OPENED) == 1


def test_a_data_error_of_the_source_ends_the_run_instead_of_restarting_it():
    with pytest.raises(ScenarioError, match=r"^tracks.csv:51: column x='abc' is not a number$"):
        run_loop(("script:a?bad_data=yes",))
    assert len(OPENED) == 1


def test_the_duration_cuts_the_stream():
    engine, _ = run_loop(("script:a", "script:b", "script:c"), loop={"duration": 20.0})
    segments = engine.result.segments
    assert [(s["scenario"], s["ticks"], s["block_ticks"]) for s in segments] == [
        ("script:a", 150, 75),
        ("script:b", 50, 64),
    ]
    assert engine.result.sim_seconds == pytest.approx(20.0)
    assert engine.result.online["script:b"].seconds == pytest.approx(5.0)
    assert len(OPENED) == 2


def test_ctrl_c_ends_the_run_consolidated_and_keeps_the_partial_scenario():
    engine, sink = run_loop(("script:a", "script:b?interrupt_chunk=2"))
    result = engine.result
    assert result.interrupted and engine.logged[-1] == "interrupted: finishing cleanly"
    assert engine.learner.events[-1] == ("end", "script:b")
    assert [(s["scenario"], s["ticks"]) for s in result.segments] == [
        ("script:a", 150),
        ("script:b", 50),
    ]
    assert len(sink.ticks) == 200


def test_frames_at_another_rate_are_refused():
    with pytest.raises(SimloopError, match=r"^script:a\?dt=0.2: frames 0.2 s apart; the online"):
        run_loop(("script:a?dt=0.2",))


def test_run_online_writes_checkpoint_metrics_and_report_even_after_ctrl_c(tmp_path):
    out = tmp_path / "nested" / "run"
    loop, train, online = LoopConfig(**LOOP), TrainConfig(seed=5), OnlineConfig()
    variants = iter([(parse_spec("script:a"), 11), (parse_spec("script:b?interrupt_chunk=2"), 12)])
    logged: list[str] = []
    metrics, sink = run_online(
        variants,
        loop,
        train,
        online,
        VizConfig(mode="save", out_dir=out),
        {"script_probe": "1"},
        logged.append,
        "script:a,script:b?interrupt_chunk=2",
    )
    assert OPTIONS == [{"script_probe": "1"}] * 2
    assert metrics["interrupted"] is True and logged[-1] == "interrupted: finishing cleanly"
    assert [s["ticks"] for s in metrics["segments"]] == [150, 50]
    assert json.loads((out / "metrics.json").read_text()) == json.loads(json.dumps(metrics))
    assert metrics["config"] == {
        "loop": asdict(loop),
        "train": asdict(train),
        "online": asdict(online),
        "stream": "script:a,script:b?interrupt_chunk=2",
    }
    state = torch.load(out / "checkpoint.pt")
    assert state.keys() == {"scripted"} and state["scripted"].tolist() == [1.0]
    assert "script:b" in (out / "report.md").read_text()
    # the sink was closed: the recording is on disk; no temporary file is left behind
    assert not sink.enabled and sink.path == out / "recording.rrd"
    assert (out / "recording.rrd").stat().st_size > 0
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []


def test_run_online_reuses_its_folder_and_hands_warnings_to_the_caller(tmp_path, monkeypatch):
    out = tmp_path / "run"
    out.mkdir()
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    warned: list[str] = []
    viz_cfg = VizConfig(mode="spawn", out_dir=out)
    metrics, _ = run_online(
        iter([]), LoopConfig(), TrainConfig(), OnlineConfig(), viz_cfg, warn=warned.append
    )
    assert warned == ["rerun spawn: no display (DISPLAY/WAYLAND_DISPLAY); saving instead"]
    assert metrics["config"]["stream"] == "" and metrics["segments"] == []
    assert (out / "metrics.json").exists() and (out / "checkpoint.pt").exists()


def test_with_a_duration_each_later_scenario_says_how_long_is_left():
    engine, _ = run_loop(("script:a", "script:b", "script:c"), loop={"duration": 45.0})
    starts = [line for line in engine.logged if line.startswith("[")]
    assert len(starts) == 3 and "left" not in starts[0]
    assert all(re.search(r", about \d+:\d\d:\d\d left$", line) for line in starts[1:])


def test_the_cv_gate_gives_way_to_cv_once_the_model_is_worse_and_leaves_its_figures_alone():
    # the scripted model errs OFFSET * k sideways more than CV: worse from the first score on
    off, off_sink = run_loop()
    engine, sink = run_loop(loop={"cv_gate": True})
    gated = engine.result
    for name in ("script:a", "script:b"):
        plain, score = off.result.online[name].as_dict(), gated.online[name].as_dict()
        # the model's own figures are the same with the gate as without it
        own = ("gated_ade", "gated_fde", "cv_predictions")
        assert [score[k] for k in score if k not in own] == [
            plain[k] for k in plain if k not in own
        ]
        assert plain["gated_ade"] == plain["ade"] and plain["cv_predictions"] == 0
        # the model's paths until its first prediction was scored (40 ticks after it), mostly
        # CV's after
        assert score["cv_predictions"] == score["predictions"] - 41
        assert score["cv_ade"] < score["gated_ade"] < score["ade"]
    assert gated.forgetting_curve == off.result.forgetting_curve
    assert engine.learner.windows and len(engine.learner.windows) == len(off.learner.windows)
    # CV takes over once per scenario, 41 ticks after its first prediction, and says why
    turns = [e for e in sink.events if e[2].startswith("prediction:")]
    assert [level for *_, level in turns] == ["WARN", "WARN"]
    assert turns[1][0] - turns[0][0] == 150
    pattern = (
        r"prediction: mostly constant velocity \(share ([\d.]+); recent ADE ([\d.]+) m, "
        r"CV's ([\d.]+) m\)"
    )
    for _, _, text, _ in turns:
        share, model, cv = map(float, re.fullmatch(pattern, text).groups())
        assert model > cv and share == pytest.approx(cv**4 / (cv**4 + model**4), abs=0.006)
    gate = {tick: values["cv_gate"] for tick, _, values in sink.scalars if "cv_gate" in values}
    first, second = turns[0][0], turns[1][0]
    assert {v for t, v in gate.items() if t < first or 150 <= t < second} == {0.0}
    assert all(0.5 < v < 1 for t, v in gate.items() if first < t < 150 or t > second)
    assert not any("cv_gate" in values for _, _, values in off_sink.scalars)


def test_the_gates_blend_weighs_each_predictor_by_its_recent_error():
    gate = CvGate(span=2)
    assert gate.model_weight == 1.0  # nothing scored: the model's paths
    gate.add(model_ade=2.0, cv_ade=1.0, agents=1)  # the first score sets both averages
    assert (gate.model, gate.cv) == (2.0, 1.0) and gate.model_weight == pytest.approx(1 / 17)
    gate.add(model_ade=4.0, cv_ade=8.0, agents=2)  # 2 agents of mean 2 and 4 m: keep (1/2)^2
    assert (gate.model, gate.cv) == (2.0 * 0.25 + 2.0 * 0.75, 1.0 * 0.25 + 4.0 * 0.75)
    gate.restart()
    assert gate.model is None and gate.model_weight == 1.0
