"""SUMO demand: vehicle types with a variant's driver parameters, and endless flows.

Explicit flows are written as .rou.xml; random fringe-to-fringe flows come from SUMO's
tools/randomTrips.py, run with this interpreter. Both are cached under
``cache_root() / "sumo-demand" / <hash of the inputs and SUMO version>``.
"""

from __future__ import annotations

import sys
import xml.etree.ElementTree as ET
from dataclasses import dataclass, fields
from pathlib import Path

from scenarios.sumo.networks import Layout, cached_build, run_tool, sumo_tool, xml_number

DEMAND_FOLDER = "sumo-demand"
VTYPES_FILE = "vtypes.add.xml"
ROUTES_FILE = "flows.rou.xml"
VEHICLE_MIX = "mix"
"""Id of the vTypeDistribution every flow draws its vehicles from."""


@dataclass(frozen=True)
class Drivers:
    """Krauss car-following and LC2013 lane-change parameters of a variant (s, m, m/s^2).

    Field names are the scenario parameter names that set them (defaults live in those Params).
    """

    sigma: float
    tau: float
    speed_factor: float
    speed_dev: float
    min_gap: float
    accel: float
    decel: float
    lc_cooperative: float
    lc_assertive: float
    lc_speed_gain: float
    truck_share: float

    @classmethod
    def from_values(cls, values: dict) -> Drivers:
        """Drivers from resolved scenario parameter values (keys as the field names)."""
        return cls(**{f.name: float(values[f.name]) for f in fields(cls)})


@dataclass(frozen=True)
class Bodies:
    """Sizes in metres of the two vehicle classes, and the truck's own limits (m/s^2, m/s)."""

    car_length: float = 4.5
    car_width: float = 1.8
    truck_length: float = 12.0
    truck_width: float = 2.5
    truck_accel: float = 1.3
    truck_decel: float = 4.0
    truck_max_speed: float = 25.0


def vehicle_types_xml(drivers: Drivers, bodies: Bodies) -> str:
    """Additional-file text defining the ``mix`` distribution of vTypes ``car`` and ``truck``."""
    root = ET.Element("additional")
    mix = ET.SubElement(root, "vTypeDistribution", id=VEHICLE_MIX)
    shared = {
        "sigma": xml_number(drivers.sigma),
        "tau": xml_number(drivers.tau),
        "minGap": xml_number(drivers.min_gap),
        "speedFactor": (
            f"normc({xml_number(drivers.speed_factor)},{xml_number(drivers.speed_dev)},0.2,2)"
        ),
        "lcCooperative": xml_number(drivers.lc_cooperative),
        "lcAssertive": xml_number(drivers.lc_assertive),
        "lcSpeedGain": xml_number(drivers.lc_speed_gain),
    }
    ET.SubElement(
        mix,
        "vType",
        id="car",
        vClass="passenger",
        length=xml_number(bodies.car_length),
        width=xml_number(bodies.car_width),
        accel=xml_number(drivers.accel),
        decel=xml_number(drivers.decel),
        probability=xml_number(1.0 - drivers.truck_share),
        **shared,
    )
    ET.SubElement(
        mix,
        "vType",
        id="truck",
        vClass="truck",
        length=xml_number(bodies.truck_length),
        width=xml_number(bodies.truck_width),
        accel=xml_number(bodies.truck_accel),
        decel=xml_number(bodies.truck_decel),
        maxSpeed=xml_number(bodies.truck_max_speed),
        probability=xml_number(drivers.truck_share),
        **shared,
    )
    return ET.tostring(root, encoding="unicode")


def flows_xml(layout: Layout, end_s: float) -> str:
    """Route-file text of the layout's explicit flows (Poisson arrivals until ``end_s`` seconds)."""
    root = ET.Element("routes")
    for flow in layout.flows:
        ET.SubElement(
            root,
            "flow",
            {
                "id": flow.id,
                "type": VEHICLE_MIX,
                "begin": "0",
                "end": xml_number(end_s),
                "period": f"exp({flow.vehicles_per_hour / 3600.0:.9g})",
                "from": flow.source_edge,
                "to": flow.target_edge,
                "departLane": "best",
                "departSpeed": "max",
            },
        )
    return ET.tostring(root, encoding="unicode")


def build_demand(
    net_file: Path,
    layout: Layout,
    drivers: Drivers,
    bodies: Bodies,
    seed: int,
    end_s: float,
    rebuild: bool = False,
) -> tuple[Path, Path]:
    """Paths (vehicle-type additional file, route file) of the cached demand of a layout (drawn
    again with ``rebuild``)."""
    inputs = {VTYPES_FILE: vehicle_types_xml(drivers, bodies), "net.source": str(net_file)}
    random_flows = layout.random_flows
    if random_flows is None:
        inputs[ROUTES_FILE] = flows_xml(layout, end_s)
        randomtrips_args: list[str] = []
    else:
        randomtrips_args = [
            "--flows",
            str(random_flows.flows),
            "--poisson",
            "--insertion-rate",
            xml_number(random_flows.vehicles_per_hour),
            "--begin",
            "0",
            "--end",
            xml_number(end_s),
            "--fringe-factor",
            "max",
            "--validate",
            "--seed",
            str(seed),
            "--trip-attributes",
            f'type="{VEHICLE_MIX}" departLane="best" departSpeed="max"',
        ]
        inputs["randomtrips.args"] = "\n".join(randomtrips_args)

    def draw_random_flows(folder: Path) -> None:
        run_tool(
            [
                sys.executable,
                str(sumo_tool("randomTrips.py")),
                "--net-file",
                str(net_file),
                "--additional-files",
                str(folder / VTYPES_FILE),
                "--output-trip-file",
                str(folder / ROUTES_FILE),
                "--route-file",
                str(folder / "validated.rou.xml"),
                *randomtrips_args,
            ],
            where=f"drawing random flows on {net_file}",
        )

    folder = cached_build(
        DEMAND_FOLDER, inputs, draw_random_flows if randomtrips_args else lambda _: None, rebuild
    )
    return folder / VTYPES_FILE, folder / ROUTES_FILE
