"""Windowing and the SampleSet file: the guarantees the learner and users rely on."""

import numpy as np
import pytest

from scenarios.errors import ScenarioError
from scenarios.samples import SampleSet
from scenarios.windows import WindowConfig, count_windows, make_samples
from tests.scenarios.synthetic import lane_traffic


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


def test_no_window_gives_a_clear_error():
    short = lane_traffic(n_tracks=3, n_frames=150, seed=0)
    with pytest.raises(ScenarioError, match="no window of 600 frames"):
        make_samples([short], WindowConfig(obs_frames=200, fut_frames=400), seed=0, spec="x")


def test_concat_and_subset_keep_samples(samples):
    both = SampleSet.concat([samples, samples])
    assert len(both) == 2 * len(samples)
    half = both.subset(np.arange(len(samples), 2 * len(samples)))
    np.testing.assert_array_equal(half.dense().positions, samples.dense().positions)
