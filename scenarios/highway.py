"""highway-env source: merge, roundabout, intersection and highway runs recorded at 10 Hz.

Each run builds one highway-env environment (highway-env 1.12: ``merge-generic-v1``,
``roundabout-generic-v1``, ``intersection-v2``, ``highway-v0``; no v1 of the last exists), resets it
with a seed derived from the run's seed, swaps the env's controlled vehicle for an IDM/MOBIL
autopilot and then drives the road itself (``road.act(); road.step(1 / sim_hz)``, ``sim_hz / 10``
sub-steps per 0.1 s frame) instead of calling ``env.step``, whose observation costs several times
the simulation. When the ego's episode ends (crash, off road, the env's own end such as passing
the merge or arriving at the intersection exit, or ``episode_s``) the env is reset with the next
derived seed and the run goes on: frames keep counting and new vehicles get fresh track ids.

Coordinates: highway-env draws its y axis pointing down, so its raw (x, y, heading) read as a
right-handed frame would mirror the road (traffic on the left, clockwise roundabouts). Tracks
here are the rendered picture in a right-handed frame: ``y = -y_env`` and
``heading = -heading_env`` (radians CCW from +x, wrapped to [-pi, pi)); velocities are
``speed * (cos heading, sin heading)`` as highway-env defines them, positions are vehicle centres.
Map lines (lane centres and every marked lane edge) use the same frame.

Isolation: drivers are a fresh IDMVehicle subclass per run, holding a snapshot of IDMVehicle's
constants taken at import plus the run's driver parameters, so the class constants the
intersection env rewrites on reset (jam distance, comfort accelerations) change only that run's
class; the run re-applies its own values after every reset. The intersection env's 3 s warm-up
inside reset still runs with the env's own values (7 m, 6 and -3 m/s2, this source's defaults).
"""

from __future__ import annotations

import itertools
import logging
import math
import weakref
from collections.abc import Mapping
from dataclasses import dataclass

import gymnasium as gym
import highway_env  # noqa: F401  (registers the highway-env ids with gymnasium)
import numpy as np
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle

from scenarios.errors import ScenarioError, SimulatorError
from scenarios.seeds import derive_seed
from scenarios.spec import Param, ScenarioDef, Value, checked_request
from scenarios.tracks import AGENT_TYPES, FRAME_SECONDS, Tracks

_LOG = logging.getLogger(__name__)

_IDM_CONSTANTS: dict[str, object] = {
    name: getattr(IDMVehicle, name)
    for name in dir(IDMVehicle)
    if name.isupper() and not callable(getattr(IDMVehicle, name))
}
"""IDMVehicle's class constants (and those it inherits) as imported, before any env touched them."""

_DRIVER_ATTRIBUTES: dict[str, tuple[str, float]] = {
    "idm_time_gap_s": ("TIME_WANTED", 1.0),
    "idm_accel": ("COMFORT_ACC_MAX", 1.0),
    "idm_comfort_decel": ("COMFORT_ACC_MIN", -1.0),
    "idm_jam_distance_m": ("DISTANCE_WANTED", 1.0),
    "mobil_politeness": ("POLITENESS", 1.0),
    "mobil_min_gain": ("LANE_CHANGE_MIN_ACC_GAIN", 1.0),
    "mobil_max_braking": ("LANE_CHANGE_MAX_BRAKING_IMPOSED", 1.0),
}
"""Driver parameter -> (IDMVehicle constant, sign); comfort deceleration is negative there."""

_TRACK_ID = "_simloop_track_id"
"""Attribute that tags a highway-env vehicle with its track id on first sight (id() is reused)."""

_CAR = AGENT_TYPES.index("car")

_DRIVER_CLASSES: weakref.WeakValueDictionary[str, type] = weakref.WeakValueDictionary()
"""Per-run driver classes by name, so highway-env's ``other_vehicles_type`` path can find them."""

_DRIVER_SERIAL = itertools.count()


def __getattr__(name: str) -> type:
    """A per-run driver class registered under ``name`` (highway-env imports it by path)."""
    try:
        return _DRIVER_CLASSES[name]
    except KeyError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None


@dataclass(frozen=True)
class HighwaySettings:
    """Recorder settings shared by every highway-env scenario."""

    frame_dt_s: float = FRAME_SECONDS
    """Time between recorded frames (s): the 10 Hz of the paper's data."""
    map_step_m: float = 1.0
    """Spacing of the samples along curved lanes for map_lines (m); straight lanes take 2 points."""
    max_consecutive_faults: int = 5
    """highway-env failures in a row (reset or step) before the run gives up with ScenarioError."""


@dataclass(frozen=True)
class _HighwayScenario:
    """A scenario of this source: its definition, env id and which params go to the env config."""

    definition: ScenarioDef
    env_id: str
    env_keys: tuple[str, ...]
    spawns_traffic: bool = False


def _driver_params(accel: float, decel: float, jam_m: float) -> tuple[Param, ...]:
    """IDM and MOBIL parameters of every driver (ego included), with per-scenario IDM defaults."""
    return (
        Param("idm_time_gap_s", 1.5, "IDM desired time gap (s)", 0.1, 5.0, vary=(1.0, 2.0)),
        Param(
            "idm_accel",
            accel,
            "IDM comfortable acceleration (m/s2)",
            0.3,
            10.0,
            vary=(0.75 * accel, 1.25 * accel),
        ),
        Param(
            "idm_comfort_decel",
            decel,
            "IDM comfortable deceleration (m/s2, positive)",
            0.5,
            10.0,
            vary=(0.75 * decel, 1.25 * decel),
        ),
        Param(
            "idm_jam_distance_m",
            jam_m,
            "IDM jam distance to the leader (m)",
            1.0,
            30.0,
            vary=(0.75 * jam_m, 1.25 * jam_m),
        ),
        Param("mobil_politeness", 0.0, "MOBIL politeness factor", 0.0, 1.0, vary=(0.0, 0.5)),
        Param(
            "mobil_min_gain", 0.2, "MOBIL lane-change threshold (m/s2)", 0.0, 3.0, vary=(0.1, 0.4)
        ),
        Param(
            "mobil_max_braking",
            2.0,
            "MOBIL safe braking imposed on the new follower (m/s2)",
            0.5,
            9.0,
            vary=(1.5, 3.0),
        ),
    )


def _road_params(
    lanes: tuple[int, int, tuple[int, int]],
    vehicles: tuple[int, int, tuple[int, int]],
    vehicles_help: str,
) -> tuple[Param, ...]:
    """The lane and vehicle counts of a straight road, each (default, most, vary range)."""
    return (
        Param("lanes_count", lanes[0], "highway lanes", 1, lanes[1], vary=lanes[2]),
        Param("vehicles_count", vehicles[0], vehicles_help, 0, vehicles[1], vary=vehicles[2]),
    )


def _run_params(ego_speed: float, episode_s: float) -> tuple[Param, ...]:
    """Speeds, episode length and simulation rate, with per-scenario defaults."""
    return (
        Param(
            "ego_speed",
            ego_speed,
            "target speed of the ego autopilot (m/s)",
            1.0,
            40.0,
            vary=(0.8 * ego_speed, 1.05 * ego_speed),
        ),
        Param(
            "speed_scale",
            1.0,
            "factor on the other vehicles' target speeds (lane limits cap)",
            0.3,
            2.0,
            vary=(0.8, 1.05),
        ),
        Param("episode_s", episode_s, "longest ego episode before a reset (s)", 1.0, 3600.0),
        Param(
            "sim_hz",
            10,
            "highway-env simulation rate (Hz, a multiple of the 10 Hz frames)",
            10,
            100,
        ),
    )


_SCENARIOS: dict[str, _HighwayScenario] = {
    "merge": _HighwayScenario(
        ScenarioDef(
            "merge",
            "highway with an on-ramp merging from the right (merge-generic-v1)",
            (
                *_road_params((2, 5, (2, 3)), (6, 30, (3, 10)), "vehicles spawned on the highway"),
                Param(
                    "before_merge_length",
                    150.0,
                    "ramp length before it converges (m)",
                    60.0,
                    500.0,
                    vary=(100.0, 200.0),
                ),
                Param(
                    "converge_merge_length",
                    80.0,
                    "converging ramp section (m)",
                    20.0,
                    300.0,
                    vary=(60.0, 120.0),
                ),
                Param(
                    "parallel_merge_length",
                    80.0,
                    "parallel section to merge in (m)",
                    20.0,
                    300.0,
                    vary=(50.0, 120.0),
                ),
                Param("after_merge_length", 150.0, "highway after the merge (m)", 90.0, 1000.0),
                *_driver_params(3.0, 5.0, 10.0),
                *_run_params(30.0, 30.0),
            ),
        ),
        "merge-generic-v1",
        (
            "lanes_count",
            "vehicles_count",
            "before_merge_length",
            "converge_merge_length",
            "parallel_merge_length",
            "after_merge_length",
        ),
    ),
    "roundabout": _HighwayScenario(
        ScenarioDef(
            "roundabout",
            "four-arm roundabout, counter-clockwise traffic (roundabout-generic-v1)",
            (
                Param(
                    "roundabout_radius",
                    20.0,
                    "radius of the inner ring lane (m)",
                    10.0,
                    60.0,
                    vary=(15.0, 30.0),
                ),
                Param("roundabout_lanes", 2, "ring lanes", 1, 4, vary=(1, 3)),
                Param(
                    "vehicles_count",
                    5,
                    "vehicles spawned around the roundabout",
                    0,
                    30,
                    vary=(3, 10),
                ),
                *_driver_params(3.0, 5.0, 10.0),
                *_run_params(8.0, 17.0),
            ),
        ),
        "roundabout-generic-v1",
        ("roundabout_radius", "roundabout_lanes", "vehicles_count"),
    ),
    "intersection": _HighwayScenario(
        ScenarioDef(
            "intersection",
            "four-way priority intersection with spawning traffic (intersection-v2)",
            (
                Param("initial_vehicle_count", 10, "vehicles placed at reset", 1, 30, vary=(6, 14)),
                Param(
                    "spawn_probability",
                    0.6,
                    "chance of a new vehicle per spawn period",
                    0.0,
                    1.0,
                    vary=(0.4, 0.8),
                ),
                Param("spawn_period_s", 1.0, "time between spawn attempts (s)", 0.1, 10.0),
                Param(
                    "destination",
                    "o1",
                    "exit the ego drives to",
                    choices=("o1", "o2", "o3"),
                    vary=("o1", "o2", "o3"),
                ),
                *_driver_params(6.0, 3.0, 7.0),
                *_run_params(9.0, 13.0),
            ),
        ),
        "intersection-v2",
        ("initial_vehicle_count", "destination"),
        spawns_traffic=True,
    ),
    "highway": _HighwayScenario(
        ScenarioDef(
            "highway",
            "straight multi-lane highway (highway-v0)",
            (
                *_road_params((3, 6, (2, 4)), (20, 60, (10, 30)), "vehicles besides the ego"),
                Param(
                    "vehicles_density",
                    1.0,
                    "traffic density factor (1 = env default)",
                    0.2,
                    3.0,
                    vary=(0.7, 1.5),
                ),
                *_driver_params(3.0, 5.0, 10.0),
                *_run_params(25.0, 40.0),
            ),
        ),
        "highway-v0",
        ("lanes_count", "vehicles_count", "vehicles_density"),
    ),
}

_CHEAP_OBSERVATION = {"type": "AttributesObservation", "attributes": ["time"]}
"""The env still observes once per reset: the cheapest observation highway-env offers."""


def _driver_constants(params: Mapping[str, Value]) -> dict[str, float]:
    """The IDMVehicle constants set by a run's driver parameters (m, s, m/s2)."""
    return {
        attribute: sign * float(params[name])
        for name, (attribute, sign) in _DRIVER_ATTRIBUTES.items()
    }


def _driver_class(params: Mapping[str, Value]) -> type[IDMVehicle]:
    """A fresh IDMVehicle subclass for one run, registered so highway-env can import it by path."""
    name = f"DriverIDM{next(_DRIVER_SERIAL)}"
    constants = {**_IDM_CONSTANTS, **_driver_constants(params), "__module__": __name__}
    driver = type(name, (IDMVehicle,), constants)
    _DRIVER_CLASSES[name] = driver
    return driver


def lane_polylines(network: RoadNetwork, step_m: float) -> tuple[np.ndarray, ...]:
    """Lane centres and marked lane edges of a highway-env road network, (n, 2) arrays in metres.

    Points are in highway-env's own frame (y down); callers mirror y.
    """
    lines = []
    for lane in network.lanes_list():
        straight = type(lane) is StraightLane
        count = 2 if straight else max(2, math.ceil(lane.length / step_m) + 1)
        along = np.linspace(0.0, lane.length, count)
        half_width = np.array([lane.width_at(s) for s in along]) / 2
        offsets = [np.zeros(count)]
        offsets += [
            sign * half_width
            for sign, line_type in zip((-1.0, 1.0), lane.line_types, strict=True)
            if line_type != LineType.NONE
        ]
        for lateral in offsets:
            lines.append(
                np.array([lane.position(s, d) for s, d in zip(along, lateral, strict=True)])
            )
    return tuple(lines)


class HighwayRun:
    """One continuous highway-env run: an endless iterator of Tracks chunks of ``chunk_frames``.

    ``faults`` counts highway-env failures (each restarted the episode with the next seed),
    ``last_fault`` holds the latest as text, ``episodes`` counts episodes begun.
    """

    def __init__(
        self,
        scenario: _HighwayScenario,
        params: dict[str, Value],
        seed: int,
        chunk_frames: int,
        settings: HighwaySettings,
    ) -> None:
        self.faults = 0
        self.last_fault: str | None = None
        self.episodes = 0
        self._scenario = scenario
        self._params = params
        self._seed = seed
        self._chunk_frames = chunk_frames
        self._settings = settings
        self._where = f"highway:{scenario.definition.name} seed {seed}"
        sim_hz = int(params["sim_hz"])
        substeps = sim_hz * settings.frame_dt_s
        if substeps < 1 or abs(substeps - round(substeps)) > 1e-9:
            raise ScenarioError(
                f"{self._where}: parameter sim_hz={sim_hz} must be a multiple of "
                f"{1 / settings.frame_dt_s:g} Hz (the frame rate)"
            )
        self._substeps = round(substeps)
        self._sim_dt = 1.0 / sim_hz
        self._episode_frames_max = round(float(params["episode_s"]) / settings.frame_dt_s)
        self._spawn_every = max(
            1, round(float(params.get("spawn_period_s", 1.0)) / settings.frame_dt_s)
        )
        self._driver = _driver_class(params)
        config = {key: params[key] for key in scenario.env_keys}
        config.update(
            observation=_CHEAP_OBSERVATION,
            simulation_frequency=sim_hz,
            other_vehicles_type=f"{__name__}.{self._driver.__name__}",
            duration=float(params["episode_s"]),
        )
        self._env = gym.make(scenario.env_id, config=config, disable_env_checker=True).unwrapped
        self._next_id = itertools.count()
        self._frame = 0
        self._episode_frame = 0
        self._episode_over = False
        self._closed = False
        self._ego = None
        self._map_lines: tuple[np.ndarray, ...] | None = None
        self._clear_rows()
        self._start_episode()
        self._map_lines = tuple(
            line * np.array([1.0, -1.0])
            for line in lane_polylines(self._env.road.network, settings.map_step_m)
        )

    @property
    def env(self) -> gym.Env:
        """The highway-env environment of the current episode (unwrapped)."""
        return self._env

    def __iter__(self) -> HighwayRun:
        """The run itself (it is its own iterator)."""
        return self

    def __next__(self) -> Tracks:
        """The next ``chunk_frames`` frames of the run as Tracks (map lines on the first only)."""
        if self._closed:
            raise StopIteration
        for _ in range(self._chunk_frames):
            self._record_frame()
            self._advance()
        return self._take_chunk()

    def close(self) -> None:
        """Release the environment; the iterator stops afterwards."""
        if not self._closed:
            self._closed = True
            self._env.close()

    def _start_episode(self) -> None:
        """Reset the env with the next derived seed (retrying on failure) and install the ego."""
        consecutive = 0
        while True:
            seed = derive_seed(self._seed, self.episodes)
            self.episodes += 1
            try:
                self._env.reset(seed=seed)
                # the intersection env rewrites some driver constants on reset: set ours again
                for attribute, value in _driver_constants(self._params).items():
                    setattr(self._driver, attribute, value)
                self._install_ego()
                break
            except Exception as error:  # a highway-env failure: count it, try the next seed
                consecutive += 1
                self._count_fault(error, "reset")
                if consecutive >= self._settings.max_consecutive_faults:
                    raise SimulatorError(
                        f"{self._where}: highway-env failed {consecutive} times in a row, "
                        f"last: {self.last_fault}"
                    ) from error
        self._episode_frame = 0
        self._episode_over = False

    def _install_ego(self) -> None:
        """Replace the env's controlled vehicle by an IDM/MOBIL autopilot in the same state."""
        env = self._env
        original = env.vehicle
        ego = self._driver.create_from(original)
        ego.target_speed = float(self._params["ego_speed"])
        vehicles = env.road.vehicles
        vehicles[vehicles.index(original)] = ego
        env.vehicle = ego
        self._ego = ego

    def _count_fault(self, error: Exception, during: str) -> None:
        self.faults += 1
        self.last_fault = f"{during}: {type(error).__name__}: {error}"
        _LOG.warning(
            "%s: highway-env failed (%s); restarting the episode with the next seed",
            self._where,
            self.last_fault,
        )

    def _advance(self) -> None:
        """Step one frame, or start the next episode when the current one has ended."""
        if self._episode_over:
            self._start_episode()
            return
        env, road = self._env, self._env.road
        try:
            for _ in range(self._substeps):
                road.act()
                road.step(self._sim_dt)
            self._episode_frame += 1
            if self._scenario.spawns_traffic and self._episode_frame % self._spawn_every == 0:
                env._clear_vehicles()
                env._spawn_vehicle(spawn_probability=float(self._params["spawn_probability"]))
            ego = self._ego
            self._episode_over = bool(
                ego.crashed
                or not ego.on_road
                or env._is_terminated()
                or self._episode_frame >= self._episode_frames_max
            )
        except Exception as error:  # a highway-env failure mid-episode: count it and restart
            self._count_fault(error, "step")
            self._start_episode()

    def _clear_rows(self) -> None:
        self._rows_id: list[int] = []
        self._rows_frame: list[int] = []
        self._rows_xy: list[list[float]] = []
        self._rows_heading: list[float] = []
        self._rows_speed: list[float] = []
        self._rows_length: list[float] = []
        self._rows_width: list[float] = []
        self._rows_ego: list[bool] = []

    def _track_id(self, vehicle: IDMVehicle) -> int:
        """The vehicle's track id, tagging it (and scaling its target speed) on first sight."""
        track_id = vehicle.__dict__.get(_TRACK_ID)
        if track_id is None:
            track_id = next(self._next_id)
            setattr(vehicle, _TRACK_ID, track_id)
            if vehicle is not self._ego and hasattr(vehicle, "target_speed"):
                vehicle.target_speed *= float(self._params["speed_scale"])
        return track_id

    def _record_frame(self) -> None:
        """Append the current state of every vehicle on the road as rows of the current frame."""
        vehicles = self._env.road.vehicles
        track_id = self._track_id
        ego = self._ego
        self._rows_id.extend([track_id(v) for v in vehicles])
        self._rows_frame.extend([self._frame] * len(vehicles))
        self._rows_xy.extend([v.position.tolist() for v in vehicles])
        self._rows_heading.extend([v.heading for v in vehicles])
        self._rows_speed.extend([v.speed for v in vehicles])
        self._rows_length.extend([v.LENGTH for v in vehicles])
        self._rows_width.extend([v.WIDTH for v in vehicles])
        self._rows_ego.extend([v is ego for v in vehicles])
        self._frame += 1

    def _take_chunk(self) -> Tracks:
        """The rows recorded since the last chunk as Tracks, in the right-handed output frame."""
        xy = np.array(self._rows_xy, dtype=np.float64).reshape(-1, 2)
        heading = np.array(self._rows_heading, dtype=np.float64)
        heading = np.mod(np.pi - heading, 2 * np.pi) - np.pi
        speed = np.array(self._rows_speed, dtype=np.float64)
        rows = {
            "track_id": np.array(self._rows_id, dtype=np.int64),
            "frame": np.array(self._rows_frame, dtype=np.int64),
            "x": xy[:, 0],
            "y": -xy[:, 1],
            "vx": speed * np.cos(heading),
            "vy": speed * np.sin(heading),
            "heading": heading,
            "length": np.array(self._rows_length, dtype=np.float64),
            "width": np.array(self._rows_width, dtype=np.float64),
            "agent_type": np.full(len(speed), _CAR, dtype=np.int8),
            "ego": np.array(self._rows_ego, dtype=bool),
        }
        self._clear_rows()
        map_lines, self._map_lines = self._map_lines or (), ()
        return Tracks.from_rows(
            rows,
            scenario=self._scenario.definition.name,
            source="highway",
            recording=f"seed={self._seed}",
            dt=self._settings.frame_dt_s,
            map_lines=map_lines,
        )


@dataclass(frozen=True)
class HighwaySource:
    """The ``highway`` source: simulated highway-env scenarios; it reads no options."""

    settings: HighwaySettings = HighwaySettings()
    name: str = "highway"
    simulated: bool = True

    def scenarios(self, options: Mapping[str, str]) -> dict[str, ScenarioDef]:
        """The scenarios of this source by name, with their parameters."""
        return {name: scenario.definition for name, scenario in _SCENARIOS.items()}

    def open(
        self,
        scenario: str,
        params: Mapping[str, Value],
        seed: int,
        options: Mapping[str, str],
        chunk_frames: int,
    ) -> HighwayRun:
        """An endless run of ``scenario`` as Tracks chunks of ``chunk_frames`` 0.1 s frames."""
        resolved = checked_request(self, scenario, params, seed, options, chunk_frames)
        return HighwayRun(_SCENARIOS[scenario], resolved, int(seed), chunk_frames, self.settings)


SOURCE = HighwaySource()
"""The highway-env source registered as ``highway`` in scenarios.spec.SOURCES."""
