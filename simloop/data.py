"""simloop data for any PyTorch model: a ``torch.utils.data.Dataset`` over a SampleSet.

::

    from torch.utils.data import DataLoader
    from scenarios.samples import SampleSet
    from simloop.data import TorchDataset, collate

    data = TorchDataset(SampleSet.load("windows.npz"), split="train")
    for batch in DataLoader(data, batch_size=64, shuffle=True, collate_fn=collate):
        batch["obs"], batch["fut"], batch["mask"]  # [B, A, To, 2], [B, A, Tf, 2], [B, A]

An item is one scene window with its agents unpadded (the focal agent first); ``collate`` pads
a list of them to the most agents among them and says which slots are real in ``mask``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from scenarios.errors import ScenarioError
from scenarios.samples import SPLITS, SampleSet
from simloop.errors import SimloopError

Item = dict[str, torch.Tensor]


class TorchDataset(Dataset):
    """The scene windows of a SampleSet (one ``split`` of it, or all), as tensors.

    Item ``i`` holds ``obs`` [A, To, 2] and ``fut`` [A, Tf, 2] positions (metres, absolute),
    ``velocities`` [A, T, 2] (m/s) and ``headings`` [A, T] (rad) over the whole window,
    ``track_ids`` [A], and ``scenario`` (an index into ``scenarios``) and ``index`` (the sample's
    index in the SampleSet) as 0-d tensors.
    """

    def __init__(self, samples: SampleSet, split: str | None = None) -> None:
        if split is not None and split not in SPLITS:
            raise SimloopError(f"TorchDataset: split {split!r}, want one of {', '.join(SPLITS)}")
        self.samples = samples
        self.scenarios = samples.scenarios
        self.indices = (
            np.arange(len(samples))
            if split is None
            else np.flatnonzero(samples.sample_split == SPLITS.index(split))
        )

    @classmethod
    def from_folder(cls, folder: Path, split: str | None = None) -> TorchDataset:
        """The samples of every ``.npz`` sample set in ``folder`` (shards, in name order)."""
        shards = sorted(Path(folder).glob("*.npz"))
        if not shards:
            raise SimloopError(f"{folder}: no .npz sample sets in it")
        try:
            return cls(SampleSet.concat([SampleSet.load(path) for path in shards]), split)
        except ScenarioError as exc:
            raise SimloopError(f"{folder}: {exc}") from None

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> Item:
        index = int(self.indices[i])
        dense = self.samples.dense(np.array([index]))
        agents = int(dense.mask[0].sum())
        positions = torch.from_numpy(dense.positions[0, :agents])
        to = self.samples.obs_frames
        return {
            "obs": positions[:, :to],
            "fut": positions[:, to:],
            "velocities": torch.from_numpy(dense.velocities[0, :agents]),
            "headings": torch.from_numpy(dense.headings[0, :agents]),
            "track_ids": torch.from_numpy(dense.track_ids[0, :agents]),
            "scenario": torch.tensor(int(self.samples.sample_scenario[index])),
            "index": torch.tensor(index),
        }


def collate(items: list[Item]) -> Item:
    """Items padded to the most agents among them and stacked: ``obs`` [B, A, To, 2], ``fut``
    [B, A, Tf, 2], ``velocities`` [B, A, T, 2], ``headings`` [B, A, T], ``track_ids`` [B, A]
    (-1 where padded), ``mask`` [B, A] (True for a real agent), ``scenario`` and ``index`` [B].
    Padded slots hold zeros."""
    counts = torch.tensor([len(item["track_ids"]) for item in items])
    width = int(counts.max())
    batch: Item = {}
    for key in ("obs", "fut", "velocities", "headings", "track_ids"):
        first = items[0][key]
        fill = -1 if key == "track_ids" else 0
        stacked = torch.full((len(items), width, *first.shape[1:]), fill, dtype=first.dtype)
        for row, item in enumerate(items):
            stacked[row, : len(item[key])] = item[key]
        batch[key] = stacked
    batch["mask"] = torch.arange(width)[None, :] < counts[:, None]
    for key in ("scenario", "index"):
        batch[key] = torch.stack([item[key] for item in items])
    return batch
