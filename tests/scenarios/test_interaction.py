"""The INTERACTION source on generated INTERACTION-like files (both layouts, maps, bad input)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from scenarios.errors import ScenarioError
from scenarios.interaction import SOURCE, map_xy, utm_xy
from scenarios.spec import parse_spec
from scenarios.tracks import AGENT_TYPES, Tracks
from scenarios.windows import WindowConfig, count_windows
from tests.scenarios.interaction_fixtures import (
    FixtureSpec,
    map_ways,
    read_lines,
    rewrite_line,
    write_map_latlon,
    write_map_xy,
    write_v10,
    write_v12,
)

FT = "DR_USA_Roundabout_FT"
MA = "DR_USA_Intersection_MA"
ZS0 = "DR_CHN_Merging_ZS0"
OFFSET = SOURCE.config.pedestrian_id_offset
CODE = {name: code for code, name in enumerate(AGENT_TYPES)}


def options(root: Path) -> dict[str, str]:
    """Source options pointing at ``root``."""
    return {"interaction_root": str(root)}


def read(root: Path, scenario: str, agents: str = "car") -> list[Tracks]:
    """Every Tracks the source yields for ``scenario``."""
    return list(SOURCE.open(scenario, {"agents": agents}, 0, options(root), 300))


def expected(rows: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """What Tracks should hold for written rows, sorted by (track id, frame)."""
    pedestrian = rows["pedestrian"]
    track_id = np.where(pedestrian, OFFSET + rows["track_number"], rows["track_number"])
    code = np.select(
        [rows["agent_type"] == "truck", pedestrian],
        [CODE["truck"], CODE["pedestrian"]],
        CODE["car"],
    )
    columns = {
        "track_id": track_id,
        "frame": rows["frame_id"],
        "x": rows["x"],
        "y": rows["y"],
        "vx": rows["vx"],
        "vy": rows["vy"],
        "heading": np.where(pedestrian, np.arctan2(rows["vy"], rows["vx"]), rows["psi_rad"]),
        "length": np.where(pedestrian, 0.5, rows["length"]),
        "width": np.where(pedestrian, 0.5, rows["width"]),
        "agent_type": code,
    }
    order = np.lexsort((columns["frame"], columns["track_id"]))
    return {name: values[order] for name, values in columns.items()}


def assert_tracks_hold(tracks: Tracks, rows: dict[str, np.ndarray]) -> None:
    """Fail unless ``tracks`` holds exactly the written ``rows``."""
    for name, values in expected(rows).items():
        np.testing.assert_array_equal(getattr(tracks, name), values, err_msg=name)


def error_of(root: Path, scenario: str, agents: str = "all") -> str:
    """The one-line ScenarioError message reading ``scenario`` raises."""
    with pytest.raises(ScenarioError) as caught:
        read(root, scenario, agents)
    message = str(caught.value)
    assert "\n" not in message
    return message


# --- layouts ------------------------------------------------------------------------------


def test_v10_recordings_hold_exactly_the_rows_written(tmp_path):
    written = write_v10(tmp_path, FT, n_recordings=2)
    folder = tmp_path / "recorded_trackfiles" / FT
    assert not (folder / "vehicle_tracks_000.csv").read_bytes().endswith(b"\n")
    tracks = read(tmp_path, FT, agents="all")
    assert [t.recording for t in tracks] == [
        "vehicle_tracks_000.csv+pedestrian_tracks_000.csv",
        "vehicle_tracks_001.csv+pedestrian_tracks_001.csv",
    ]
    for t, rows in zip(tracks, written.values(), strict=True):
        assert (t.scenario, t.source, t.dt) == (FT, "interaction", 0.1)
        assert not t.ego.any()
        assert_tracks_hold(t, rows)
    assert not np.array_equal(tracks[0].x, tracks[1].x)


def test_v12_gives_one_tracks_per_case_in_split_then_case_order(tmp_path):
    written = write_v12(tmp_path, ZS0, cases={"train": 3, "val": 2})
    first = read_lines(tmp_path / "train" / f"{ZS0}_train.csv")[1]
    assert first.startswith("1.0,")
    tracks = read(tmp_path, ZS0, agents="all")
    assert [t.recording for t in tracks] == [
        "train/case_1",
        "train/case_2",
        "train/case_3",
        "val/case_1",
        "val/case_2",
    ]
    for t, (split, case) in zip(tracks, [(s, c) for s in written for c in written[s]], strict=True):
        assert t.scenario == ZS0
        assert_tracks_hold(t, written[split][case])


def test_pedestrian_rows_have_empty_size_columns_in_v12_and_get_defaults(tmp_path):
    write_v12(tmp_path, ZS0, cases={"train": 1})
    pedestrian_line = next(
        line for line in read_lines(tmp_path / "train" / f"{ZS0}_train.csv") if ",P1," in line
    )
    assert pedestrian_line.endswith(",,,")
    (case,) = read(tmp_path, ZS0, agents="pedestrian")
    assert (case.length == 0.5).all() and (case.width == 0.5).all()
    np.testing.assert_allclose(case.heading, np.arctan2(case.vy, case.vx))


@pytest.mark.parametrize("layout", ["v1.0", "v1.2"])
def test_pedestrians_only_on_request(tmp_path, layout):
    name = FT if layout == "v1.0" else ZS0
    (write_v10 if layout == "v1.0" else write_v12)(tmp_path, name)
    cars = np.concatenate([t.agent_type for t in read(tmp_path, name)])
    walkers = read(tmp_path, name, agents="pedestrian")
    everyone = read(tmp_path, name, agents="all")
    assert set(cars) == {CODE["car"], CODE["truck"]}
    assert all((t.agent_type == CODE["pedestrian"]).all() for t in walkers)
    assert all((t.track_id > OFFSET).all() for t in walkers)
    assert sum(map(len, everyone)) == len(cars) + sum(map(len, walkers))


def test_pedestrian_ids_never_collide_with_vehicle_ids(tmp_path):
    write_v10(tmp_path, FT, n_recordings=1, spec=FixtureSpec(n_vehicles=4, n_pedestrians=4))
    (tracks,) = read(tmp_path, FT, agents="all")
    ids = np.unique(tracks.track_id)
    assert len(ids) == 8
    assert sorted(ids) == [1, 2, 3, 4, OFFSET + 1, OFFSET + 2, OFFSET + 3, OFFSET + 4]


def test_frame_gap_is_a_track_break_not_an_error(tmp_path):
    spec = FixtureSpec(gap_track=2, gap_frames=3)
    write_v10(tmp_path, FT, n_recordings=1, spec=spec)
    (tracks,) = read(tmp_path, FT)
    assert tracks.track_breaks == 1
    starts, first_frames, lengths, track_ids = tracks.segments()
    gap = track_ids == 2
    assert lengths[gap].sum() == spec.track_frames - spec.gap_frames
    assert first_frames[gap][1] - (first_frames[gap][0] + lengths[gap][0]) == spec.gap_frames


def test_recordings_yield_paper_windows(tmp_path):
    write_v10(tmp_path, FT, n_recordings=1)
    (tracks,) = read(tmp_path, FT)
    assert count_windows(tracks, WindowConfig()) > 0


@pytest.mark.parametrize("ending", ["\n", "\r\n"])
def test_final_newline_and_crlf_change_nothing(tmp_path, ending):
    write_v10(tmp_path, FT, n_recordings=1, pedestrians=False)
    before = read(tmp_path, FT)[0]
    path = tmp_path / "recorded_trackfiles" / FT / "vehicle_tracks_000.csv"
    path.write_bytes(ending.join(read_lines(path)).encode() + ending.encode())
    after = read(tmp_path, FT)[0]
    for name in ("track_id", "frame", "x", "y", "heading", "agent_type"):
        np.testing.assert_array_equal(getattr(after, name), getattr(before, name))


def test_columns_are_found_by_name_in_any_order_with_extras(tmp_path):
    write_v10(tmp_path, FT, n_recordings=1, pedestrians=False)
    before = read(tmp_path, FT)[0]
    path = tmp_path / "recorded_trackfiles" / FT / "vehicle_tracks_000.csv"
    lines = [line.split(",") for line in read_lines(path)]
    order = [10, 4, 0, 8, 1, 3, 5, 2, 7, 6, 9]
    reordered = [
        [fields[i] for i in order] + [extra]
        for fields, extra in zip(
            lines, ["track_to_predict"] + ["1"] * (len(lines) - 1), strict=True
        )
    ]
    path.write_text("\n".join(",".join(fields) for fields in reordered))
    after = read(tmp_path, FT)[0]
    for name in ("track_id", "frame", "x", "y", "vx", "vy", "heading", "length", "width"):
        np.testing.assert_array_equal(getattr(after, name), getattr(before, name))


def test_contiguous_tracks_in_any_order_come_out_sorted(tmp_path):
    written = write_v10(tmp_path, FT, n_recordings=1, pedestrians=False)
    path = tmp_path / "recorded_trackfiles" / FT / "vehicle_tracks_000.csv"
    header, *rows = read_lines(path)
    blocks: dict[str, list[str]] = {}
    for row in rows:
        blocks.setdefault(row.split(",")[0], []).append(row)
    path.write_text("\n".join([header, *(r for key in reversed(blocks) for r in blocks[key])]))
    (tracks,) = read(tmp_path, FT)
    assert_tracks_hold(tracks, written["000"])


# --- scenarios, aliases, root ---------------------------------------------------------------


def test_scenarios_lists_found_names_and_paper_aliases_of_those_present(tmp_path):
    write_v10(tmp_path, MA, n_recordings=1)
    write_v10(tmp_path, FT, n_recordings=3)
    write_v12(tmp_path, ZS0)
    defs = SOURCE.scenarios(options(tmp_path))
    assert set(defs) == {MA, FT, ZS0, "d1", "d2"}
    assert MA in defs["d1"].help and FT in defs["d2"].help
    assert "3 recordings" in defs[FT].help
    assert defs[FT].param("agents").default == "car"


def test_alias_opens_the_real_scenario(tmp_path):
    write_v10(tmp_path, MA, n_recordings=1)
    spec = parse_spec("interaction:d1?agents=all", options(tmp_path))
    (via_alias,) = read(tmp_path, spec.name, agents="all")
    (direct,) = read(tmp_path, MA, agents="all")
    assert via_alias.scenario == MA
    np.testing.assert_array_equal(via_alias.x, direct.x)


def test_unknown_scenario_lists_scenarios_found_under_the_root(tmp_path):
    write_v10(tmp_path, MA, n_recordings=1)
    write_v12(tmp_path, ZS0)
    with pytest.raises(ScenarioError, match=f"valid names: {ZS0}, {MA}, d1"):
        parse_spec("interaction:DR_NOSUCH", options(tmp_path))
    with pytest.raises(ScenarioError) as caught:
        SOURCE.open("DR_NOSUCH", {}, 0, options(tmp_path), 300)
    assert str(caught.value) == (
        f"unknown scenario interaction:DR_NOSUCH; valid names: {ZS0}, {MA}, d1"
    )


def test_bad_agents_parameter_is_rejected(tmp_path):
    write_v10(tmp_path, MA, n_recordings=1)
    with pytest.raises(ScenarioError, match="agents='trains' not one of car, pedestrian, all"):
        parse_spec("interaction:d1?agents=trains", options(tmp_path))


def test_root_must_be_set_and_exist(tmp_path, monkeypatch):
    monkeypatch.delenv("INTERACTION_ROOT", raising=False)
    with pytest.raises(ScenarioError, match="INTERACTION root not set: pass --interaction-root"):
        SOURCE.scenarios({})
    with pytest.raises(ScenarioError, match="does not exist"):
        SOURCE.scenarios(options(tmp_path / "nowhere"))
    (tmp_path / "a_file").write_text("not the data set")
    with pytest.raises(ScenarioError, match="a_file .from --interaction-root. is a file, not a"):
        SOURCE.scenarios(options(tmp_path / "a_file"))
    monkeypatch.setenv("INTERACTION_ROOT", str(tmp_path / "nowhere"))
    with pytest.raises(ScenarioError, match="from INTERACTION_ROOT"):
        SOURCE.scenarios({})
    write_v10(tmp_path, FT, n_recordings=1)
    monkeypatch.setenv("INTERACTION_ROOT", str(tmp_path))
    assert FT in SOURCE.scenarios({})


def test_root_without_either_layout_is_an_error(tmp_path):
    with pytest.raises(ScenarioError, match="no INTERACTION scenarios under"):
        SOURCE.scenarios(options(tmp_path))


def test_scenario_folder_without_track_files_is_an_error(tmp_path):
    (tmp_path / "recorded_trackfiles" / FT).mkdir(parents=True)
    assert "no track files" in error_of(tmp_path, FT)


def test_scenario_without_requested_agents_is_an_error(tmp_path):
    write_v10(tmp_path, FT, n_recordings=1, pedestrians=False)
    assert "no rows of agents=pedestrian" in error_of(tmp_path, FT, agents="pedestrian")


# --- maps -------------------------------------------------------------------------------------


def test_osm_xy_map_ways_become_polylines(tmp_path):
    write_v10(tmp_path, FT, n_recordings=1)
    ways = map_ways()
    write_map_xy(tmp_path, FT, ways)
    (tracks,) = read(tmp_path, FT)
    assert len(tracks.map_lines) == len(ways)
    for line, way in zip(tracks.map_lines, ways, strict=True):
        np.testing.assert_array_equal(line, way)


def test_osm_xy_is_preferred_over_osm(tmp_path):
    write_v10(tmp_path, FT, n_recordings=1)
    write_map_xy(tmp_path, FT, map_ways())
    write_map_latlon(tmp_path, FT, [np.array([[0.0, 0.0], [0.001, 0.001]])])
    (tracks,) = read(tmp_path, FT)
    assert len(tracks.map_lines) == len(map_ways())


def test_utm_zone_31_known_values():
    east, north = utm_xy(np.array([0.0, 0.0, 0.0]), np.array([3.0, 0.0, 6.0]), zone=31)
    np.testing.assert_allclose(east, [500_000.0, 166_021.4431, 833_978.5569], atol=1e-3)
    np.testing.assert_allclose(north, 0.0, atol=1e-6)


def test_utm_northing_on_the_central_meridian_is_the_scaled_meridian_arc():
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    lat = np.linspace(0.0, np.radians(1.0), 20001)
    radius = a * (1 - e2) / (1 - e2 * np.sin(lat) ** 2) ** 1.5
    arc = float(np.sum((radius[1:] + radius[:-1]) / 2 * np.diff(lat)))
    _, north = utm_xy(np.array([1.0]), np.array([3.0]), zone=31)
    assert north[0] == pytest.approx(0.9996 * arc, abs=1e-3)


def test_osm_map_is_projected_to_metres_around_origin_zero(tmp_path):
    write_v10(tmp_path, FT, n_recordings=1)
    metre_deg = 1 / 111_000
    lat = 1000 * metre_deg + np.array([0.0, 0.0, 50 * metre_deg])
    lon = 1000 * metre_deg + np.array([0.0, 50 * metre_deg, 50 * metre_deg])
    write_map_latlon(tmp_path, FT, [np.column_stack([lat, lon])])
    (tracks,) = read(tmp_path, FT)
    (line,) = tracks.map_lines
    x, y = map_xy(lat, lon, SOURCE.config)
    np.testing.assert_allclose(line, np.column_stack([x, y]))
    assert np.all((line > 950) & (line < 1100))
    np.testing.assert_allclose(np.ravel(map_xy(0.0, 0.0, SOURCE.config)), 0.0, atol=1e-9)
    equator_metres_per_deg = 111_319.49
    point_scale = 0.9996 / math.sqrt(1 - math.sin(math.radians(3.0)) ** 2)
    east_step = 50 * metre_deg * equator_metres_per_deg * point_scale
    assert line[1, 0] - line[0, 0] == pytest.approx(east_step, rel=1e-4)


def test_malformed_map_names_file_and_line(tmp_path):
    write_v10(tmp_path, FT, n_recordings=1)
    path = write_map_xy(tmp_path, FT, map_ways())
    lines = path.read_text().replace("><", ">\n<").split("\n")
    lines[3] = "<node id='broken'"
    path.write_text("\n".join(lines))
    assert re.match(rf"{re.escape(str(path))}:\d+: malformed map XML", error_of(tmp_path, FT))


def test_map_way_with_missing_node_is_an_error(tmp_path):
    write_v10(tmp_path, FT, n_recordings=1)
    path = write_map_xy(tmp_path, FT, map_ways())
    path.write_text(path.read_text().replace('ref="1000"', 'ref="999999"', 1))
    assert f"{path}: way 10000 refers to missing node 999999" in error_of(tmp_path, FT)


# --- bad input ----------------------------------------------------------------------------------


def vehicle_file(root: Path) -> Path:
    """Write one v1.0 recording of FT under ``root``; the path of its vehicle file."""
    write_v10(root, FT, n_recordings=1)
    return root / "recorded_trackfiles" / FT / "vehicle_tracks_000.csv"


def set_cell(path: Path, line: int, column: str, text: str) -> None:
    """Overwrite one cell (line 1-based, column by header name) of a CSV file."""
    header = read_lines(path)[0].split(",")
    fields = read_lines(path)[line - 1].split(",")
    fields[header.index(column)] = text
    rewrite_line(path, line, ",".join(fields))


@pytest.mark.parametrize(
    ("line", "column", "text", "complaint"),
    [
        (5, "x", "abc", "column 'x' value 'abc' is not a number"),
        (7, "y", "nan", "column 'y' value nan is not finite"),
        (9, "vx", "inf", "column 'vx' value inf is not finite"),
        (9, "vy", "-inf", "column 'vy' value -inf is not finite"),
        (11, "psi_rad", "", "column 'psi_rad' is empty"),
        (12, "frame_id", "12.5", "column 'frame_id' value 12.5 is not an integer"),
        (13, "track_id", "P7", "track_id 'P7' is not an id"),
        (14, "track_id", "1000001", "track_id 1000001 outside 0..999999"),
        (15, "agent_type", "", "column 'agent_type' is empty"),
        (16, "timestamp_ms", "1.2.3", "column 'timestamp_ms' value '1.2.3' is not a number"),
        (17, "frame_id", "-5", "column 'frame_id' value -5 is negative"),
        (18, "timestamp_ms", "-100", "column 'timestamp_ms' value -100 is negative"),
        (19, "x", "1e300", "column 'x' value 1e+300 is beyond 1e+06 m"),
        (20, "y", "-2000000", "column 'y' value -2e+06 is beyond 1e+06 m"),
    ],
)
def test_bad_vehicle_cell_names_file_line_and_column(tmp_path, line, column, text, complaint):
    path = vehicle_file(tmp_path)
    set_cell(path, line, column, text)
    assert error_of(tmp_path, FT).startswith(f"{path}:{line}: {complaint}")


def test_nan_in_a_later_column_of_an_earlier_line_is_reported_first(tmp_path):
    path = vehicle_file(tmp_path)
    set_cell(path, 30, "x", "nan")
    set_cell(path, 20, "width", "nan")
    assert error_of(tmp_path, FT).startswith(f"{path}:20: column 'width'")


def test_bad_pedestrian_id_names_file_and_line(tmp_path):
    write_v10(tmp_path, FT, n_recordings=1)
    path = tmp_path / "recorded_trackfiles" / FT / "pedestrian_tracks_000.csv"
    set_cell(path, 4, "track_id", "X4")
    assert error_of(tmp_path, FT).startswith(f"{path}:4: track_id 'X4' is not an id")


def test_wrong_field_count_and_blank_line_name_the_line(tmp_path):
    path = vehicle_file(tmp_path)
    rewrite_line(path, 6, ",".join(read_lines(path)[5].split(",")[:-1]))
    assert error_of(tmp_path, FT) == f"{path}:6: expected 11 fields, got 10"
    rewrite_line(path, 6, "")
    assert error_of(tmp_path, FT) == f"{path}:6: expected 11 fields, got 0"


@pytest.mark.parametrize("column", ["psi_rad", "vy", "track_id"])
def test_missing_or_renamed_column_is_named(tmp_path, column):
    path = vehicle_file(tmp_path)
    rewrite_line(path, 1, read_lines(path)[0].replace(column, column.upper()))
    message = error_of(tmp_path, FT)
    assert message.startswith(f"{path}:1: missing column {column!r}")


def test_pedestrian_file_needs_columns_through_vy(tmp_path):
    write_v10(tmp_path, FT, n_recordings=1)
    path = tmp_path / "recorded_trackfiles" / FT / "pedestrian_tracks_000.csv"
    rewrite_line(path, 1, read_lines(path)[0].replace(",vy", ",v_y"))
    assert error_of(tmp_path, FT).startswith(f"{path}:1: missing column 'vy'")


def test_v12_needs_case_id_and_integer_cases(tmp_path):
    write_v12(tmp_path, ZS0, cases={"train": 2})
    path = tmp_path / "train" / f"{ZS0}_train.csv"
    set_cell(path, 8, "case_id", "1.5")
    assert error_of(tmp_path, ZS0) == f"{path}:8: column 'case_id' value 1.5 is not an integer"
    rewrite_line(path, 1, read_lines(path)[0].replace("case_id", "case"))
    assert error_of(tmp_path, ZS0).startswith(f"{path}:1: missing column 'case_id'")


def test_v12_vehicle_rows_need_psi_length_width(tmp_path):
    write_v12(tmp_path, ZS0, cases={"train": 1})
    path = tmp_path / "train" / f"{ZS0}_train.csv"
    set_cell(path, 3, "length", "")
    assert error_of(tmp_path, ZS0) == f"{path}:3: column 'length' is empty"


def test_duplicate_track_frame_names_both_lines(tmp_path):
    path = vehicle_file(tmp_path)
    lines = read_lines(path)
    path.write_text("\n".join([*lines[:10], lines[9], *lines[10:]]))
    message = error_of(tmp_path, FT)
    assert message.startswith(f"{path}:11: duplicate row for track 1 frame 9")
    assert "first at line 10" in message


def test_v12_duplicate_names_the_case(tmp_path):
    write_v12(tmp_path, ZS0, cases={"train": 2})
    path = tmp_path / "train" / f"{ZS0}_train.csv"
    lines = read_lines(path)
    path.write_text("\n".join([*lines[:5], lines[4], *lines[5:]]))
    assert error_of(tmp_path, ZS0).startswith(f"{path}:6: duplicate row for case 1 track 1 frame 4")


def test_non_contiguous_track_names_the_line(tmp_path):
    path = vehicle_file(tmp_path)
    lines = read_lines(path)
    moved = lines[40]
    assert moved.startswith("1,")
    rest = lines[:40] + lines[41:]
    path.write_text("\n".join([*rest, moved]))
    message = error_of(tmp_path, FT)
    assert message.startswith(f"{path}:{len(lines)}: rows of track 1 are not contiguous")
    assert "end at line 80" in message


def test_empty_and_header_only_files_are_errors(tmp_path):
    path = vehicle_file(tmp_path)
    header = read_lines(path)[0]
    path.write_text("")
    assert error_of(tmp_path, FT) == f"{path}: empty file (no header line)"
    path.write_text(header + "\n")
    assert error_of(tmp_path, FT) == f"{path}: no data rows (empty track file)"


def test_cache_key_changes_when_the_data_changes(tmp_path, monkeypatch):
    from scenarios.stream import cached_samples

    monkeypatch.setenv("SIMLOOP_CACHE", str(tmp_path / "cache"))
    root = tmp_path / "data"
    write_v10(root, FT, n_recordings=1)
    opts = options(root)
    spec = parse_spec(f"interaction:{FT}", opts)
    cfg = WindowConfig(obs_frames=5, fut_frames=5)
    _, origin = cached_samples(spec, 0, cfg, opts)
    assert origin == "built"
    assert cached_samples(spec, 0, cfg, opts)[1] == "cache"
    track_file = next((root / "recorded_trackfiles" / FT).glob("vehicle_tracks_*.csv"))
    track_file.write_text(track_file.read_text() + "\n")
    assert cached_samples(spec, 0, cfg, opts)[1] == "built"
