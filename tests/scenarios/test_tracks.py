"""Tracks validation: every bad column, dt, value or row order is refused in one line naming it."""

import math

import numpy as np
import pytest

from scenarios.errors import ScenarioError
from scenarios.tracks import COLUMNS, FLOAT_COLUMNS, Tracks

WHERE = "tracks of test:tiny (r0): "
"""The prefix every validation message of ``make_tracks`` Tracks starts with."""


def make_tracks(
    track_id, frame, x, y, dt: float = 0.1, scenario="tiny", recording="r0", **columns
) -> Tracks:
    """Tracks ``test:<scenario> (<recording>)`` of the rows given (in that order, not sorted).

    Columns not given: a 4.5 x 1.8 m car standing still facing +x, not the ego.
    """
    n = len(track_id)
    defaults = {
        "vx": np.zeros(n),
        "vy": np.zeros(n),
        "heading": np.zeros(n),
        "length": np.full(n, 4.5),
        "width": np.full(n, 1.8),
        "agent_type": np.zeros(n, dtype=int),
    }
    return Tracks(
        track_id=track_id,
        frame=frame,
        x=x,
        y=y,
        **(defaults | columns),
        scenario=scenario,
        source="test",
        recording=recording,
        dt=dt,
    )


def _base() -> dict:
    """Four valid rows: track 0 and track 1, frames 0 and 1 each."""
    return {
        "track_id": np.array([0, 0, 1, 1]),
        "frame": np.array([0, 1, 0, 1]),
        "x": np.array([0.0, 1.0, 5.0, 6.0]),
        "y": np.array([0.0, 0.0, 3.5, 3.5]),
    }


def _refused(**changes) -> str:
    """The message of the ScenarioError that ``_base()`` with ``changes`` raises."""
    with pytest.raises(ScenarioError) as error:
        make_tracks(**(_base() | changes))
    message = str(error.value)
    assert "\n" not in message
    return message


def test_the_base_rows_are_valid_and_keep_their_dtypes():
    """Control for the cases below: without a change the rows build (and are coerced)."""
    tracks = make_tracks(**(_base() | {"frame": [0.0, 1.0, 0.0, 1.0]}))
    assert len(tracks) == 4 and tracks.n_tracks == 2 and tracks.n_frames == 2
    assert tracks.frame.dtype == np.int64 and tracks.track_id.dtype == np.int64
    assert tracks.x.dtype == np.float64 and tracks.agent_type.dtype == np.int8
    assert tracks.ego.dtype == bool and not tracks.ego.any()
    empty = make_tracks([], [], [], [])
    assert len(empty) == 0 and empty.n_tracks == 0


def test_every_column_is_covered_below():
    """The shape cases list every column by hand; a new column must get its own case."""
    assert COLUMNS == (
        "track_id",
        "frame",
        "x",
        "y",
        "vx",
        "vy",
        "heading",
        "length",
        "width",
        "agent_type",
        "ego",
    )
    assert FLOAT_COLUMNS == ("x", "y", "vx", "vy", "heading", "length", "width")


# Four rows, so every column must have shape (4,). track_id sets the row count (len), so only
# a 2-D track_id has a wrong shape; every other column gets three values instead of four.
@pytest.mark.parametrize(
    ("name", "value", "shape"),
    [("track_id", [[0], [0], [1], [1]], "(4, 1)")]
    + [
        (name, [0, 1, 0], "(3,)")
        for name in ("frame", "x", "y", "vx", "vy", "heading", "length", "width")
    ]
    + [("agent_type", [0, 0, 0], "(3,)"), ("ego", [True, False, False], "(3,)")],
)
def test_a_column_of_the_wrong_shape_is_refused(name, value, shape):
    message = _refused(**{name: np.array(value)})
    assert message == f"{WHERE}column {name} has shape {shape}, want (4,)"


@pytest.mark.parametrize(("dt", "shown"), [(0.0, "0.0"), (-0.1, "-0.1"), (math.nan, "nan")])
def test_a_non_positive_dt_is_refused(dt, shown):
    assert _refused(dt=dt) == f"{WHERE}dt must be positive, got {shown}"


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("name", ["x", "y", "vx", "vy", "heading", "length", "width"])
def test_a_non_finite_value_is_refused_naming_column_track_and_frame(name, bad):
    # The bad value sits in row 2, which is track 1 at frame 0.
    values = np.array([1.0, 2.0, bad, 4.0])
    assert _refused(**{name: values}) == f"{WHERE}non-finite {name} at track 1 frame 0"


@pytest.mark.parametrize("code", [-1, 4])
def test_an_agent_type_code_outside_the_table_is_refused(code):
    # AGENT_TYPES has four entries: valid codes are 0..3.
    message = _refused(agent_type=np.array([0, code, 0, 0]))
    assert (
        message == f"{WHERE}agent_type codes must index ('car', 'pedestrian', 'bicycle', 'truck')"
    )


# Each case names the first row (by its track and frame) that breaks the (track, frame) order:
@pytest.mark.parametrize(
    ("track_id", "frame", "at"),
    [
        # a duplicated (track 1, frame 1): row 3 repeats row 2
        ([0, 0, 1, 1], [0, 1, 1, 1], "track 1 frame 1"),
        # frames of track 0 descending: row 1 (frame 0) follows frame 1
        ([0, 0, 1, 1], [1, 0, 0, 1], "track 0 frame 0"),
        # track 1 after track 2: row 3
        ([0, 0, 2, 1], [0, 1, 0, 0], "track 1 frame 0"),
    ],
    ids=["duplicate", "frames-descending", "tracks-descending"],
)
def test_rows_out_of_order_or_duplicated_are_refused(track_id, frame, at):
    message = _refused(track_id=np.array(track_id), frame=np.array(frame))
    assert message == f"{WHERE}rows not sorted by (track, frame) or duplicated at {at}"


def test_from_rows_sorts_rows_the_constructor_would_refuse():
    tracks = Tracks.from_rows(
        {
            "track_id": np.array([1, 0, 1, 0]),
            "frame": np.array([1, 1, 0, 0]),
            "x": np.array([6.0, 1.0, 5.0, 0.0]),
            "y": np.zeros(4),
            "vx": np.zeros(4),
            "vy": np.zeros(4),
            "heading": np.zeros(4),
            "length": np.full(4, 4.5),
            "width": np.full(4, 1.8),
            "agent_type": np.zeros(4, dtype=int),
        },
        scenario="tiny",
        source="test",
        recording="r0",
    )
    np.testing.assert_array_equal(tracks.track_id, [0, 0, 1, 1])
    np.testing.assert_array_equal(tracks.frame, [0, 1, 0, 1])
    np.testing.assert_array_equal(tracks.x, [0.0, 1.0, 5.0, 6.0])


def test_mirrored_tracks_are_the_same_traffic_on_the_other_side_of_the_road():
    # a car turning left (counter-clockwise, heading rising) at y = 2, and the map's centre line
    heading = np.array([0.0, 0.5, 1.0, -math.pi])
    tracks = make_tracks(
        np.zeros(4, dtype=int),
        np.arange(4),
        x=np.array([0.0, 1.0, 1.8, 2.3]),
        y=np.array([2.0, 2.2, 2.7, 3.4]),
        vx=np.cos(heading),
        vy=np.sin(heading),
        heading=heading,
    )
    tracks.map_lines = (np.array([[0.0, 1.0], [10.0, 1.5]]),)
    mirrored = tracks.mirrored()
    np.testing.assert_array_equal(mirrored.x, tracks.x)
    np.testing.assert_array_equal(mirrored.vx, tracks.vx)
    np.testing.assert_array_equal(mirrored.y, -tracks.y)
    np.testing.assert_array_equal(mirrored.vy, -tracks.vy)
    # it turns right (clockwise), heading kept in [-pi, pi)
    np.testing.assert_allclose(mirrored.heading, [0.0, -0.5, -1.0, -math.pi])
    np.testing.assert_array_equal(mirrored.map_lines[0], [[0.0, -1.0], [10.0, -1.5]])
    twice = mirrored.mirrored()
    for name in COLUMNS:
        np.testing.assert_array_equal(getattr(twice, name), getattr(tracks, name))
