"""The ``sumo`` source: scenario definitions, their variant spaces, and ``open``.

Scenarios: roundabout, merge (highway with an on-ramp), intersection (4-way; control =
priority | allway_stop | traffic_light) and grid. Each names its geometry, demand and driver
parameters as ``Param``s; seeds draw the unset ones from ``vary``. Source-wide settings live
in ``SumoConfig``; ``options`` keys ``sumo.<field>`` override them (e.g. ``sumo.warmup_s=10``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from scenarios.errors import ScenarioError
from scenarios.seeds import SUMO_DEMAND, SUMO_RUN, derive_seed
from scenarios.spec import Param, ScenarioDef, Value, checked_request
from scenarios.sumo import networks
from scenarios.sumo.demand import Bodies, Drivers, build_demand
from scenarios.sumo.networks import CONTROLS, Layout
from scenarios.sumo.stream import SumoStream
from scenarios.sumo.worker import RunRequest
from scenarios.tracks import AGENT_TYPES, FRAME_SECONDS

SUMO_SEED_BITS = 31
"""SUMO's and randomTrips' seeds are below 2**31."""
OPTION_PREFIX = "sumo."


@dataclass(frozen=True)
class SumoConfig:
    """Source-wide SUMO settings (seconds, counts); scenario tunables are Params instead."""

    step_length_s: float = FRAME_SECONDS
    warmup_s: float = 30.0
    time_to_teleport_s: float = 120.0
    max_depart_delay_s: float = 10.0
    lane_change_duration_s: float = 3.0
    demand_end_s: float = 1e9
    worker_timeout_s: float = 30.0
    """Seconds a worker may go without an answer (a chunk) before it counts as hung: it is
    killed, restarted and counted as a fault (``simloop --sim-timeout``)."""
    max_consecutive_faults: int = 3
    rebuild: bool = False
    """Build networks and demand again even where their cache entries are intact
    (``simloop --rebuild``)."""
    start_method: str = "forkserver"
    arc_points: int = 12
    random_flows: int = 40
    bodies: Bodies = field(default_factory=Bodies)

    def with_options(self, options: Mapping[str, str]) -> SumoConfig:
        """This config with ``sumo.<field>`` options applied; ScenarioError on bad ones."""
        changes: dict[str, object] = {}
        settable = [f.name for f in fields(self) if f.name != "bodies"]
        for key, text in options.items():
            if not key.startswith(OPTION_PREFIX):
                continue
            name = key[len(OPTION_PREFIX) :]
            if name not in settable:
                raise ScenarioError(
                    f"option {key}: unknown SUMO setting; valid: {', '.join(settable)}"
                )
            kind = type(getattr(self, name))
            try:
                changes[name] = kind(text) if kind is str else kind(float(text))
            except ValueError:
                raise ScenarioError(f"option {key}={text!r}: expected a {kind.__name__}") from None
        config = replace(self, **changes)
        if config.start_method not in ("spawn", "forkserver"):
            raise ScenarioError(f"option {OPTION_PREFIX}start_method: use spawn or forkserver")
        for name in ("step_length_s", "worker_timeout_s"):
            if not 0 < getattr(config, name) < math.inf:
                raise ScenarioError(f"option {OPTION_PREFIX}{name}: must be positive")
        return config


DRIVER_PARAMS = (
    Param("sigma", 0.5, "Krauss driver imperfection", 0.0, 1.0, vary=(0.2, 0.8)),
    Param("tau", 1.0, "desired time headway in s", 0.2, 3.0, vary=(0.7, 1.6)),
    Param("speed_factor", 1.0, "mean desired speed / limit", 0.5, 1.5, vary=(0.9, 1.15)),
    Param("speed_dev", 0.1, "spread of the speed factor", 0.0, 0.5, vary=(0.05, 0.2)),
    Param("min_gap", 2.5, "standstill gap in m", 0.5, 6.0, vary=(1.5, 3.0)),
    Param("accel", 2.6, "car acceleration in m/s^2", 0.5, 6.0, vary=(2.0, 3.2)),
    Param("decel", 4.5, "car comfortable deceleration in m/s^2", 1.0, 9.0, vary=(3.5, 5.0)),
    Param("lc_cooperative", 1.0, "lane-change cooperativeness", 0.0, 1.0, vary=(0.3, 1.0)),
    Param("lc_assertive", 1.0, "lane-change assertiveness", 0.1, 5.0, vary=(0.7, 2.0)),
    Param("lc_speed_gain", 1.0, "eagerness to change lanes for speed", 0.0, 5.0, vary=(0.5, 2.0)),
    Param("truck_share", 0.05, "fraction of trucks", 0.0, 1.0, vary=(0.0, 0.15)),
)
"""Vehicle-type parameters every scenario varies (SUMO's defaults as defaults)."""

SPEED = Param("speed", 13.9, "speed limit in m/s", 3.0, 40.0, vary=(11.1, 16.7))
GREEN = Param("green", 31, "traffic-light green time in s", 5, 120, vary=(20, 40))


@dataclass(frozen=True)
class Recipe:
    """A scenario: its definition and the layout its parameter values build."""

    definition: ScenarioDef
    layout: Callable[[Mapping[str, Value], SumoConfig], Layout]


def _roundabout(v: Mapping[str, Value], config: SumoConfig) -> Layout:
    return networks.roundabout(
        radius=float(v["radius"]),
        arms=int(v["arms"]),
        ring_lanes=int(v["ring_lanes"]),
        arm_lanes=int(v["arm_lanes"]),
        arm_length=float(v["arm_length"]),
        ring_speed=float(v["ring_speed"]),
        arm_speed=float(v["speed"]),
        flow_per_arm=float(v["flow"]),
        arc_points=config.arc_points,
    )


def _merge(v: Mapping[str, Value], config: SumoConfig) -> Layout:
    return networks.merge(
        lanes=int(v["lanes"]),
        road_length=float(v["road_length"]),
        merge_length=float(v["merge_length"]),
        ramp_length=float(v["ramp_length"]),
        ramp_angle_deg=float(v["ramp_angle"]),
        lane_width=float(v["lane_width"]),
        speed=float(v["speed"]),
        ramp_speed=float(v["ramp_speed"]),
        flow=float(v["flow"]),
        ramp_flow=float(v["ramp_flow"]),
    )


def _intersection(v: Mapping[str, Value], config: SumoConfig) -> Layout:
    return networks.intersection(
        control=str(v["control"]),
        lanes=int(v["lanes"]),
        arm_length=float(v["arm_length"]),
        speed=float(v["speed"]),
        green_s=int(v["green"]),
        flow_per_arm=float(v["flow"]),
        turn_share=float(v["turn_share"]),
    )


def _grid(v: Mapping[str, Value], config: SumoConfig) -> Layout:
    return networks.grid(
        size=int(v["size"]),
        block=float(v["block"]),
        lanes=int(v["lanes"]),
        speed=float(v["speed"]),
        control=str(v["control"]),
        green_s=int(v["green"]),
        flow=float(v["flow"]),
        random_flows=config.random_flows,
    )


RECIPES: dict[str, Recipe] = {
    recipe.definition.name: recipe
    for recipe in (
        Recipe(
            ScenarioDef(
                "roundabout",
                "single roundabout with two-way arms, flows from every arm to every other",
                (
                    Param("radius", 25.0, "ring radius in m", 8.0, 80.0, vary=(15.0, 40.0)),
                    Param("arms", 4, "number of arms", 3, 6, vary=(3, 5)),
                    Param("ring_lanes", 1, "lanes on the ring", 1, 3, vary=(1, 2)),
                    Param("arm_lanes", 1, "lanes per arm and direction", 1, 3),
                    Param("arm_length", 150.0, "arm length in m", 30.0, 1000.0),
                    Param(
                        "ring_speed", 8.3, "ring speed limit in m/s", 3.0, 20.0, vary=(7.0, 11.0)
                    ),
                    SPEED,
                    Param(
                        "flow", 450.0, "veh/h entering per arm", 10.0, 3000.0, vary=(300.0, 650.0)
                    ),
                    *DRIVER_PARAMS,
                ),
            ),
            _roundabout,
        ),
        Recipe(
            ScenarioDef(
                "merge",
                "eastbound highway with an on-ramp and acceleration lane",
                (
                    Param("lanes", 2, "main-road lanes", 1, 4, vary=(1, 3)),
                    Param("flow", 1200.0, "main-road veh/h", 10.0, 8000.0, vary=(800.0, 2000.0)),
                    Param("ramp_flow", 400.0, "on-ramp veh/h", 0.0, 2000.0, vary=(200.0, 700.0)),
                    Param(
                        "merge_length",
                        200.0,
                        "acceleration lane in m",
                        30.0,
                        800.0,
                        vary=(120.0, 300.0),
                    ),
                    Param(
                        "road_length", 600.0, "road before and after the merge in m", 100.0, 5000.0
                    ),
                    Param("ramp_length", 200.0, "on-ramp length in m", 50.0, 1000.0),
                    Param(
                        "ramp_angle", 8.0, "on-ramp angle to the main road in degrees", 2.0, 45.0
                    ),
                    Param("lane_width", 3.2, "lane width in m", 2.5, 4.5),
                    Param(
                        "speed", 27.8, "main-road speed limit in m/s", 5.0, 45.0, vary=(22.2, 33.3)
                    ),
                    Param("ramp_speed", 16.7, "on-ramp speed limit in m/s", 3.0, 35.0),
                    *DRIVER_PARAMS,
                ),
            ),
            _merge,
        ),
        Recipe(
            ScenarioDef(
                "intersection",
                "4-way junction; control = priority | allway_stop | traffic_light",
                (
                    Param(
                        "control", "priority", "junction control", choices=CONTROLS, vary=CONTROLS
                    ),
                    Param("lanes", 1, "lanes per arm and direction", 1, 3, vary=(1, 2)),
                    Param("arm_length", 200.0, "arm length in m", 30.0, 1000.0),
                    SPEED,
                    GREEN,
                    Param(
                        "flow", 350.0, "veh/h entering per arm", 10.0, 1500.0, vary=(200.0, 450.0)
                    ),
                    Param(
                        "turn_share", 0.4, "share of turning vehicles", 0.0, 1.0, vary=(0.2, 0.6)
                    ),
                    *DRIVER_PARAMS,
                ),
            ),
            _intersection,
        ),
        Recipe(
            ScenarioDef(
                "grid",
                "grid of junctions with random fringe-to-fringe flows (randomTrips.py)",
                (
                    Param("size", 4, "junctions per side", 2, 8, vary=(3, 5)),
                    Param("block", 120.0, "junction spacing in m", 40.0, 500.0, vary=(80.0, 160.0)),
                    Param("lanes", 1, "lanes per direction", 1, 3, vary=(1, 2)),
                    SPEED,
                    Param(
                        "control",
                        "traffic_light",
                        "junction control",
                        choices=CONTROLS,
                        vary=("traffic_light", "priority"),
                    ),
                    GREEN,
                    Param(
                        "flow",
                        2400.0,
                        "veh/h entering in all",
                        10.0,
                        20000.0,
                        vary=(1500.0, 3200.0),
                    ),
                    *DRIVER_PARAMS,
                ),
            ),
            _grid,
        ),
    )
}


@dataclass(frozen=True)
class RunPlan:
    """The built inputs of one stream: net, demand and SUMO settings; makes each run's request."""

    net_file: Path
    vtypes_file: Path
    routes_file: Path
    seed: int
    chunk_frames: int
    config: SumoConfig

    def request(self, run: int, first_frame: int, first_track_id: int) -> RunRequest:
        """The worker request of run number ``run`` (seeded from the stream seed and ``run``)."""
        config = self.config
        return RunRequest(
            net_file=str(self.net_file),
            additional_files=(str(self.vtypes_file),),
            route_files=(str(self.routes_file),),
            seed=derive_seed(self.seed, SUMO_RUN, run, bits=SUMO_SEED_BITS),
            step_length_s=config.step_length_s,
            warmup_steps=round(config.warmup_s / config.step_length_s),
            chunk_frames=self.chunk_frames,
            first_frame=first_frame,
            first_track_id=first_track_id,
            sumo_options=(
                "--time-to-teleport",
                repr(config.time_to_teleport_s),
                "--max-depart-delay",
                repr(config.max_depart_delay_s),
                "--lanechange.duration",
                repr(config.lane_change_duration_s),
            ),
            agent_codes=tuple((name, code) for code, name in enumerate(AGENT_TYPES)),
        )


class SumoSource:
    """The ``sumo`` source: simulated scenarios stepped through libsumo in worker processes."""

    name = "sumo"
    simulated = True

    def __init__(
        self, recipes: Mapping[str, Recipe] | None = None, config: SumoConfig | None = None
    ) -> None:
        self.recipes = dict(RECIPES if recipes is None else recipes)
        self.config = config or SumoConfig()

    def scenarios(self, options: Mapping[str, str]) -> dict[str, ScenarioDef]:
        """Definitions of this source's scenarios by name."""
        return {name: recipe.definition for name, recipe in self.recipes.items()}

    def plan(
        self,
        scenario: str,
        params: Mapping[str, Value],
        seed: int,
        options: Mapping[str, str],
        chunk_frames: int,
    ) -> RunPlan:
        """The built network and demand of a variant (cached); ScenarioError on bad input."""
        values = checked_request(self, scenario, params, seed, options, chunk_frames)
        recipe = self.recipes[scenario]
        config = self.config.with_options(options)
        networks.require_libsumo()
        layout = recipe.layout(values, config)
        net_file = networks.build_network(layout.network, config.rebuild)
        vtypes_file, routes_file = build_demand(
            net_file,
            layout,
            Drivers.from_values(values),
            config.bodies,
            derive_seed(seed, SUMO_DEMAND, bits=SUMO_SEED_BITS),
            config.demand_end_s,
            config.rebuild,
        )
        return RunPlan(net_file, vtypes_file, routes_file, seed, chunk_frames, config)

    def open(
        self,
        scenario: str,
        params: Mapping[str, Value],
        seed: int,
        options: Mapping[str, str],
        chunk_frames: int,
    ) -> SumoStream:
        """An endless stream of Tracks chunks (``chunk_frames`` frames of step_length_s each).

        ``params`` are the variant's values (``Spec.resolve``); a missing one takes its default.
        """
        plan = self.plan(scenario, params, seed, options, chunk_frames)
        config = plan.config
        return SumoStream(
            plan.request,
            chunk_frames,
            config.start_method,
            config.worker_timeout_s,
            config.max_consecutive_faults,
            {
                "scenario": scenario,
                "source": self.name,
                "recording": f"{scenario} seed {seed}",
                "dt": config.step_length_s,
            },
        )
