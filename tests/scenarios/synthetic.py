"""Synthetic Tracks for tests: straight lanes of vehicles entering and leaving over time."""

from __future__ import annotations

import numpy as np

from scenarios.tracks import Tracks


def lane_traffic(
    n_tracks: int = 60,
    n_frames: int = 2_000,
    seed: int = 0,
    recording: str = "r0",
    gap_track: int | None = None,
) -> Tracks:
    """Vehicles on parallel lanes: track t drives along y = 3.5 * (t % 4) from a seeded start.

    ``gap_track`` drops frames 100..104 of that track's life, giving one frame gap.
    """
    rng = np.random.default_rng(seed)
    columns: dict[str, list[np.ndarray]] = {
        k: []
        for k in (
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
        )
    }
    for track in range(n_tracks):
        first = int(rng.integers(0, n_frames - 100))
        life = int(rng.integers(100, 700))
        frames = np.arange(first, min(first + life, n_frames))
        if track == gap_track:
            frames = np.delete(frames, np.arange(100, 105))
        speed = rng.uniform(5, 15)
        n = len(frames)
        columns["track_id"].append(np.full(n, track))
        columns["frame"].append(frames)
        columns["x"].append(1000.0 + speed * 0.1 * (frames - first))
        columns["y"].append(np.full(n, 3.5 * (track % 4)))
        columns["vx"].append(np.full(n, speed))
        columns["vy"].append(np.zeros(n))
        columns["heading"].append(np.zeros(n))
        columns["length"].append(np.full(n, 4.5))
        columns["width"].append(np.full(n, 1.8))
        columns["agent_type"].append(np.zeros(n, dtype=int))
    rows = {k: np.concatenate(v) for k, v in columns.items()}
    return Tracks.from_rows(rows, scenario="lanes", source="test", recording=recording)
