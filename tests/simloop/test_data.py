"""simloop.data: a SampleSet through torch's DataLoader, padded batches and masks."""

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from scenarios.samples import SPLITS
from scenarios.windows import WindowConfig, make_samples
from simloop.data import TorchDataset, collate
from simloop.errors import SimloopError
from tests.scenarios.synthetic import lane_traffic


@pytest.fixture(scope="module")
def samples():
    recordings = [
        lane_traffic(n_tracks=30, n_frames=600, seed=s, recording=f"r{s}") for s in (0, 1)
    ]
    return make_samples(recordings, WindowConfig(samples_per_scenario=120), 0, "lanes")


def test_batches_hold_each_window_padded_with_a_mask(samples):
    data = TorchDataset(samples, split="train")
    assert len(data) == int((samples.sample_split == SPLITS.index("train")).sum()) > 0
    seen = []
    for batch in DataLoader(data, batch_size=16, shuffle=True, collate_fn=collate):
        n, width = batch["mask"].shape
        assert batch["obs"].shape == (n, width, samples.obs_frames, 2)
        assert batch["fut"].shape == (n, width, samples.fut_frames, 2)
        index = batch["index"].numpy()
        dense = samples.dense(index)
        counts = samples.agents_per_sample[index]
        assert batch["mask"].sum(1).tolist() == counts.tolist() and width == counts.max()
        full = torch.cat([batch["obs"], batch["fut"]], dim=2)[:, : dense.positions.shape[1]]
        np.testing.assert_array_equal(full.numpy(), dense.positions[:, :width])
        assert (full[~batch["mask"]] == 0).all() and (
            batch["track_ids"][~batch["mask"]] == -1
        ).all()
        assert (samples.sample_split[index] == SPLITS.index("train")).all()
        seen += index.tolist()
    assert sorted(seen) == data.indices.tolist()


def test_a_folder_of_shards_is_one_dataset(samples, tmp_path):
    half = len(samples) // 2
    samples.subset(np.arange(half)).save(tmp_path / "a.npz")
    samples.subset(np.arange(half, len(samples))).save(tmp_path / "b.npz")
    data = TorchDataset.from_folder(tmp_path)
    assert len(data) == len(samples)
    np.testing.assert_array_equal(data[len(data) - 1]["obs"], TorchDataset(samples)[-1]["obs"])


def test_bad_input_is_one_line(samples, tmp_path):
    with pytest.raises(SimloopError, match="split 'training', want one of train, val, test"):
        TorchDataset(samples, split="training")
    with pytest.raises(SimloopError, match="no .npz sample sets in it"):
        TorchDataset.from_folder(tmp_path)
