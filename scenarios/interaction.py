"""INTERACTION data set source: recorded tracks (v1.0 and v1.2 layouts) and Lanelet2 maps.

Layouts under the root (``--interaction-root DIR`` or ``$INTERACTION_ROOT``):

- v1.0: ``recorded_trackfiles/<S>/vehicle_tracks_NNN.csv`` with optional
  ``pedestrian_tracks_NNN.csv``; one Tracks per recording NNN (both files merged), named by
  its files, e.g. ``vehicle_tracks_000.csv+pedestrian_tracks_000.csv``.
- v1.2: ``train/<S>_train.csv`` and ``val/<S>_val.csv`` with a leading ``case_id`` column;
  one Tracks per case, named ``train/case_12``; track ids are per case. Test files (10
  observed frames only) are not read. A scenario found in both layouts is read as v1.0.

Maps: ``maps/<S>.osm_xy`` (node coordinates in metres) is preferred over ``maps/<S>.osm``
(lat/lon, projected with UTM zone 31 relative to the origin lat 0, lon 0, as the official
tools do); every way with two or more nodes becomes one polyline of ``Tracks.map_lines``.

Agents: rows of ``pedestrian_tracks`` files and v1.2 rows whose track id is ``P<n>`` are
pedestrian rows: their id becomes ``pedestrian_id_offset + n`` (vehicle ids must stay below
it), a missing heading is the direction of the velocity and a missing size the configured
default. Labels map to ``AGENT_TYPES`` codes: the names themselves, ``pedestrian/bicycle`` ->
pedestrian (the data set does not tell them apart), ``bus`` -> truck, any other label -> car
in vehicle rows and pedestrian in pedestrian rows. The ``agents`` parameter keeps ``car``
(motor vehicles: car and truck codes), ``pedestrian`` (pedestrian and bicycle codes) or
``all`` rows; recordings left without rows are skipped.

Parsing uses pyarrow's multi-threaded CSV reader; only when it rejects a file does a careful
line-by-line scan run, to name the offending file, line and column.
"""

from __future__ import annotations

import csv
import math
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv

from scenarios.errors import ScenarioError, shown
from scenarios.spec import Param, RecordingRun, ScenarioDef, Value, checked_request
from scenarios.tracks import AGENT_TYPES, FLOAT_COLUMNS, FRAME_SECONDS, INT_COLUMNS, Tracks

WGS84_A = 6378137.0
"""WGS84 semi-major axis, metres."""
WGS84_F = 1 / 298.257223563
"""WGS84 flattening."""
UTM_SCALE = 0.9996
"""UTM scale factor on the central meridian."""
UTM_FALSE_EASTING = 500_000.0
"""UTM easting of the central meridian, metres."""

PAPER_ALIASES = (
    ("d1", "DR_USA_Intersection_MA"),
    ("d2", "DR_USA_Roundabout_FT"),
    ("d3", "DR_CHN_Merging_ZS"),
    ("d4", "DR_USA_Roundabout_EP"),
    ("d5", "DR_USA_Roundabout_SR"),
)
"""The paper's scenario names d1..d5 and the INTERACTION scenarios they stand for."""


@dataclass(frozen=True)
class InteractionConfig:
    """How INTERACTION files map onto Tracks: frame time, pedestrian ids and sizes, map origin."""

    dt: float = FRAME_SECONDS
    pedestrian_id_offset: int = 1_000_000
    pedestrian_length: float = 0.5
    pedestrian_width: float = 0.5
    utm_zone: int = 31
    origin_lat: float = 0.0
    origin_lon: float = 0.0
    root_option: str = "interaction_root"
    root_env: str = "INTERACTION_ROOT"


AGENTS = Param(
    name="agents",
    default="car",
    help="rows to keep: car (motor vehicles), pedestrian (pedestrians and bicycles), or all",
    choices=("car", "pedestrian", "all"),
)
AGENT_CODES = {
    "car": (AGENT_TYPES.index("car"), AGENT_TYPES.index("truck")),
    "pedestrian": (AGENT_TYPES.index("pedestrian"), AGENT_TYPES.index("bicycle")),
    "all": tuple(range(len(AGENT_TYPES))),
}
"""Agent type codes each choice of the ``agents`` parameter keeps."""
LABEL_CODES = {name: code for code, name in enumerate(AGENT_TYPES)} | {
    "pedestrian/bicycle": AGENT_TYPES.index("pedestrian"),
    "bus": AGENT_TYPES.index("truck"),
}
"""Agent type labels of the files with a fixed code; others get their row kind's default."""

ID_COLUMN, LABEL_COLUMN, CASE_COLUMN = "track_id", "agent_type", "case_id"
MOTION_COLUMNS = ("frame_id", "timestamp_ms", "x", "y", "vx", "vy")
SHAPE_COLUMNS = ("psi_rad", "length", "width")
INTEGER_COLUMNS = ("frame_id", CASE_COLUMN)
MAX_COORDINATE = 1e6
"""Largest |x| or |y| (m) a track row may have: the data set's maps span a few hundred metres
in a local frame, so a larger value is a corrupt cell, not a position."""
TRACK_FILE = re.compile(r"(vehicle|pedestrian)_tracks_(\d+)\.csv")
NUMBER = re.compile(r"\s*[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?\s*")
VEHICLE_ID = re.compile(r"\d+")
PEDESTRIAN_ID = re.compile(r"P?\d+")


def utm_xy(lat_deg: np.ndarray, lon_deg: np.ndarray, zone: int) -> tuple[np.ndarray, np.ndarray]:
    """UTM easting and northing (metres, no southern false northing) of WGS84 lat/lon in degrees.

    Transverse Mercator by Krueger's series to fourth order in the third flattening n
    (sub-millimetre within a zone).
    """
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64))
    lon = np.radians(np.asarray(lon_deg, dtype=np.float64) - (6.0 * zone - 183.0))
    n = WGS84_F / (2.0 - WGS84_F)
    e = 2.0 * math.sqrt(n) / (1.0 + n)
    rectifying_radius = WGS84_A / (1.0 + n) * (1.0 + n**2 / 4.0 + n**4 / 64.0)
    alpha = (
        n / 2.0 - 2.0 * n**2 / 3.0 + 5.0 * n**3 / 16.0 + 41.0 * n**4 / 180.0,
        13.0 * n**2 / 48.0 - 3.0 * n**3 / 5.0 + 557.0 * n**4 / 1440.0,
        61.0 * n**3 / 240.0 - 103.0 * n**4 / 140.0,
        49561.0 * n**4 / 161280.0,
    )
    sin_lat = np.sin(lat)
    t = np.sinh(np.arctanh(sin_lat) - e * np.arctanh(e * sin_lat))
    xi = np.arctan2(t, np.cos(lon))
    eta = np.arctanh(np.sin(lon) / np.sqrt(1.0 + t**2))
    east, north = eta.copy(), xi.copy()
    for j, a_j in enumerate(alpha, start=1):
        east += a_j * np.cos(2 * j * xi) * np.sinh(2 * j * eta)
        north += a_j * np.sin(2 * j * xi) * np.cosh(2 * j * eta)
    scale = UTM_SCALE * rectifying_radius
    return UTM_FALSE_EASTING + scale * east, scale * north


def map_xy(
    lat_deg: np.ndarray, lon_deg: np.ndarray, config: InteractionConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Map coordinates (metres) of lat/lon: UTM of the point minus UTM of the map origin."""
    east, north = utm_xy(lat_deg, lon_deg, config.utm_zone)
    east0, north0 = utm_xy(config.origin_lat, config.origin_lon, config.utm_zone)
    return east - east0, north - north0


def _element_number(element: ET.Element, key: str, path: Path, what: str) -> float:
    """A coordinate of a map node: attribute ``key`` or child ``<tag k=key v=...>``."""
    text = element.get(key)
    if text is None:
        text = next((t.get("v") for t in element.iter("tag") if t.get("k") == key), None)
    if text is None:
        raise ScenarioError(f"{path}: {what} has no {key!r}")
    try:
        value = float(text)
    except ValueError:
        raise ScenarioError(f"{path}: {what} {key}={text!r} is not a number") from None
    if not math.isfinite(value):
        raise ScenarioError(f"{path}: {what} {key}={text!r} is not finite")
    return value


def read_map(path: Path, config: InteractionConfig) -> tuple[np.ndarray, ...]:
    """Polylines ((n, 2) arrays, metres) of the ways of a Lanelet2 ``.osm`` or ``.osm_xy`` map."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as error:
        raise ScenarioError(f"{path}:{error.position[0]}: malformed map XML ({error})") from None
    keys = ("x", "y") if path.suffix == ".osm_xy" else ("lat", "lon")
    index: dict[str, int] = {}
    coords = []
    for node in root.iter("node"):
        node_id = node.get("id")
        what = f"node {node_id}"
        coords.append([_element_number(node, key, path, what) for key in keys])
        index[node_id] = len(index)
    points = np.asarray(coords, dtype=np.float64).reshape(-1, 2)
    if keys == ("lat", "lon"):
        points = np.column_stack(map_xy(points[:, 0], points[:, 1], config))
    lines = []
    for way in root.iter("way"):
        refs = [nd.get("ref") for nd in way.iter("nd")]
        missing = next((ref for ref in refs if ref not in index), None)
        if missing is not None:
            raise ScenarioError(f"{path}: way {way.get('id')} refers to missing node {missing}")
        if len(refs) >= 2:
            lines.append(points[[index[ref] for ref in refs]])
    return tuple(lines)


def _read_header(path: Path) -> list[str]:
    """Column names of a CSV file's first line; ScenarioError for an empty file."""
    with open(path, "rb") as fh:
        first = fh.readline()
    text = first.decode("utf-8-sig", errors="replace").strip()
    if not text:
        raise ScenarioError(f"{path}: empty file (no header line)")
    header = [name.strip() for name in next(csv.reader([text]))]
    repeated = next((name for name in header if header.count(name) > 1), None)
    if repeated is not None:
        raise ScenarioError(f"{path}:1: column {repeated!r} appears twice in the header")
    return header


def _line(row: int) -> int:
    """File line of data row ``row`` (the header is line 1, every later line is one row)."""
    return row + 2


def _cell_problem(text: str, column: str, blank_ok: bool) -> str | None:
    """Why a numeric cell is bad, or None when it is fine."""
    if not text.strip():
        return None if blank_ok else f"column {column!r} is empty"
    if NUMBER.fullmatch(text):
        return None
    try:
        finite = math.isfinite(float(text))
    except ValueError:
        finite = True
    what = "is not a number" if finite else "is not finite"
    return f"column {column!r} value {text!r} {what}"


def _scan_for_bad_cell(path: Path, header: list[str], columns: list[str], kind: str) -> None:
    """Raise ScenarioError at the first malformed line or cell; the slow path behind pyarrow."""
    position = {name: header.index(name) for name in columns}
    numeric = [(n, i) for n, i in position.items() if n not in (ID_COLUMN, LABEL_COLUMN)]
    with open(path, newline="", encoding="utf-8-sig", errors="replace") as fh:
        reader = csv.reader(fh)
        next(reader)
        for fields in reader:
            where = f"{path}:{reader.line_num}"
            if len(fields) != len(header):
                raise ScenarioError(f"{where}: expected {len(header)} fields, got {len(fields)}")
            track = fields[position[ID_COLUMN]].strip()
            pedestrian = kind == "pedestrian" or (kind == "case" and track.startswith("P"))
            pattern = PEDESTRIAN_ID if pedestrian else VEHICLE_ID
            if not pattern.fullmatch(track):
                want = "P<digits> or <digits>" if pedestrian else "<digits>"
                raise ScenarioError(f"{where}: track_id {track!r} is not an id ({want})")
            if not fields[position[LABEL_COLUMN]].strip():
                raise ScenarioError(f"{where}: column {LABEL_COLUMN!r} is empty")
            for name, index in numeric:
                try:
                    value = float(fields[index])
                except ValueError:
                    value = math.nan
                if math.isfinite(value) and "_" not in fields[index]:
                    continue
                problem = _cell_problem(fields[index], name, pedestrian and name in SHAPE_COLUMNS)
                if problem:
                    raise ScenarioError(f"{where}: {problem}")


def _first_repeat(*keys: np.ndarray) -> tuple[int, int] | None:
    """(later, earlier) positions of the first key tuple that occurred before, or None."""
    position = np.arange(len(keys[0]))
    order = np.lexsort((position, *reversed(keys)))
    same = np.ones(len(order) - 1, dtype=bool)
    for key in keys:
        ordered = key[order]
        same &= ordered[1:] == ordered[:-1]
    if not same.any():
        return None
    later = order[1:][same]
    first = int(np.argmin(later))
    return int(later[first]), int(order[:-1][same][first])


@dataclass
class _Rows:
    """Parsed rows of one or more track files, columns named as in Tracks, in file order."""

    track_id: np.ndarray
    frame: np.ndarray
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    heading: np.ndarray
    length: np.ndarray
    width: np.ndarray
    agent_type: np.ndarray
    case: np.ndarray

    COLUMNS = (*INT_COLUMNS, *FLOAT_COLUMNS)

    def take(self, index: np.ndarray | slice) -> _Rows:
        """The rows at ``index``."""
        names = (*self.COLUMNS, "agent_type", "case")
        return _Rows(**{name: getattr(self, name)[index] for name in names})

    @classmethod
    def concat(cls, parts: list[_Rows]) -> _Rows:
        """The rows of ``parts`` one after another."""
        names = (*cls.COLUMNS, "agent_type", "case")
        return cls(**{name: np.concatenate([getattr(p, name) for p in parts]) for name in names})

    def sorted(self) -> _Rows:
        """These rows ordered by (case, track, frame): themselves when they already are."""
        step_case, step_track = np.diff(self.case), np.diff(self.track_id)
        in_order = (step_case > 0) | (
            (step_case == 0) & ((step_track > 0) | ((step_track == 0) & (np.diff(self.frame) > 0)))
        )
        if in_order.all():
            return self
        return self.take(np.lexsort((self.frame, self.track_id, self.case)))

    def tracks(self, scenario: str, recording: str, map_lines: tuple, dt: float) -> Tracks:
        """These rows, sorted by track and frame, as Tracks."""
        columns = {name: getattr(self, name) for name in (*self.COLUMNS, "agent_type")}
        return Tracks(
            **columns,
            scenario=scenario,
            source="interaction",
            recording=recording,
            dt=dt,
            map_lines=map_lines,
        )


def _label_codes(labels: pa.ChunkedArray, pedestrian: np.ndarray, path: Path) -> np.ndarray:
    """AGENT_TYPES code per row from the dictionary-encoded agent_type labels and row kind."""
    labels = labels.unify_dictionaries()
    name_list = labels.chunk(0).dictionary.to_pylist() if labels.num_chunks else []
    index = np.concatenate([chunk.indices.to_numpy() for chunk in labels.chunks])
    if "" in name_list:
        row = int(np.argmax(index == name_list.index("")))
        raise ScenarioError(f"{path}:{_line(row)}: column {LABEL_COLUMN!r} is empty")
    vehicle, walker = AGENT_TYPES.index("car"), AGENT_TYPES.index("pedestrian")
    vehicle_codes = np.array([LABEL_CODES.get(n, vehicle) for n in name_list], np.int8)
    pedestrian_codes = np.array([LABEL_CODES.get(n, walker) for n in name_list], np.int8)
    if not pedestrian.any():
        return vehicle_codes[index]
    if pedestrian.all():
        return pedestrian_codes[index]
    return np.where(pedestrian, pedestrian_codes[index], vehicle_codes[index])


def _check_structure(path: Path, labels: pa.ChunkedArray, rows: _Rows) -> None:
    """ScenarioError at the first non-contiguous track or duplicated (track, frame)."""
    n = len(rows.track_id)
    new_block = np.ones(n, dtype=bool)
    new_block[1:] = (np.diff(rows.track_id) != 0) | (np.diff(rows.case) != 0)
    starts = np.flatnonzero(new_block)

    def name(row: int) -> str:
        case = f"case {rows.case[row]} " if rows.case[row] >= 0 else ""
        return f"{case}track {labels[row].as_py()}"

    repeat = _first_repeat(rows.case[starts], rows.track_id[starts])
    if repeat is not None:
        later, earlier = repeat
        raise ScenarioError(
            f"{path}:{_line(starts[later])}: rows of {name(starts[later])} are not contiguous "
            f"(its earlier rows end at line {_line(starts[earlier + 1] - 1)})"
        )
    rising = (np.diff(rows.frame) > 0) | new_block[1:]
    if rising.all():
        return
    block = np.cumsum(new_block)
    repeat = _first_repeat(block, rows.frame)
    if repeat is not None:
        later, earlier = repeat
        raise ScenarioError(
            f"{path}:{_line(later)}: duplicate row for {name(later)} frame {rows.frame[later]} "
            f"(first at line {_line(earlier)})"
        )


def _read_table(path: Path, kind: str) -> tuple[pa.Table, list[str], list[str]]:
    """(table, header, columns read) of a track file; ScenarioError naming any bad line."""
    header = _read_header(path)
    required = [CASE_COLUMN] if kind == "case" else []
    required += [ID_COLUMN, LABEL_COLUMN, *MOTION_COLUMNS]
    if kind != "pedestrian":
        required += SHAPE_COLUMNS
    missing = [name for name in required if name not in header]
    if missing:
        raise ScenarioError(
            f"{path}:1: missing column {', '.join(map(repr, missing))} (header: {','.join(header)})"
        )
    columns = required + [c for c in SHAPE_COLUMNS if c in header and c not in required]
    types = {name: pa.float64() for name in columns}
    types[ID_COLUMN] = pa.int64() if kind == "vehicle" else pa.string()
    types[LABEL_COLUMN] = pa.dictionary(pa.int32(), pa.string())
    try:
        table = pacsv.read_csv(
            path,
            read_options=pacsv.ReadOptions(column_names=header, skip_rows=1),
            parse_options=pacsv.ParseOptions(ignore_empty_lines=False),
            convert_options=pacsv.ConvertOptions(
                include_columns=columns, column_types=types, null_values=[""]
            ),
        )
    except pa.ArrowInvalid as error:
        _scan_for_bad_cell(path, header, columns, kind)
        raise ScenarioError(f"{path}: unreadable CSV ({str(error).splitlines()[0]})") from None
    if table.num_rows == 0:
        raise ScenarioError(f"{path}: no data rows (empty track file)")
    if table.column(ID_COLUMN).null_count:
        _scan_for_bad_cell(path, header, columns, kind)
        raise ScenarioError(f"{path}: empty {ID_COLUMN}")
    return table, header, columns


def _numbers(
    table: pa.Table, path: Path, columns: list[str], pedestrian: np.ndarray
) -> dict[str, np.ndarray]:
    """The numeric columns as float64 (empty cells NaN); ScenarioError at the first bad cell."""
    values = {}
    problems: list[tuple[int, str]] = []
    for name in columns:
        if name in (ID_COLUMN, LABEL_COLUMN):
            continue
        column = table.column(name)
        value = values[name] = column.to_numpy()
        if np.isfinite(value).all():
            continue
        null = pc.is_null(column).to_numpy(zero_copy_only=False)
        bad = null & ~pedestrian if name in SHAPE_COLUMNS else null
        if bad.any():
            problems.append((int(np.argmax(bad)), f"column {name!r} is empty"))
        bad = ~np.isfinite(value) & ~null
        if bad.any():
            row = int(np.argmax(bad))
            problems.append((row, f"column {name!r} value {value[row]} is not finite"))
    for name in INTEGER_COLUMNS:
        if name in values and not problems:
            fractional = values[name] != values[name].astype(np.int64)
            if fractional.any():
                row = int(np.argmax(fractional))
                problems.append(
                    (row, f"column {name!r} value {values[name][row]} is not an integer")
                )
    for name in ("frame_id", "timestamp_ms", CASE_COLUMN):
        if name in values and not problems and (values[name] < 0).any():
            row = int(np.argmax(values[name] < 0))
            problems.append((row, f"column {name!r} value {values[name][row]:g} is negative"))
    for name in ("x", "y"):
        beyond = np.abs(values[name]) > MAX_COORDINATE
        if not problems and beyond.any():
            row = int(np.argmax(beyond))
            problems.append(
                (row, f"column {name!r} value {values[name][row]:g} is beyond {MAX_COORDINATE:g} m")
            )
    if problems:
        row, problem = min(problems)
        raise ScenarioError(f"{path}:{_line(row)}: {problem}")
    return values


def _track_ids(
    table: pa.Table, path: Path, kind: str, config: InteractionConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(track id, pedestrian row) per row: pedestrians ``P<n>`` become offset + n."""
    labels = table.column(ID_COLUMN)
    n = table.num_rows
    if kind == "vehicle":
        number, pedestrian = labels.to_numpy(), np.zeros(n, dtype=bool)
    else:
        pedestrian = (
            np.ones(n, dtype=bool)
            if kind == "pedestrian"
            else pc.starts_with(labels, "P").to_numpy(zero_copy_only=False)
        )
        number = pc.cast(pc.replace_substring_regex(labels, "^P", ""), pa.int64()).to_numpy()
    bad = (number < 0) | (~pedestrian & (number >= config.pedestrian_id_offset))
    if bad.any():
        row = int(np.argmax(bad))
        raise ScenarioError(
            f"{path}:{_line(row)}: {ID_COLUMN} {labels[row].as_py()} outside "
            f"0..{config.pedestrian_id_offset - 1}"
        )
    return np.where(pedestrian, config.pedestrian_id_offset + number, number), pedestrian


def _filled(
    values: dict[str, np.ndarray], name: str, fill: np.ndarray | float, n: int
) -> np.ndarray:
    """Column ``name`` with its empty cells (or all cells, when absent) set to ``fill``."""
    value = values.get(name)
    if value is None:
        return np.broadcast_to(fill, (n,)).copy()
    blank = np.isnan(value)
    if not blank.any():
        return value
    value = value.copy()
    value[blank] = fill[blank] if isinstance(fill, np.ndarray) else fill
    return value


def _read_track_file(path: Path, kind: str, config: InteractionConfig) -> _Rows:
    """The rows of one track file; ``kind`` is "vehicle", "pedestrian" or "case" (v1.2)."""
    table, header, columns = _read_table(path, kind)
    n = table.num_rows
    try:
        track_id, pedestrian = _track_ids(table, path, kind, config)
    except pa.ArrowInvalid as error:
        _scan_for_bad_cell(path, header, columns, kind)
        raise ScenarioError(f"{path}: unreadable track_id ({error})") from None
    values = _numbers(table, path, columns, pedestrian)
    vx, vy = values["vx"], values["vy"]
    needs_heading = "psi_rad" not in values or np.isnan(values["psi_rad"]).any()
    rows = _Rows(
        track_id=track_id,
        frame=values["frame_id"].astype(np.int64),
        x=values["x"],
        y=values["y"],
        vx=vx,
        vy=vy,
        heading=_filled(values, "psi_rad", np.arctan2(vy, vx) if needs_heading else 0.0, n),
        length=_filled(values, "length", config.pedestrian_length, n),
        width=_filled(values, "width", config.pedestrian_width, n),
        agent_type=_label_codes(table.column(LABEL_COLUMN), pedestrian, path),
        case=values[CASE_COLUMN].astype(np.int64) if kind == "case" else np.full(n, -1),
    )
    _check_structure(path, table.column(ID_COLUMN), rows)
    return rows


def _keep(rows: _Rows, codes: np.ndarray) -> _Rows:
    """The rows whose agent type code is one of ``codes``."""
    wanted = np.zeros(len(AGENT_TYPES), dtype=bool)
    wanted[codes] = True
    keep = wanted[rows.agent_type]
    return rows if keep.all() else rows.take(keep)


@dataclass(frozen=True)
class _Found:
    """Where one scenario's track files are: a v1.0 folder, or v1.2 (split, file) pairs."""

    name: str
    folder: Path | None
    split_files: tuple[tuple[str, Path], ...] = ()

    @property
    def help(self) -> str:
        """One line describing the scenario for listings."""
        if self.folder is not None:
            count = len({m.group(2) for m in map(TRACK_FILE.fullmatch, _names(self.folder)) if m})
            return f"INTERACTION {self.name}: {count} recordings (v1.0 layout)"
        splits = "+".join(split for split, _ in self.split_files)
        return f"INTERACTION {self.name}: {splits} cases (v1.2 layout)"


def _names(folder: Path) -> list[str]:
    """File names in ``folder``, sorted."""
    return sorted(p.name for p in folder.iterdir() if p.is_file())


class InteractionSource:
    """The INTERACTION data set as a recorded source: one Tracks per recording or case."""

    name = "interaction"
    simulated = False

    def __init__(self, config: InteractionConfig | None = None) -> None:
        self.config = config or InteractionConfig()

    def root(self, options: Mapping[str, str]) -> Path:
        """The data set folder from the options or the environment; ScenarioError if unusable."""
        option_text = options.get(self.config.root_option) or ""
        text = option_text or os.environ.get(self.config.root_env, "")
        if not text:
            raise ScenarioError(
                f"INTERACTION root not set: pass --interaction-root DIR or set "
                f"{self.config.root_env}"
            )
        root = Path(text).expanduser()
        if not root.is_dir():
            given = "--interaction-root" if option_text else self.config.root_env
            why = "is a file, not a folder" if root.exists() else "does not exist"
            raise ScenarioError(f"INTERACTION root {shown(root)} (from {given}) {why}")
        return root

    def _found(self, root: Path) -> dict[str, _Found]:
        """Scenarios under ``root`` by name; ScenarioError when there are none."""
        found: dict[str, _Found] = {}
        splits: dict[str, list[tuple[str, Path]]] = {}
        for split in ("train", "val"):
            folder = root / split
            if folder.is_dir():
                for file_name in _names(folder):
                    if file_name.endswith(f"_{split}.csv") and not file_name.startswith("."):
                        scenario = file_name[: -len(f"_{split}.csv")]
                        splits.setdefault(scenario, []).append((split, folder / file_name))
        for scenario, files in splits.items():
            found[scenario] = _Found(scenario, None, tuple(files))
        recorded = root / "recorded_trackfiles"
        if recorded.is_dir():
            for folder in sorted(recorded.iterdir()):
                if folder.is_dir() and not folder.name.startswith("."):
                    found[folder.name] = _Found(folder.name, folder)
        if not found:
            raise ScenarioError(
                f"no INTERACTION scenarios under {root}: expected recorded_trackfiles/<S>/ "
                f"or train/<S>_train.csv, val/<S>_val.csv"
            )
        return dict(sorted(found.items()))

    def scenarios(self, options: Mapping[str, str]) -> dict[str, ScenarioDef]:
        """Every scenario found under the root, plus the paper's aliases d1..d5 of those present."""
        found = self._found(self.root(options))
        defs = {name: ScenarioDef(name, f.help, (AGENTS,)) for name, f in found.items()}
        for alias, name in PAPER_ALIASES:
            if name in found:
                defs[alias] = ScenarioDef(alias, f"the paper's {alias}: alias of {name}", (AGENTS,))
        return defs

    def fingerprint(self, scenario: str, options: Mapping[str, str]) -> str:
        """Names, sizes and modification times of the scenario's files, for cache keys."""
        root = self.root(options)
        where = self._found(root).get(dict(PAPER_ALIASES).get(scenario, scenario))
        if where is None:
            return ""
        files = (
            [where.folder / n for n in _names(where.folder)]
            if where.folder
            else [path for _, path in where.split_files]
        )
        name = where.name
        files += [root / "maps" / f"{name}{suffix}" for suffix in (".osm_xy", ".osm")]
        stats = [(str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in files if f.is_file()]
        return repr(stats)

    def open(
        self,
        scenario: str,
        params: Mapping[str, Value],
        seed: int,
        options: Mapping[str, str],
        chunk_frames: int,
    ) -> RecordingRun:
        """One Tracks per recording (v1.0) or case (v1.2), sorted; seed and chunking are unused."""
        agents = checked_request(self, scenario, params, seed, options, chunk_frames)[AGENTS.name]
        root = self.root(options)
        name = dict(PAPER_ALIASES).get(scenario, scenario)
        where = self._found(root)[name]
        map_lines = self._map_lines(root, name)
        codes = np.array(AGENT_CODES[str(agents)], dtype=np.int8)
        recordings = (
            self._recordings_v10(where, codes, map_lines)
            if where.folder is not None
            else self._cases_v12(where, codes, map_lines)
        )
        return RecordingRun(self._nonempty(recordings, f"interaction:{scenario}", str(agents)))

    def _map_lines(self, root: Path, scenario: str) -> tuple[np.ndarray, ...]:
        """The scenario's map polylines, or none when no map file exists."""
        for suffix in (".osm_xy", ".osm"):
            path = root / "maps" / f"{scenario}{suffix}"
            if path.is_file():
                return read_map(path, self.config)
        return ()

    @staticmethod
    def _nonempty(recordings: Iterator[Tracks], where: str, agents: str) -> Iterator[Tracks]:
        """The recordings that hold rows; ScenarioError if none does."""
        count = 0
        for tracks in recordings:
            if len(tracks):
                count += 1
                yield tracks
        if not count:
            raise ScenarioError(f"{where}: no rows of agents={agents} in any recording")

    def _recordings_v10(
        self, where: _Found, codes: np.ndarray, map_lines: tuple
    ) -> Iterator[Tracks]:
        """Tracks per recording NNN of a v1.0 folder, vehicle and pedestrian files merged."""
        groups: dict[str, list[tuple[str, Path]]] = {}
        for file_name in _names(where.folder):
            match = TRACK_FILE.fullmatch(file_name)
            if match:
                kind, number = match.groups()
                groups.setdefault(number, []).append((kind, where.folder / file_name))
        if not groups:
            raise ScenarioError(
                f"{where.folder}: no track files "
                f"(vehicle_tracks_NNN.csv or pedestrian_tracks_NNN.csv)"
            )
        for number in sorted(groups, key=int):
            files = sorted(groups[number], key=lambda kf: kf[0] != "vehicle")
            parts = [_read_track_file(path, kind, self.config) for kind, path in files]
            rows = _keep(parts[0] if len(parts) == 1 else _Rows.concat(parts), codes).sorted()
            recording = "+".join(path.name for _, path in files)
            yield rows.tracks(where.name, recording, map_lines, self.config.dt)

    def _cases_v12(self, where: _Found, codes: np.ndarray, map_lines: tuple) -> Iterator[Tracks]:
        """Tracks per case of the v1.2 train and val files, in split then case order."""
        for split, path in where.split_files:
            rows = _keep(_read_track_file(path, "case", self.config), codes).sorted()
            if not len(rows.case):
                continue
            bounds = np.flatnonzero(np.diff(rows.case)) + 1
            for start, stop in zip(np.r_[0, bounds], np.r_[bounds, len(rows.case)], strict=True):
                case = rows.take(slice(start, stop))
                recording = f"{split}/case_{case.case[0]}"
                yield case.tracks(where.name, recording, map_lines, self.config.dt)


SOURCE = InteractionSource()
"""The registered INTERACTION source (see scenarios.spec.SOURCES)."""
