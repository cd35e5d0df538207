"""The highway-env source: continuous runs, stable ids, frames, seeds, isolation, faults."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle

from scenarios.errors import ScenarioError
from scenarios.highway import SOURCE
from scenarios.spec import get_source, parse_spec
from scenarios.tracks import COLUMNS, Tracks


def take(scenario: str, params: dict, seed: int, chunks: int, chunk_frames: int) -> list[Tracks]:
    run = SOURCE.open(scenario, params, seed, {}, chunk_frames)
    try:
        return [next(run) for _ in range(chunks)]
    finally:
        run.close()


def chunk_bytes(parts: list[Tracks]) -> bytes:
    blobs = [getattr(p, name).tobytes() for p in parts for name in COLUMNS]
    blobs += [line.tobytes() for p in parts for line in p.map_lines]
    return b"".join(blobs)


def ego_ids_by_frame(tracks: Tracks) -> np.ndarray:
    order = np.argsort(tracks.frame[tracks.ego])
    return tracks.track_id[tracks.ego][order]


def distance_to_polylines(points: np.ndarray, lines: tuple[np.ndarray, ...]) -> np.ndarray:
    a = np.concatenate([line[:-1] for line in lines])
    b = np.concatenate([line[1:] for line in lines])
    ab = b - a
    ap = points[:, None, :] - a[None]
    t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    nearest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - nearest, axis=-1).min(axis=1)


@pytest.fixture(scope="module")
def merge_chunks() -> list[Tracks]:
    """300 frames of merge (seed 3) in chunks of 100: spans two ego episode resets."""
    return take("merge", {}, 3, 3, 100)


def test_registered_as_highway_source() -> None:
    source = get_source("highway")
    assert source is SOURCE and source.name == "highway" and source.simulated
    assert set(source.scenarios({})) == {"merge", "roundabout", "intersection", "highway"}


def test_seeded_variants_stay_inside_the_allowed_ranges() -> None:
    rng = np.random.default_rng(0)
    for definition in SOURCE.scenarios({}).values():
        for param in definition.params:
            param.check(param.default, "test")
            for _ in range(20):
                param.check(param.draw(rng), "test")


def test_frames_are_contiguous_across_chunks(merge_chunks: list[Tracks]) -> None:
    for k, chunk in enumerate(merge_chunks):
        assert np.array_equal(np.unique(chunk.frame), np.arange(100 * k, 100 * (k + 1)))
    assert merge_chunks[0].dt == pytest.approx(0.1)


def test_ids_are_stable_and_positions_continuous(merge_chunks: list[Tracks]) -> None:
    run = Tracks.concat(merge_chunks)
    assert run.track_breaks == 0
    starts, _, lengths, _ = run.segments()
    same_track = np.ones(len(run) - 1, dtype=bool)
    same_track[starts[1:] - 1] = False
    step = np.hypot(np.diff(run.x), np.diff(run.y))[same_track]
    speed = np.hypot(run.vx, run.vy)[:-1][same_track]
    assert (step <= speed * 0.1 + 0.5).all()
    assert lengths.max() > 100  # some vehicles live across a chunk boundary


def test_episode_reset_gives_fresh_ids(merge_chunks: list[Tracks]) -> None:
    run = Tracks.concat(merge_chunks)
    ego = ego_ids_by_frame(run)
    resets = np.flatnonzero(np.diff(ego)) + 1
    assert len(resets) >= 1
    for frame in resets:
        before = run.track_id[run.frame < frame]
        after = run.track_id[run.frame >= frame]
        assert after.min() > before.max()


def test_ego_marked_once_per_frame_and_follows_its_target_speed() -> None:
    (slow,) = take("highway", {"ego_speed": 15.0}, 1, 1, 80)
    (fast,) = take("highway", {"ego_speed": 30.0}, 1, 1, 80)
    for chunk in (slow, fast):
        assert np.array_equal(np.sort(chunk.frame[chunk.ego]), np.arange(80))
    late_speed = [np.hypot(c.vx, c.vy)[c.ego & (c.frame >= 60)].mean() for c in (slow, fast)]
    assert late_speed[0] < 17.0 and late_speed[1] > late_speed[0] + 5.0


def test_velocity_points_along_heading_and_motion(merge_chunks: list[Tracks]) -> None:
    run = Tracks.concat(merge_chunks)
    speed = np.hypot(run.vx, run.vy)
    moving = speed > 1.0
    velocity_angle = np.arctan2(run.vy, run.vx)
    assert np.allclose(np.sin(velocity_angle - run.heading)[moving], 0.0, atol=1e-9)
    assert ((run.heading >= -np.pi) & (run.heading < np.pi)).all()
    starts, _, _, _ = run.segments()
    same_track = np.ones(len(run) - 1, dtype=bool)
    same_track[starts[1:] - 1] = False
    motion = np.arctan2(np.diff(run.y), np.diff(run.x))
    off = np.abs(np.angle(np.exp(1j * (motion - run.heading[:-1]))))[same_track & moving[:-1]]
    assert np.mean(off < 0.15) > 0.97


def test_roundabout_turns_counter_clockwise_in_the_right_handed_frame() -> None:
    (chunk,) = take("roundabout", {"roundabout_radius": 20.0, "roundabout_lanes": 2}, 2, 1, 100)
    ring = (np.hypot(chunk.x, chunk.y) < 30.0) & (np.hypot(chunk.vx, chunk.vy) > 1.0)
    assert ring.sum() > 20
    angular = chunk.x * chunk.vy - chunk.y * chunk.vx
    assert (angular[ring] > 0).mean() > 0.95


def test_merge_ramp_joins_from_the_right(merge_chunks: list[Tracks]) -> None:
    first = merge_chunks[0]
    at_start = first.frame == 0
    ego = at_start & first.ego
    assert abs(first.heading[ego][0]) < 0.1  # the ego drives towards +x
    ramp_y = min(line[:, 1].min() for line in first.map_lines)
    highway_y = first.y[ego][0]
    assert ramp_y < highway_y - 8.0  # the ramp lies to the right of the direction of travel


@pytest.mark.parametrize("scenario", ["merge", "roundabout", "intersection", "highway"])
def test_vehicles_drive_on_the_map_lines(scenario: str) -> None:
    first, second = take(scenario, {}, 4, 2, 20)
    assert first.map_lines and not second.map_lines
    assert (first.agent_type == 0).all() and (first.length == 5.0).all()
    lane_gap = distance_to_polylines(np.column_stack([first.x, first.y]), first.map_lines)
    assert np.percentile(lane_gap, 95) < 2.5


def test_same_seed_same_bytes_other_seed_differs(merge_chunks: list[Tracks]) -> None:
    again = take("merge", {}, 3, 3, 100)
    other = take("merge", {}, 4, 3, 100)
    assert chunk_bytes(again) == chunk_bytes(merge_chunks)
    assert chunk_bytes(other) != chunk_bytes(merge_chunks)


def test_vehicle_count_param_changes_traffic() -> None:
    (few,) = take("merge", {"vehicles_count": 1}, 0, 1, 5)
    (many,) = take("merge", {"vehicles_count": 12}, 0, 1, 5)
    assert few.n_tracks < many.n_tracks
    assert many.n_tracks >= 8


def test_lane_count_param_changes_geometry() -> None:
    def lane_rows(lanes: int) -> int:
        (chunk,) = take("highway", {"lanes_count": lanes}, 0, 1, 2)
        return len({round(float(line[0, 1]), 3) for line in chunk.map_lines})

    assert lane_rows(2) < lane_rows(4)


def test_intersection_spawns_traffic_during_an_episode() -> None:
    def new_ids_within_first_episode(probability: float) -> int:
        (chunk,) = take("intersection", {"spawn_probability": probability}, 5, 1, 60)
        ego = ego_ids_by_frame(chunk)
        episode = chunk.frame < (int(np.argmax(ego != ego[0])) or len(ego))
        at_start = set(chunk.track_id[episode & (chunk.frame == 0)].tolist())
        return len(set(chunk.track_id[episode].tolist()) - at_start)

    assert new_ids_within_first_episode(0.0) == 0
    assert new_ids_within_first_episode(1.0) >= 2


def test_spec_params_reach_the_simulator() -> None:
    spec = parse_spec("highway:merge?vehicles_count=0&lanes_count=1")
    params = spec.resolve(seed=7)
    (chunk,) = take("merge", params, 7, 1, 3)
    assert chunk.n_tracks == 2  # the ego and the vehicle on the ramp


def test_intersection_run_does_not_change_a_merge_run(monkeypatch: pytest.MonkeyPatch) -> None:
    constants = ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "TIME_WANTED")
    before = {name: getattr(IDMVehicle, name) for name in constants}
    merge_before = chunk_bytes(take("merge", {}, 11, 2, 40))
    take("intersection", {}, 11, 2, 40)
    assert {name: getattr(IDMVehicle, name) for name in constants} == before
    assert chunk_bytes(take("merge", {}, 11, 2, 40)) == merge_before
    for name in constants:  # restored at teardown
        monkeypatch.setattr(IDMVehicle, name, getattr(IDMVehicle, name))
    gym.make("intersection-v2", disable_env_checker=True)  # plain env: rewrites IDMVehicle
    assert IDMVehicle.DISTANCE_WANTED != before["DISTANCE_WANTED"]
    assert chunk_bytes(take("merge", {}, 11, 2, 40)) == merge_before


def test_a_failing_step_restarts_the_episode_and_is_counted() -> None:
    run = SOURCE.open("merge", {}, 2, {}, 30)
    try:
        first = next(run)
        assert run.faults == 0

        def broken_act() -> None:
            raise RuntimeError("injected failure")

        run.env.road.act = broken_act
        second = next(run)
        assert run.faults == 1 and "injected failure" in run.last_fault
        assert np.array_equal(np.unique(second.frame), np.arange(30, 60))
        assert second.track_id[second.frame == 31].min() > first.track_id.max()
        run.env.road.act = broken_act

        def broken_reset(**_: object) -> None:
            raise RuntimeError("reset broken")

        run.env.reset = broken_reset
        with pytest.raises(ScenarioError, match="5 times in a row"):
            next(run)
        assert run.faults == 1 + 1 + 5
    finally:
        run.close()


@pytest.mark.parametrize(
    ("scenario", "params", "seed", "chunk_frames", "message"),
    [
        ("parking", {}, 0, 10, "unknown scenario highway:parking"),
        ("merge", {"lane_count": 2}, 0, 10, "unknown parameter 'lane_count'"),
        ("merge", {"lanes_count": 9}, 0, 10, "lanes_count=9 out of range"),
        ("merge", {"lanes_count": 2.5}, 0, 10, "lanes_count=2.5 must be an integer"),
        ("merge", {"sim_hz": 15}, 0, 10, "sim_hz=15 must be a multiple of 10"),
        ("intersection", {"destination": "o9"}, 0, 10, "destination='o9' not one of"),
        ("merge", {}, -1, 10, "seed must be a non-negative integer"),
        ("merge", {}, 0, 0, "chunk_frames must be a positive integer"),
    ],
)
def test_bad_input_raises_one_line_scenario_error(
    scenario: str, params: dict, seed: int, chunk_frames: int, message: str
) -> None:
    with pytest.raises(ScenarioError, match=message) as error:
        SOURCE.open(scenario, params, seed, {}, chunk_frames)
    assert "\n" not in str(error.value)


def test_faster_simulation_rate_keeps_the_10_hz_frames() -> None:
    (chunk,) = take("merge", {"sim_hz": 20}, 0, 1, 20)
    assert np.array_equal(np.unique(chunk.frame), np.arange(20))
    ego_x = chunk.x[chunk.ego][np.argsort(chunk.frame[chunk.ego])]
    assert np.diff(ego_x).mean() == pytest.approx(3.0, abs=0.5)  # about 30 m/s at 0.1 s


def test_driver_params_hold_after_the_intersection_env_rewrites_them() -> None:
    params = {"idm_jam_distance_m": 12.0, "idm_accel": 2.0, "idm_comfort_decel": 4.0}
    run = SOURCE.open("intersection", params, 0, {}, 10)
    try:
        next(run)
        driver = run.env.road.vehicles[0]
        assert (driver.DISTANCE_WANTED, driver.COMFORT_ACC_MAX, driver.COMFORT_ACC_MIN) == (
            12.0,
            2.0,
            -4.0,
        )
    finally:
        run.close()
