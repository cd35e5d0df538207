"""SUMO road networks built in code: plain .nod/.edg/.con XML, netconvert, and an on-disk cache.

Every layout (roundabout, merge, intersection, grid) is a pure function of its geometry values
returning a ``Layout``: the plain network plus the flows that drive it. ``build_network`` turns
the plain XML into a ``.net.xml`` with netconvert once per distinct input and caches it under
``cache_root() / "sumo-nets" / <hash of the XML inputs, netconvert options and SUMO version>``.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import importlib.util
import json
import math
import os
import shutil
import subprocess
import uuid
import xml.etree.ElementTree as ET
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from scenarios.cache import cache_root, uncached
from scenarios.errors import ScenarioError

NETS_FOLDER = "sumo-nets"
NET_FILE = "net.net.xml"
MANIFEST = "MANIFEST.json"
"""Each cache folder's record of its files' SHA-256 digests."""
CONTROLS = ("priority", "allway_stop", "traffic_light")
"""Junction control types a layout may ask netconvert for (SUMO node types)."""


def sumo_home() -> Path:
    """The SUMO installation folder of the eclipse-sumo wheel; ScenarioError if it is missing."""
    try:
        import sumo
    except ImportError:
        raise ScenarioError(
            "SUMO binaries not found: python package 'sumo' missing (install eclipse-sumo)"
        ) from None
    return Path(sumo.SUMO_HOME)


def sumo_binary(name: str) -> Path:
    """Path of the SUMO program ``name``; ScenarioError naming the package if absent."""
    path = sumo_home() / "bin" / name
    if not path.is_file():
        raise ScenarioError(f"SUMO binary {name} not found at {path} (install eclipse-sumo)")
    return path


def sumo_tool(relative: str) -> Path:
    """Path of a SUMO python tool under SUMO_HOME/tools; ScenarioError if absent."""
    path = sumo_home() / "tools" / relative
    if not path.is_file():
        raise ScenarioError(f"SUMO tool {relative} not found at {path} (install eclipse-sumo)")
    return path


def require_libsumo() -> None:
    """Return None if libsumo is importable; ScenarioError naming the package otherwise."""
    if importlib.util.find_spec("libsumo") is None:
        raise ScenarioError("python module libsumo cannot be imported (install libsumo)")


def sumo_version() -> str:
    """Version string of the installed eclipse-sumo wheel (part of every cache key)."""
    try:
        return importlib.metadata.version("eclipse-sumo")
    except importlib.metadata.PackageNotFoundError:
        raise ScenarioError("SUMO binaries not found: eclipse-sumo is not installed") from None


def run_tool(command: list[str], where: str) -> None:
    """Run a SUMO program or tool to completion; ScenarioError with its error on failure."""
    env = {**os.environ, "SUMO_HOME": str(sumo_home())}
    result = subprocess.run(command, capture_output=True, text=True, env=env, check=False)
    if result.returncode != 0:
        lines = [line for line in (result.stderr + result.stdout).splitlines() if line.strip()]
        errors = [line for line in lines if "Error" in line] or lines[-1:]
        reason = " ".join(line.strip() for line in errors[:2])
        raise ScenarioError(f"{where}: {Path(command[0]).name} failed: {reason}")


def cached_build(
    folder: str, inputs: Mapping[str, str], build: Callable[[Path], None], rebuild: bool = False
) -> Path:
    """The cache folder holding ``inputs`` (file name -> text) and what ``build`` made from them.

    The key hashes the inputs and the SUMO version. A missing folder is built in a temporary
    sibling and renamed into place, so readers never see a half-built one; its ``MANIFEST``
    records every file's SHA-256, and a folder whose files no longer match it (truncated,
    edited, missing, or written before manifests) is moved aside and built again, and so is an
    intact one with ``rebuild``.
    """
    digest = hashlib.sha256(sumo_version().encode())
    for name in sorted(inputs):
        digest.update(f"\0{name}\0{inputs[name]}".encode())
    key = digest.hexdigest()[:24]
    target = cache_root() / folder / key
    if target.is_dir() and _intact(target) and not rebuild:
        return target
    try:
        return _build_into(target, inputs, build, rebuild)
    except OSError as exc:  # an unwritable cache: build where this process may write
        return _build_into(uncached(exc) / folder / key, inputs, build, rebuild)


def _build_into(
    target: Path, inputs: Mapping[str, str], build: Callable[[Path], None], rebuild: bool
) -> Path:
    """``target`` built from ``inputs`` (see cached_build), replacing a damaged one."""
    if target.is_dir():
        if _intact(target) and not rebuild:
            return target
        broken = _sibling(target, "broken")
        with contextlib.suppress(FileNotFoundError):  # another process moved it first
            os.rename(target, broken)
        shutil.rmtree(broken, ignore_errors=True)
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = _sibling(target, "tmp")
    staging.mkdir()
    try:
        for name, text in inputs.items():
            (staging / name).write_text(text)
        build(staging)
        (staging / MANIFEST).write_text(json.dumps(_digests(staging), indent=1, sort_keys=True))
        try:
            os.rename(staging, target)
        except OSError:
            if not target.is_dir():
                raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return target


def _sibling(target: Path, kind: str) -> Path:
    """A hidden name beside ``target`` no other process picks."""
    return target.with_name(f".{target.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.{kind}")


def _digests(folder: Path) -> dict[str, str]:
    """SHA-256 of every file in ``folder`` but the manifest, by name."""
    return {
        path.name: hashlib.sha256(path.read_bytes()).hexdigest()
        for path in sorted(folder.iterdir())
        if path.is_file() and path.name != MANIFEST
    }


def _intact(folder: Path) -> bool:
    """Whether ``folder``'s files are the ones its manifest records."""
    try:
        recorded = json.loads((folder / MANIFEST).read_text())
        return recorded == _digests(folder)
    except (OSError, ValueError):
        return False


@dataclass(frozen=True)
class Node:
    """A SUMO node (junction) at x, y in metres with its control type."""

    id: str
    x: float
    y: float
    type: str = "priority"


@dataclass(frozen=True)
class Edge:
    """A one-way edge from node ``source`` to ``target``; speed limit in m/s, shape in metres."""

    id: str
    source: str
    target: str
    lanes: int
    speed: float
    priority: int = 1
    shape: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class Connection:
    """An explicit lane-to-lane link between two edges (lane 0 is the rightmost)."""

    source_edge: str
    target_edge: str
    source_lane: int
    target_lane: int


@dataclass(frozen=True)
class Flow:
    """Endless vehicle flow between two edges at ``vehicles_per_hour`` (Poisson arrivals)."""

    id: str
    source_edge: str
    target_edge: str
    vehicles_per_hour: float


@dataclass(frozen=True)
class RandomFlows:
    """Demand drawn by SUMO's randomTrips.py: ``flows`` fringe-to-fringe flows sharing the rate."""

    flows: int
    vehicles_per_hour: float


@dataclass(frozen=True)
class PlainNetwork:
    """A road network as netconvert's plain XML inputs plus the options netconvert runs with."""

    nodes: tuple[Node, ...]
    edges: tuple[Edge, ...]
    connections: tuple[Connection, ...] = ()
    roundabouts: tuple[tuple[tuple[str, ...], tuple[str, ...]], ...] = ()
    netconvert_options: tuple[str, ...] = ()

    def plain_files(self) -> dict[str, str]:
        """The .nod.xml, .edg.xml and .con.xml texts netconvert reads, by file name."""
        nodes = ET.Element("nodes")
        for node in self.nodes:
            ET.SubElement(
                nodes,
                "node",
                id=node.id,
                x=xml_number(node.x),
                y=xml_number(node.y),
                type=node.type,
            )
        edges = ET.Element("edges")
        for edge in self.edges:
            attributes = {
                "id": edge.id,
                "from": edge.source,
                "to": edge.target,
                "numLanes": str(edge.lanes),
                "speed": xml_number(edge.speed),
                "priority": str(edge.priority),
            }
            if edge.shape:
                attributes["shape"] = " ".join(
                    f"{xml_number(x)},{xml_number(y)}" for x, y in edge.shape
                )
            ET.SubElement(edges, "edge", attributes)
        for ring_nodes, ring_edges in self.roundabouts:
            ET.SubElement(
                edges, "roundabout", nodes=" ".join(ring_nodes), edges=" ".join(ring_edges)
            )
        connections = ET.Element("connections")
        for link in self.connections:
            ET.SubElement(
                connections,
                "connection",
                {
                    "from": link.source_edge,
                    "to": link.target_edge,
                    "fromLane": str(link.source_lane),
                    "toLane": str(link.target_lane),
                },
            )
        return {
            "plain.nod.xml": ET.tostring(nodes, encoding="unicode"),
            "plain.edg.xml": ET.tostring(edges, encoding="unicode"),
            "plain.con.xml": ET.tostring(connections, encoding="unicode"),
            "netconvert.options": "\n".join(self.netconvert_options),
        }


@dataclass(frozen=True)
class Layout:
    """A scenario's road network and the demand on it (explicit flows and/or random flows)."""

    network: PlainNetwork
    flows: tuple[Flow, ...] = ()
    random_flows: RandomFlows | None = None


def xml_number(value: float) -> str:
    """``value`` as an XML attribute: fixed to millimetres, trailing zeros dropped."""
    return f"{value + 0.0:.3f}".rstrip("0").rstrip(".")


def build_network(network: PlainNetwork, rebuild: bool = False) -> Path:
    """Path of the cached .net.xml for ``network``, running netconvert only on a cache miss (or
    with ``rebuild``)."""

    def convert(folder: Path) -> None:
        run_tool(
            [
                str(sumo_binary("netconvert")),
                "--node-files",
                str(folder / "plain.nod.xml"),
                "--edge-files",
                str(folder / "plain.edg.xml"),
                "--connection-files",
                str(folder / "plain.con.xml"),
                "--output-file",
                str(folder / NET_FILE),
                "--offset.disable-normalization",
                "true",
                "--no-turnarounds",
                "true",
                "--no-warnings",
                "true",
                *network.netconvert_options,
            ],
            where=f"building SUMO network in {folder}",
        )

    sumo_binary("netconvert")
    return cached_build(NETS_FOLDER, network.plain_files(), convert, rebuild) / NET_FILE


def _arc(radius: float, start: float, stop: float, points: int) -> tuple[tuple[float, float], ...]:
    angles = [start + (stop - start) * i / points for i in range(points + 1)]
    return tuple((radius * math.cos(a), radius * math.sin(a)) for a in angles)


def _polar(radius: float, angle: float) -> tuple[float, float]:
    return radius * math.cos(angle), radius * math.sin(angle)


def roundabout(
    radius: float,
    arms: int,
    ring_lanes: int,
    arm_lanes: int,
    arm_length: float,
    ring_speed: float,
    arm_speed: float,
    flow_per_arm: float,
    arc_points: int,
) -> Layout:
    """A roundabout of ``radius`` m at the origin with ``arms`` two-way arms; flows in veh/h."""
    step = 2 * math.pi / arms
    nodes: list[Node] = []
    edges: list[Edge] = []
    for k in range(arms):
        nodes.append(Node(f"ring{k}", *_polar(radius, k * step)))
        nodes.append(Node(f"end{k}", *_polar(radius + arm_length, k * step)))
        edges.append(
            Edge(
                f"ring{k}",
                f"ring{k}",
                f"ring{(k + 1) % arms}",
                ring_lanes,
                ring_speed,
                priority=2,
                shape=_arc(radius, k * step, (k + 1) * step, arc_points),
            )
        )
        edges.append(Edge(f"in{k}", f"end{k}", f"ring{k}", arm_lanes, arm_speed))
        edges.append(Edge(f"out{k}", f"ring{k}", f"end{k}", arm_lanes, arm_speed))
    ring = tuple(f"ring{k}" for k in range(arms))
    flows = tuple(
        Flow(f"arm{k}_to_{j}", f"in{k}", f"out{j}", flow_per_arm / (arms - 1))
        for k in range(arms)
        for j in range(arms)
        if j != k
    )
    return Layout(PlainNetwork(tuple(nodes), tuple(edges), roundabouts=((ring, ring),)), flows)


def merge(
    lanes: int,
    road_length: float,
    merge_length: float,
    ramp_length: float,
    ramp_angle_deg: float,
    lane_width: float,
    speed: float,
    ramp_speed: float,
    flow: float,
    ramp_flow: float,
) -> Layout:
    """An eastbound highway with an on-ramp joining an acceleration lane; flows in veh/h.

    The ramp joins at x = 0 as the rightmost lane of an acceleration section that ends at
    x = ``merge_length``, so ramp vehicles must change lanes before it ends.
    """
    angle = math.radians(ramp_angle_deg)
    ramp_end_y = -lanes * lane_width
    ramp_start = (-ramp_length * math.cos(angle), ramp_end_y - ramp_length * math.sin(angle))
    bend = (-0.4 * ramp_length * math.cos(angle), ramp_end_y - 0.1 * ramp_length * math.sin(angle))
    nodes = (
        Node("upstream", -road_length, 0.0),
        Node("merge_start", 0.0, 0.0),
        Node("merge_end", merge_length, 0.0),
        Node("downstream", merge_length + road_length, 0.0),
        Node("ramp_start", *ramp_start),
    )
    edges = (
        Edge("main_in", "upstream", "merge_start", lanes, speed, priority=3),
        Edge(
            "ramp",
            "ramp_start",
            "merge_start",
            1,
            ramp_speed,
            priority=1,
            shape=(ramp_start, bend, (0.0, ramp_end_y)),
        ),
        Edge("acceleration", "merge_start", "merge_end", lanes + 1, speed, priority=3),
        Edge("main_out", "merge_end", "downstream", lanes, speed, priority=3),
    )
    connections = (
        Connection("ramp", "acceleration", 0, 0),
        *(Connection("main_in", "acceleration", i, i + 1) for i in range(lanes)),
        *(Connection("acceleration", "main_out", i + 1, i) for i in range(lanes)),
    )
    flows = [Flow("main", "main_in", "main_out", flow)]
    if ramp_flow > 0:
        flows.append(Flow("ramp", "ramp", "main_out", ramp_flow))
    return Layout(
        PlainNetwork(
            nodes,
            edges,
            connections,
            netconvert_options=("--default.lanewidth", xml_number(lane_width)),
        ),
        tuple(flows),
    )


def intersection(
    control: str,
    lanes: int,
    arm_length: float,
    speed: float,
    green_s: int,
    flow_per_arm: float,
    turn_share: float,
) -> Layout:
    """A 4-way junction at the origin (east-west road has priority); flows per arm in veh/h.

    ``turn_share`` of each arm's flow turns (half left, half right), the rest goes straight.
    """
    nodes = [Node("centre", 0.0, 0.0, control)]
    edges: list[Edge] = []
    for k in range(4):
        nodes.append(Node(f"end{k}", *_polar(arm_length, k * math.pi / 2)))
        priority = 2 if k % 2 == 0 else 1
        edges.append(Edge(f"in{k}", f"end{k}", "centre", lanes, speed, priority))
        edges.append(Edge(f"out{k}", "centre", f"end{k}", lanes, speed, priority))
    shares = {2: 1.0 - turn_share, 1: turn_share / 2, 3: turn_share / 2}
    flows = tuple(
        Flow(f"arm{k}_to_{(k + turn) % 4}", f"in{k}", f"out{(k + turn) % 4}", flow_per_arm * share)
        for k in range(4)
        for turn, share in shares.items()
        if share > 0
    )
    return Layout(
        PlainNetwork(tuple(nodes), tuple(edges), netconvert_options=_tls_options(green_s)), flows
    )


def grid(
    size: int,
    block: float,
    lanes: int,
    speed: float,
    control: str,
    green_s: int,
    flow: float,
    random_flows: int,
) -> Layout:
    """A ``size`` x ``size`` grid of junctions ``block`` m apart with stub arms at the border.

    Demand: ``random_flows`` fringe-to-fringe flows drawn by randomTrips.py, ``flow`` veh/h in all.
    """
    nodes: list[Node] = []
    edges: list[Edge] = []

    def two_way(a: str, b: str, priority: int) -> None:
        edges.append(Edge(f"{a}_{b}", a, b, lanes, speed, priority))
        edges.append(Edge(f"{b}_{a}", b, a, lanes, speed, priority))

    for i in range(size):
        for j in range(size):
            nodes.append(Node(f"j{i}_{j}", i * block, j * block, control))
            if i > 0:
                two_way(f"j{i - 1}_{j}", f"j{i}_{j}", 2)
            if j > 0:
                two_way(f"j{i}_{j - 1}", f"j{i}_{j}", 1)
    far = size * block
    for k in range(size):
        stubs = (
            (f"w{k}", -block, k * block, f"j0_{k}", 2),
            (f"e{k}", far, k * block, f"j{size - 1}_{k}", 2),
            (f"s{k}", k * block, -block, f"j{k}_0", 1),
            (f"n{k}", k * block, far, f"j{k}_{size - 1}", 1),
        )
        for stub, x, y, junction, priority in stubs:
            nodes.append(Node(stub, x, y))
            two_way(stub, junction, priority)
    return Layout(
        PlainNetwork(tuple(nodes), tuple(edges), netconvert_options=_tls_options(green_s)),
        random_flows=RandomFlows(random_flows, flow),
    )


def _tls_options(green_s: int) -> tuple[str, ...]:
    return ("--tls.default-type", "static", "--tls.green.time", str(green_s))
