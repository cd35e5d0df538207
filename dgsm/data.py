"""Scenes: a padded batch of scene windows (observed and future positions, agent mask) in torch."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

ArrayLike = np.ndarray | torch.Tensor

OBS_LEN = 20
"""Observed frames per window: 2 s at 10 Hz (the paper's observation horizon)."""
FUT_LEN = 40
"""Future frames per window: 4 s at 10 Hz (the paper's prediction horizon)."""


@dataclass(eq=False)
class Scenes:
    """A padded batch of S scene windows with up to A agents each, positions in metres.

    ``obs`` [S, A, To, 2] and ``fut`` [S, A, Tf, 2] are absolute positions (float32);
    ``mask`` [S, A] marks present agents. Present agents come first in each scene (agent 0 is
    the focal one) and every scene has at least one; padded entries are zeroed on construction.
    """

    obs: torch.Tensor
    fut: torch.Tensor
    mask: torch.Tensor

    def __post_init__(self) -> None:
        self.obs = torch.as_tensor(self.obs, dtype=torch.float32)
        self.fut = torch.as_tensor(self.fut, dtype=torch.float32, device=self.obs.device)
        self.mask = torch.as_tensor(self.mask, dtype=torch.bool, device=self.obs.device)
        self._validate()
        present = self.mask[:, :, None, None]
        self.obs = torch.where(present, self.obs, 0.0)
        self.fut = torch.where(present, self.fut, 0.0)

    def _validate(self) -> None:
        obs, fut, mask = self.obs, self.fut, self.mask
        if obs.ndim != 4 or obs.shape[-1] != 2:
            raise ValueError(f"Scenes.obs: shape {tuple(obs.shape)}, want [S, A, To, 2]")
        if fut.ndim != 4 or fut.shape[:2] != obs.shape[:2] or fut.shape[-1] != 2:
            raise ValueError(
                f"Scenes.fut: shape {tuple(fut.shape)}, "
                f"want [{obs.shape[0]}, {obs.shape[1]}, Tf, 2]"
            )
        if mask.shape != obs.shape[:2]:
            raise ValueError(f"Scenes.mask: shape {tuple(mask.shape)}, want {tuple(obs.shape[:2])}")
        if obs.shape[2] < 2 or fut.shape[2] < 1:
            raise ValueError(
                f"Scenes: need at least 2 observed and 1 future frame, got "
                f"{obs.shape[2]} and {fut.shape[2]}"
            )
        if len(mask) == 0:
            return
        empty = ~mask.any(dim=1)
        if empty.any():
            raise ValueError(f"Scenes.mask: scene {int(empty.nonzero()[0, 0])} has no agent")
        gap = mask[:, 1:] & ~mask[:, :-1]
        if gap.any():
            scene, agent = (int(i) for i in gap.nonzero()[0])
            raise ValueError(
                f"Scenes.mask: scene {scene} has agent {agent + 1} present after an absent one; "
                f"present agents must come first"
            )
        present = mask[:, :, None, None]
        for name, positions in (("obs", obs), ("fut", fut)):
            bad = present & ~torch.isfinite(positions)
            if bad.any():
                scene, agent, frame, _ = (int(i) for i in bad.nonzero()[0])
                raise ValueError(
                    f"Scenes.{name}: non-finite position at scene {scene} agent {agent} "
                    f"frame {frame}"
                )

    @classmethod
    def from_arrays(
        cls,
        obs: ArrayLike,
        fut: ArrayLike,
        mask: ArrayLike,
        device: str | torch.device = "cpu",
    ) -> Scenes:
        """Scenes from observed [S, A, To, 2] and future [S, A, Tf, 2] positions (m) and a mask."""
        return cls(
            torch.as_tensor(obs).to(device),
            torch.as_tensor(fut).to(device),
            torch.as_tensor(mask).to(device),
        )

    @classmethod
    def from_positions(
        cls,
        positions: ArrayLike,
        mask: ArrayLike,
        obs_frames: int = OBS_LEN,
        device: str | torch.device = "cpu",
    ) -> Scenes:
        """Scenes from whole windows [S, A, To + Tf, 2] (m), split after ``obs_frames`` frames."""
        positions = torch.as_tensor(positions)
        if positions.ndim != 4 or not 2 <= obs_frames < positions.shape[2]:
            raise ValueError(
                f"Scenes.from_positions: obs_frames={obs_frames} does not split positions of shape "
                f"{tuple(positions.shape)} into [S, A, To, 2] and [S, A, Tf, 2]"
            )
        return cls.from_arrays(
            positions[:, :, :obs_frames], positions[:, :, obs_frames:], mask, device
        )

    @classmethod
    def _subset(cls, obs: torch.Tensor, fut: torch.Tensor, mask: torch.Tensor) -> Scenes:
        """Scenes from parts of already validated ones, without checking them again."""
        scenes = cls.__new__(cls)
        scenes.obs, scenes.fut, scenes.mask = obs, fut, mask
        return scenes

    def __len__(self) -> int:
        return self.obs.shape[0]

    def __getitem__(self, index: int | slice | ArrayLike) -> Scenes:
        """The scenes at ``index`` (an int keeps the scene axis), as a new Scenes."""
        if isinstance(index, int):
            scene = range(len(self))[index]
            index = slice(scene, scene + 1)
        elif not isinstance(index, slice):
            index = torch.as_tensor(index).to(self.device)
        return self._subset(self.obs[index], self.fut[index], self.mask[index])

    @property
    def obs_frames(self) -> int:
        """Observed frames per window (To)."""
        return self.obs.shape[2]

    @property
    def fut_frames(self) -> int:
        """Future frames per window (Tf)."""
        return self.fut.shape[2]

    @property
    def n_agents(self) -> torch.Tensor:
        """Present agents per scene, [S] int64."""
        return self.mask.sum(dim=1)

    @property
    def device(self) -> torch.device:
        """The device the tensors live on."""
        return self.obs.device

    def focal_mask(self) -> torch.Tensor:
        """A mask [S, A] that selects only the focal agent (index 0) of each scene."""
        focal = torch.zeros_like(self.mask)
        focal[:, 0] = True
        return focal

    def to(self, device: str | torch.device) -> Scenes:
        """These scenes on ``device`` (the same object if they are there already)."""
        if self.device == torch.device(device):
            return self
        return self._subset(self.obs.to(device), self.fut.to(device), self.mask.to(device))

    def trimmed(self) -> Scenes:
        """These scenes without the agent columns that are padding in every scene."""
        width = int(self.n_agents.max()) if len(self) else 0
        return self._subset(self.obs[:, :width], self.fut[:, :width], self.mask[:, :width])

    def minibatches(
        self, batch_size: int, seed: int, shuffle: bool = True, drop_last: bool = False
    ) -> Iterator[Scenes]:
        """Minibatches of ``batch_size`` scenes in a seeded shuffled order, padding trimmed."""
        if batch_size < 1:
            raise ValueError(f"Scenes.minibatches: batch_size={batch_size} must be at least 1")
        if shuffle:
            generator = torch.Generator().manual_seed(seed)
            order = torch.randperm(len(self), generator=generator).to(self.device)
        else:
            order = torch.arange(len(self), device=self.device)
        stop = len(self) - len(self) % batch_size if drop_last else len(self)
        for start in range(0, stop, batch_size):
            yield self[order[start : start + batch_size]].trimmed()
