"""INTERACTION-like files generated in code (never real data), with the real files' quirks.

Quirks reproduced: frame 1 at 100 ms, no final newline, unquoted labels, pedestrian ids like
``P4`` labelled ``pedestrian/bicycle``, 8-column pedestrian files (v1.0), a float ``case_id``
(``1.0``) and empty psi_rad/length/width for pedestrians (v1.2), coordinates around 1000 m,
smooth motion (vehicles on circles, pedestrians on straight lines) and one vehicle track with
a frame gap. Values are rounded to millimetres as in the real files, so they read back exactly.

Used by tests/scenarios/test_interaction.py and bench/raw_interaction.py.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

VEHICLE_HEADER = (
    "track_id",
    "frame_id",
    "timestamp_ms",
    "agent_type",
    "x",
    "y",
    "vx",
    "vy",
    "psi_rad",
    "length",
    "width",
)
PEDESTRIAN_HEADER = VEHICLE_HEADER[:8]
CASE_HEADER = ("case_id", *VEHICLE_HEADER)


@dataclass(frozen=True)
class FixtureSpec:
    """What one recording (v1.0) or case (v1.2) holds."""

    n_vehicles: int = 5
    n_pedestrians: int = 2
    track_frames: int = 80
    stagger_frames: int = 5
    gap_track: int = 2
    gap_frames: int = 3
    truck_track: int = 3
    centre: tuple[float, float] = (1000.0, 1000.0)
    seed: int = 0


def recording_rows(spec: FixtureSpec) -> dict[str, np.ndarray]:
    """Rows of one recording as the files hold them, vehicles then pedestrians.

    Keys: the file columns (``track_id`` as text, ``agent_type`` labels, numbers otherwise;
    pedestrians' psi_rad/length/width are NaN), plus ``pedestrian`` (bool) and
    ``track_number`` (the vehicle id, or n of ``P<n>``).
    """
    rng = np.random.default_rng(spec.seed)
    n = spec.n_vehicles + spec.n_pedestrians
    pedestrian_track = np.arange(n) >= spec.n_vehicles
    number = np.where(pedestrian_track, np.arange(n) - spec.n_vehicles + 1, np.arange(n) + 1)
    first = 1 + (np.arange(n) % max(1, spec.n_vehicles)) * spec.stagger_frames
    track = np.repeat(np.arange(n), spec.track_frames)
    age = np.tile(np.arange(spec.track_frames), n)
    frame = first[track] + age
    keep = ~(
        (number[track] == spec.gap_track)
        & ~pedestrian_track[track]
        & (age >= spec.track_frames // 2)
        & (age < spec.track_frames // 2 + spec.gap_frames)
    )
    track, age, frame = track[keep], age[keep], frame[keep]
    t = age * 0.1

    radius = rng.uniform(20.0, 45.0, n)
    speed = np.where(pedestrian_track, rng.uniform(1.0, 1.6, n), rng.uniform(5.0, 9.0, n))
    phase = rng.uniform(-np.pi, np.pi, n)
    angle = phase[track] + speed[track] / radius[track] * t
    walk = phase[track] + np.pi / 2
    cx, cy = spec.centre
    on_circle = ~pedestrian_track[track]
    x = np.where(
        on_circle,
        cx + radius[track] * np.cos(angle),
        cx + radius[track] * np.cos(phase[track]) + speed[track] * t * np.cos(walk),
    )
    y = np.where(
        on_circle,
        cy + radius[track] * np.sin(angle),
        cy + radius[track] * np.sin(phase[track]) + speed[track] * t * np.sin(walk),
    )
    direction = np.where(on_circle, angle + np.pi / 2, walk)
    heading = np.angle(np.exp(1j * direction))
    length = np.where(pedestrian_track, np.nan, rng.uniform(4.0, 5.5, n))
    width = np.where(pedestrian_track, np.nan, rng.uniform(1.7, 2.1, n))
    label = np.where(pedestrian_track, "pedestrian/bicycle", "car").astype(object)
    label[(number == spec.truck_track) & ~pedestrian_track] = "truck"
    text_id = np.where(pedestrian_track, np.char.add("P", number.astype(str)), number.astype(str))

    def mm(values: np.ndarray) -> np.ndarray:
        return np.round(values, 3)

    return {
        "track_id": text_id[track],
        "frame_id": frame,
        "timestamp_ms": frame * 100,
        "agent_type": label[track],
        "x": mm(x),
        "y": mm(y),
        "vx": mm(speed[track] * np.cos(direction)),
        "vy": mm(speed[track] * np.sin(direction)),
        "psi_rad": np.where(pedestrian_track[track], np.nan, mm(heading)),
        "length": mm(length[track]),
        "width": mm(width[track]),
        "pedestrian": pedestrian_track[track],
        "track_number": number[track],
    }


def select(rows: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    """The rows where ``mask`` holds."""
    return {name: values[mask] for name, values in rows.items()}


def write_csv(path: Path, header: tuple[str, ...], rows: dict[str, np.ndarray]) -> Path:
    """Write ``rows`` as an unquoted CSV without a final newline; NaN cells stay empty."""
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = {}
    for name in header:
        values = rows[name]
        if values.dtype.kind == "f":
            columns[name] = pa.array(values, mask=np.isnan(values))
        elif values.dtype.kind in "iu":
            columns[name] = pa.array(values)
        else:
            columns[name] = pa.array(values.astype(str))
    with open(path, "wb") as fh:
        fh.write((",".join(header) + "\n").encode())
        pacsv.write_csv(
            pa.table(columns),
            fh,
            pacsv.WriteOptions(include_header=False, quoting_style="none"),
        )
    with open(path, "rb+") as fh:
        fh.seek(-1, 2)
        if fh.read(1) == b"\n":
            fh.truncate(fh.tell() - 1)
    return path


def write_v10(
    root: Path,
    scenario: str,
    n_recordings: int = 2,
    spec: FixtureSpec | None = None,
    pedestrians: bool = True,
) -> dict[str, dict[str, np.ndarray]]:
    """Write ``recorded_trackfiles/<scenario>/{vehicle,pedestrian}_tracks_NNN.csv``.

    Returns the rows written per recording number ("000", "001", ...).
    """
    spec = spec or FixtureSpec()
    folder = root / "recorded_trackfiles" / scenario
    folder.mkdir(parents=True, exist_ok=True)
    written = {}
    for index in range(n_recordings):
        number = f"{index:03d}"
        rows = recording_rows(replace(spec, seed=spec.seed + index))
        if not pedestrians:
            rows = select(rows, ~rows["pedestrian"])
        vehicles = select(rows, ~rows["pedestrian"])
        write_csv(folder / f"vehicle_tracks_{number}.csv", VEHICLE_HEADER, vehicles)
        if rows["pedestrian"].any():
            write_csv(
                folder / f"pedestrian_tracks_{number}.csv",
                PEDESTRIAN_HEADER,
                select(rows, rows["pedestrian"]),
            )
        written[number] = rows
    return written


def write_v12(
    root: Path,
    scenario: str,
    cases: dict[str, int] | None = None,
    spec: FixtureSpec | None = None,
) -> dict[str, dict[int, dict[str, np.ndarray]]]:
    """Write ``train/<scenario>_train.csv`` and ``val/<scenario>_val.csv`` of 40-frame cases.

    ``cases`` gives the number of cases per split; returns the rows written per split and case.
    """
    cases = cases or {"train": 3, "val": 2}
    spec = spec or FixtureSpec(track_frames=30, stagger_frames=2)
    written: dict[str, dict[int, dict[str, np.ndarray]]] = {}
    for split_index, (split, count) in enumerate(cases.items()):
        parts = {}
        for case in range(1, count + 1):
            seed = spec.seed + 100 * split_index + case
            parts[case] = recording_rows(replace(spec, seed=seed))
        merged = {
            name: np.concatenate([rows[name] for rows in parts.values()]) for name in parts[1]
        }
        merged["case_id"] = np.concatenate(
            [np.full(len(rows["x"]), f"{case}.0") for case, rows in parts.items()]
        )
        write_csv(root / split / f"{scenario}_{split}.csv", CASE_HEADER, merged)
        written[split] = parts
    return written


def map_ways(spec: FixtureSpec | None = None) -> list[np.ndarray]:
    """Lane boundaries of a roundabout fixture: two circles and a straight entry, metres."""
    cx, cy = (spec or FixtureSpec()).centre
    angles = np.linspace(0.0, 2 * np.pi, 25)
    inner = np.column_stack([cx + 15 * np.cos(angles), cy + 15 * np.sin(angles)])
    outer = np.column_stack([cx + 50 * np.cos(angles), cy + 50 * np.sin(angles)])
    entry = np.column_stack([np.linspace(cx + 50, cx + 120, 8), np.full(8, cy)])
    return [np.round(inner, 3), np.round(outer, 3), np.round(entry, 3)]


def _write_osm(path: Path, ways: list[np.ndarray], node_attributes) -> Path:
    """A Lanelet2-style XML file: nodes (attributes from ``node_attributes``), then ways."""
    osm = ET.Element("osm", {"version": "0.6", "generator": "simloop-fixture"})
    node_id = 1000
    way_refs = []
    for line in ways:
        refs = []
        for point in line:
            node = ET.SubElement(osm, "node", {"id": str(node_id), "visible": "true"})
            node_attributes(node, point)
            refs.append(str(node_id))
            node_id += 1
        way_refs.append(refs)
    for way_id, refs in enumerate(way_refs, start=10_000):
        way = ET.SubElement(osm, "way", {"id": str(way_id), "visible": "true"})
        for ref in refs:
            ET.SubElement(way, "nd", {"ref": ref})
        ET.SubElement(way, "tag", {"k": "type", "v": "line_thin"})
        ET.SubElement(way, "tag", {"k": "subtype", "v": "solid"})
    single = ET.SubElement(osm, "way", {"id": "20000"})
    ET.SubElement(single, "nd", {"ref": way_refs[0][0]})
    path.parent.mkdir(parents=True, exist_ok=True)
    ET.ElementTree(osm).write(path, encoding="utf-8", xml_declaration=True)
    return path


def write_map_xy(root: Path, scenario: str, ways: list[np.ndarray]) -> Path:
    """Write ``maps/<scenario>.osm_xy`` with x/y tags in metres (and dummy lat/lon 0)."""

    def attributes(node: ET.Element, point: np.ndarray) -> None:
        node.set("lat", "0")
        node.set("lon", "0")
        ET.SubElement(node, "tag", {"k": "x", "v": f"{point[0]:.3f}"})
        ET.SubElement(node, "tag", {"k": "y", "v": f"{point[1]:.3f}"})

    return _write_osm(root / "maps" / f"{scenario}.osm_xy", ways, attributes)


def write_map_latlon(root: Path, scenario: str, ways_deg: list[np.ndarray]) -> Path:
    """Write ``maps/<scenario>.osm`` whose ways are (lat, lon) degree arrays."""

    def attributes(node: ET.Element, point: np.ndarray) -> None:
        node.set("lat", f"{point[0]:.11f}")
        node.set("lon", f"{point[1]:.11f}")

    return _write_osm(root / "maps" / f"{scenario}.osm", ways_deg, attributes)


def rewrite_line(path: Path, line: int, text: str | None) -> None:
    """Replace line ``line`` (1-based) of a text file by ``text``, or delete it when None."""
    lines = path.read_text().split("\n")
    if text is None:
        del lines[line - 1]
    else:
        lines[line - 1] = text
    path.write_text("\n".join(lines))


def read_lines(path: Path) -> list[str]:
    """The lines of a text file, without line ends."""
    return path.read_text().split("\n")
