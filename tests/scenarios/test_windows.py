"""Windowing and the SampleSet file: the guarantees the learner and users rely on."""

import copy
import hashlib
import io
import json
import math
import zipfile

import numpy as np
import pytest

from scenarios.errors import ScenarioError
from scenarios.samples import FORMAT_VERSION, SampleSet
from scenarios.tracks import Tracks
from scenarios.windows import WindowConfig, count_windows, make_samples
from tests.scenarios.synthetic import lane_traffic
from tests.scenarios.test_tracks import make_tracks


@pytest.fixture(scope="module")
def tracks():
    return lane_traffic(gap_track=3)


@pytest.fixture(scope="module")
def samples(tracks):
    return make_samples([tracks], WindowConfig(samples_per_scenario=1_500), seed=1, spec="t")


def test_agents_present_in_every_frame_and_positions_match_tracks(tracks, samples):
    dense = samples.dense(np.arange(0, len(samples), 37))
    starts = samples.sample_start[np.arange(0, len(samples), 37)]
    for i, start in enumerate(starts):
        for slot in np.flatnonzero(dense.mask[i]):
            rows = np.flatnonzero(tracks.track_id == dense.track_ids[i, slot])
            frames = tracks.frame[rows]
            window = np.arange(start, start + 60)
            assert np.isin(window, frames).all()
            expected = tracks.x[rows][np.searchsorted(frames, window)]
            np.testing.assert_allclose(dense.positions[i, slot, :, 0], expected, atol=1e-3)
    assert (samples.agents_per_sample >= 2).all()


def test_no_window_straddles_a_split_boundary(samples):
    ends = samples.sample_start + samples.window_frames - 1
    for earlier, later in ((0, 1), (1, 2), (0, 2)):
        before = ends[samples.sample_split == earlier]
        after = samples.sample_start[samples.sample_split == later]
        assert before.max() < after.min()


def test_splits_follow_seven_one_two(tracks):
    full = make_samples([tracks], WindowConfig(samples_per_scenario=10**6), seed=0)
    shares = np.bincount(full.sample_split, minlength=3) / len(full)
    np.testing.assert_allclose(shares, [0.7, 0.1, 0.2], atol=0.05)


def test_frame_gap_splits_track_and_no_window_spans_it(tracks, samples):
    assert tracks.track_breaks == 1
    rows = np.flatnonzero(tracks.track_id == 3)
    gap_start = tracks.frame[rows][np.flatnonzero(np.diff(tracks.frame[rows]) > 1)[0]] + 1
    dense = samples.dense()
    has_gap_track = (dense.track_ids == 3).any(axis=1)
    starts = samples.sample_start[has_gap_track]
    spans_gap = (starts <= gap_start) & (starts + 59 >= gap_start)
    assert not spans_gap.any()


def test_max_agents_keeps_focal_and_its_nearest_neighbours(tracks):
    cfg = WindowConfig(max_agents=3, samples_per_scenario=300)
    capped = make_samples([tracks], cfg, seed=2)
    wide = make_samples([tracks], WindowConfig(max_agents=64, samples_per_scenario=300), seed=2)
    assert capped.agents_per_sample.max() <= 3
    np.testing.assert_array_equal(capped.sample_start, wide.sample_start)
    d_cap, d_wide = capped.dense(), wide.dense()
    last = cfg.obs_frames - 1
    for i in range(len(capped)):
        kept = d_cap.positions[i, d_cap.mask[i], last]
        focal = kept[0]
        others = d_wide.positions[i, d_wide.mask[i], last]
        dist_all = np.sort(np.hypot(*(others - focal).T))
        dist_kept = np.sort(np.hypot(*(kept - focal).T))
        np.testing.assert_allclose(dist_kept, dist_all[: len(kept)], atol=1e-4)


def test_cap_is_a_seeded_uniform_subsample(tracks):
    cfg = WindowConfig(samples_per_scenario=400)
    a = make_samples([tracks], cfg, seed=5)
    b = make_samples([tracks], cfg, seed=5)
    c = make_samples([tracks], cfg, seed=6)
    assert len(a) == 400
    assert a.to_bytes() == b.to_bytes()
    assert not np.array_equal(a.sample_start, c.sample_start)
    assert count_windows(tracks, cfg) > 400


def test_short_recordings_go_whole_to_one_split():
    recs = [lane_traffic(n_tracks=6, n_frames=120, seed=s, recording=f"case{s}") for s in range(20)]
    samples = make_samples(recs, WindowConfig(samples_per_scenario=10**6), seed=0)
    per_rec = {
        r: set(samples.sample_split[samples.sample_recording == i])
        for i, r in enumerate(samples.recordings)
    }
    assert all(len(s) == 1 for s in per_rec.values())
    assert {next(iter(s)) for s in per_rec.values()} == {0, 1, 2}


@pytest.mark.determinism
def test_file_round_trip_is_byte_identical(samples, tmp_path):
    path = tmp_path / "s.npz"
    samples.save(path)
    loaded = SampleSet.load(path)
    assert loaded.to_bytes() == path.read_bytes()
    np.testing.assert_array_equal(loaded.dense().positions, samples.dense().positions)
    with np.load(path) as archive:
        assert "row_xy" in archive.files


def test_corrupted_file_is_reported(samples, tmp_path):
    path = tmp_path / "s.npz"
    data = bytearray(samples.to_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ScenarioError, match="not a readable sample set"):
        SampleSet.load(path)


def _broken(samples: SampleSet, name: str, change) -> SampleSet:
    """``samples`` with array ``name`` replaced by ``change(copy of it)``, unchecked."""
    broken = copy.copy(samples)
    object.__setattr__(broken, name, change(getattr(samples, name).copy()))
    return broken


def _set(index, value):
    def change(array):
        array[index] = value
        return array

    return change


@pytest.mark.parametrize(
    "name, change, problem",
    [
        ("agent_row", _set(-1, 10**9), "array agent_row: values outside 0.."),
        ("row_xy", _set((3, 0), np.nan), "array row_xy: holds NaN or infinite values"),
        ("row_heading", _set(0, np.inf), "array row_heading: holds NaN or infinite values"),
        ("sample_offset", lambda a: a[::-1].copy(), "array sample_offset: not non-decreasing"),
        ("sample_split", _set(0, 3), "array sample_split: values outside 0..2"),
        ("sample_scenario", _set(0, 5), "array sample_scenario: values outside 0..0"),
        ("row_vel", lambda a: a[:-1], "array row_vel: shape"),
        ("sample_offset", lambda a: a[:-1], "sample_offset must have one entry per sample"),
    ],
)
def test_a_file_breaking_the_schema_is_refused_naming_file_and_array(
    samples, tmp_path, name, change, problem
):
    path = tmp_path / "s.npz"
    path.write_bytes(_broken(samples, name, change).to_bytes())
    with pytest.raises(ScenarioError) as error:
        SampleSet.load(path)
    assert str(error.value).startswith(f"{path}: ") and problem in str(error.value)
    assert "\n" not in str(error.value)


def test_no_window_gives_a_clear_error():
    short = lane_traffic(n_tracks=3, n_frames=150, seed=0)
    with pytest.raises(ScenarioError, match="no window of 600 frames"):
        make_samples([short], WindowConfig(obs_frames=200, fut_frames=400), seed=0, spec="x")


def test_concat_and_subset_keep_samples(samples):
    both = SampleSet.concat([samples, samples])
    assert len(both) == 2 * len(samples)
    half = both.subset(np.arange(len(samples), 2 * len(samples)))
    np.testing.assert_array_equal(half.dense().positions, samples.dense().positions)


# --- Small hand-made cases with literal expectations -------------------------------------------

# A window of obs 1 + fut 2 frames taking every window of a 4-frame recording into train.
# Every option is given, so the pinned hash below does not move with the defaults.
TINY = WindowConfig(
    obs_frames=1,
    fut_frames=2,
    stride=1,
    min_agents=2,
    max_agents=16,
    split=(1.0, 0.0, 0.0),
    samples_per_scenario=10,
    split_min_windows=10,
)


def _turning_tracks() -> Tracks:
    """Frames 0..3 at 10 Hz: the ego (track 0) turns left, track 1 drives down, track 2 waits.

    Scenarios never differentiate positions: a source reports each row's velocity and heading
    and ``dense()`` gathers them row for row. The values below are what such a source would
    report here, derived by hand: the step to the next frame over dt = 0.1 s, the last frame
    repeating the step before it, heading = atan2(vy, vx).
      track 0: (0,0) (1,0) (1,1) (0,1)   v (10,0) (0,10) (-10,0) (-10,0)   heading 0 pi/2 pi pi
      track 1: (3,0) (3,-1) (3,-2) (3,-3)  v (0,-10) each               heading -pi/2 each
      track 2 (frames 1..3 only): (-2,0) each, v (0,0), heading 0
    """
    pi, half = math.pi, math.pi / 2
    return make_tracks(
        track_id=[0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2],
        frame=[0, 1, 2, 3, 0, 1, 2, 3, 1, 2, 3],
        x=[0, 1, 1, 0, 3, 3, 3, 3, -2, -2, -2],
        y=[0, 0, 1, 1, 0, -1, -2, -3, 0, 0, 0],
        vx=[10, 0, -10, -10, 0, 0, 0, 0, 0, 0, 0],
        vy=[0, 10, 0, 0, -10, -10, -10, -10, 0, 0, 0],
        heading=[0, half, pi, pi, -half, -half, -half, -half, 0, 0, 0],
        ego=[True] * 4 + [False] * 7,
        map_lines=(np.array([[0.0, -1.0], [4.0, -1.0]]),),
    )


def test_dense_gathers_each_agents_window_frames_focal_first_and_pads_with_zeros():
    samples = make_samples([_turning_tracks()], TINY, seed=0, spec="test:tiny")
    # Windows start at frame 0 (tracks 0 and 1; track 2 is absent at frame 0) and at frame 1
    # (all three). Focal is the ego; the others follow by distance at the last observed frame:
    # at frame 1, track 1 at (3,-1) is sqrt(5) = 2.24 m from (1,0), track 2 at (-2,0) is 3 m.
    np.testing.assert_array_equal(samples.sample_start, [0, 1])
    dense = samples.dense()
    pi, half = math.pi, math.pi / 2
    np.testing.assert_array_equal(dense.mask, [[True, True, False], [True, True, True]])
    np.testing.assert_array_equal(dense.track_ids, [[0, 1, -1], [0, 1, 2]])
    positions = [
        [[[0, 0], [1, 0], [1, 1]], [[3, 0], [3, -1], [3, -2]], [[0, 0]] * 3],
        [[[1, 0], [1, 1], [0, 1]], [[3, -1], [3, -2], [3, -3]], [[-2, 0]] * 3],
    ]
    velocities = [
        [[[10, 0], [0, 10], [-10, 0]], [[0, -10]] * 3, [[0, 0]] * 3],
        [[[0, 10], [-10, 0], [-10, 0]], [[0, -10]] * 3, [[0, 0]] * 3],
    ]
    headings = [
        [[0, half, pi], [-half] * 3, [0] * 3],
        [[half, pi, pi], [-half] * 3, [0] * 3],
    ]
    for got, want in (
        (dense.positions, positions),
        (dense.velocities, velocities),
        (dense.headings, headings),
    ):
        assert got.dtype == np.float32
        np.testing.assert_allclose(got, np.array(want, dtype=np.float64), atol=1e-6)
    # A is the largest agent count among the samples asked for: 2 for sample 0 alone.
    alone = samples.dense(np.array([0]))
    assert alone.positions.shape == (1, 2, 3, 2)
    np.testing.assert_allclose(alone.velocities[0], velocities[0][:2], atol=1e-6)
    # Asked in reverse order, the samples come in that order.
    np.testing.assert_array_equal(
        samples.dense(np.array([1, 0])).track_ids, [[0, 1, 2], [0, 1, -1]]
    )


def _two_cars(frames: int, scenario: str = "tiny", recording: str = "r0") -> Tracks:
    """Two cars side by side at 10 m/s present in frames 0..frames-1."""
    frame = np.tile(np.arange(frames), 2)
    return make_tracks(
        track_id=np.repeat([0, 1], frames),
        frame=frame,
        x=1.0 * frame,
        y=np.repeat([0.0, 3.5], frames),
        vx=np.full(2 * frames, 10.0),
        scenario=scenario,
        recording=recording,
    )


# Windows of 2 frames (obs 1 + fut 1) in a 20-frame recording: starts 0..18, 19 windows.
# Split 7:1:2 of the 20 frames: train frames 0..13 (round(0.7 * 20) = 14), val 14..15
# (round(0.8 * 20) = 16), test 16..19. A window lies in one part or is dropped:
#   train: starts 0..12 (window 12 ends at 13); start 13 straddles 13|14: dropped
#   val:   start 14 (ends at 15);               start 15 straddles 15|16: dropped
#   test:  starts 16, 17, 18
SPLIT_CFG = WindowConfig(obs_frames=1, fut_frames=1, samples_per_scenario=100)
SPLIT_STARTS = {"train": list(range(13)), "val": [14], "test": [16, 17, 18]}


def test_split_of_a_small_recording_is_the_literal_seven_one_two_in_time():
    samples = make_samples([_two_cars(20)], SPLIT_CFG, seed=3, spec="test:tiny")
    assert len(samples) == 13 + 1 + 3
    np.testing.assert_array_equal(samples.sample_start, [*range(13), 14, 16, 17, 18])
    np.testing.assert_array_equal(samples.sample_split, [0] * 13 + [1] + [2] * 3)
    train, val, test = (samples.split_indices(s) for s in ("train", "val", "test"))
    np.testing.assert_array_equal(train, np.arange(13))
    np.testing.assert_array_equal(val, [13])
    np.testing.assert_array_equal(test, [14, 15, 16])
    # Sizes add up and the splits are disjoint: together they are every sample once.
    np.testing.assert_array_equal(np.sort(np.concatenate([train, val, test])), np.arange(17))
    # Contiguous in time, train before val before test, no frame shared (window = 2 frames).
    ends = samples.sample_start + 1
    assert ends[train].max() < samples.sample_start[val].min()
    assert ends[val].max() < samples.sample_start[test].min()
    with pytest.raises(ValueError):
        samples.split_indices("validation")


def test_capped_split_is_seeded_and_keeps_each_windows_split():
    cfg = WindowConfig(obs_frames=1, fut_frames=1, samples_per_scenario=8)
    a, b, c = (make_samples([_two_cars(20)], cfg, seed=s) for s in (5, 5, 6))
    assert len(a) == 8
    for split in ("train", "val", "test"):
        np.testing.assert_array_equal(a.split_indices(split), b.split_indices(split))
        # The cap picks windows; a window's split is the one of the uncapped table above.
        assert set(a.sample_start[a.split_indices(split)]) <= set(SPLIT_STARTS[split])
    np.testing.assert_array_equal(a.sample_start, b.sample_start)
    assert not np.array_equal(a.sample_start, c.sample_start)
    assert sorted(a.sample_start) == list(a.sample_start)


def test_split_indices_of_one_scenario_of_a_concatenated_set():
    first = make_samples([_two_cars(20)], SPLIT_CFG, seed=0)
    second = make_samples([_two_cars(20, "tiny-b")], SPLIT_CFG, seed=0)
    both = SampleSet.concat([first, second])
    assert both.scenarios == ("tiny", "tiny-b")
    # 17 samples each (see above): the second set's val sample is index 17 + 13 = 30.
    np.testing.assert_array_equal(both.split_indices("val"), [13, 30])
    np.testing.assert_array_equal(both.split_indices("val", scenario="tiny-b"), [30])
    np.testing.assert_array_equal(both.split_indices("test", scenario="tiny"), [14, 15, 16])
    np.testing.assert_array_equal(
        both.split_indices("train", scenario="tiny-b"), 17 + np.arange(13)
    )


def test_ten_short_recordings_go_seven_one_two_in_recording_order():
    # 3 frames each, under split_min_windows (10) windows of 2 frames: short. Ten of them
    # (at least split_min_windows) are shared out whole: recordings 0..6 train (first 70 %),
    # 7 val (next 10 %), 8 and 9 test. Each gives 2 windows (starts 0 and 1).
    recs = [_two_cars(3, recording=f"case{i}") for i in range(10)]
    samples = make_samples(recs, SPLIT_CFG, seed=0)
    np.testing.assert_array_equal(samples.sample_recording, np.repeat(np.arange(10), 2))
    np.testing.assert_array_equal(samples.sample_split, [0] * 14 + [1] * 2 + [2] * 4)
    np.testing.assert_array_equal(samples.split_indices("val"), [14, 15])
    np.testing.assert_array_equal(samples.split_indices("test"), [16, 17, 18, 19])


def _write_empty_sample_set(path, version) -> None:
    """A sample set file of no samples, written by hand with ``numpy.savez``, of ``version``."""
    meta = {
        "format": version,
        "obs_frames": 1,
        "fut_frames": 2,
        "dt": 0.1,
        "scenarios": ["tiny"],
        "specs": ["test:tiny"],
        "recordings": ["r0"],
        "config": {},
    }
    empty = np.zeros(0, dtype=np.int64)
    np.savez(
        path,
        meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
        row_xy=np.zeros((0, 2)),
        row_vel=np.zeros((0, 2), dtype=np.float32),
        row_heading=np.zeros(0, dtype=np.float32),
        sample_scenario=empty.astype(np.int32),
        sample_recording=empty.astype(np.int32),
        sample_start=empty,
        sample_split=empty.astype(np.int8),
        sample_offset=np.zeros(1, dtype=np.int64),
        agent_row=empty,
        agent_track=empty,
        map_xy=np.zeros((0, 2)),
        map_offset=np.zeros(1, dtype=np.int64),
        map_scenario=empty.astype(np.int32),
    )


def test_the_hand_written_file_of_the_current_format_loads(tmp_path):
    """Control for the next test: the same file with format 1 is a valid sample set."""
    path = tmp_path / "v1.npz"
    _write_empty_sample_set(path, 1)
    loaded = SampleSet.load(path)
    assert len(loaded) == 0 and loaded.scenarios == ("tiny",) and loaded.window_frames == 3


@pytest.mark.parametrize("version", [0, 2])
def test_a_file_of_another_format_version_is_refused_naming_file_and_versions(tmp_path, version):
    path = tmp_path / f"v{version}.npz"
    _write_empty_sample_set(path, version)
    with pytest.raises(ScenarioError) as error:
        SampleSet.load(path)
    # This simloop reads format 1 (FORMAT_VERSION; the pinned hash below says when to bump it).
    assert str(error.value) == (
        f"{path}: sample set format {version}, this simloop reads 1; regenerate it"
    )


# The content of the sample set of _turning_tracks() under TINY with seed 0: every array of the
# file (entry order, name, dtype, shape, bytes), not the zip container (its headers belong to
# Python's zipfile, not to this format). The cache keys sample sets by spec, parameters, seed,
# window options and FORMAT_VERSION only, so if this hash changes, files written before the
# change would be served from the cache as if they were current: a change to what a file holds
# or means (arrays, dtypes, metadata, windowing or agent selection) must bump FORMAT_VERSION,
# then update the version in these tests and this hash.
PINNED_SHA256 = "61c4c77cba2e361ec2bd8e4d33ac97ecac6c8202ea8f16b31ca9cad29c579fff"


def test_pinned_content_hash_of_a_tiny_sample_set():
    samples = make_samples([_turning_tracks()], TINY, seed=0, spec="test:tiny")
    digest = hashlib.sha256()
    with zipfile.ZipFile(io.BytesIO(samples.to_bytes())) as archive:
        names = archive.namelist()
        for name in names:
            array = np.lib.format.read_array(io.BytesIO(archive.read(name)), allow_pickle=False)
            digest.update(f"{name} {array.dtype.str} {array.shape}\n".encode())
            digest.update(np.ascontiguousarray(array).tobytes())
    assert names == [
        f"{name}.npy"
        for name in (
            "meta",
            "row_xy",
            "row_vel",
            "row_heading",
            "sample_scenario",
            "sample_recording",
            "sample_start",
            "sample_split",
            "sample_offset",
            "agent_row",
            "agent_track",
            "map_xy",
            "map_offset",
            "map_scenario",
        )
    ]
    assert FORMAT_VERSION == 1
    assert digest.hexdigest() == PINNED_SHA256


def test_scenarios_of_one_name_from_two_sources_stay_apart_when_concatenated():
    highway = make_samples([_two_cars(20)], SPLIT_CFG, seed=0, spec="highway:tiny")
    sumo = make_samples([_two_cars(20)], SPLIT_CFG, seed=0, spec="sumo:tiny?flow=900")
    both = SampleSet.concat([highway, sumo, highway])
    assert both.scenarios == ("highway:tiny", "sumo:tiny")
    assert both.specs == ("highway:tiny", "sumo:tiny?flow=900")
    assert np.bincount(both.sample_scenario).tolist() == [2 * len(highway), len(sumo)]
