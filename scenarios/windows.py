"""Scene windows: Tracks of one scenario -> SampleSet, with time-contiguous 7:1:2 splits.

A window is ``obs_frames + fut_frames`` consecutive frames (2 s + 4 s at 10 Hz by default,
starting every ``stride`` frames as in the paper's code). An agent joins a window only if it
is present in every frame of it; a window needs at least ``min_agents`` agents. Big scenes are
bounded to ``max_agents``: the focal agent (the ego when present, else the agent nearest the
centroid of the scene at the last observed frame) and its nearest neighbours then.

Splits are contiguous in time within each recording: the first 70 % of a recording's frames
are train, the next 10 % val, the last 20 % test, and a window straddling a boundary is
dropped, so overlapping windows never leak test frames into training. A recording too short
for that (under ``split_min_windows`` windows long, e.g. the 4 s cases of INTERACTION v1.2)
goes whole to one split instead, in recording order (first 70 % of such recordings train...),
provided there are at least ``split_min_windows`` such recordings to share out.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import ClassVar

import numpy as np

from scenarios import seeds
from scenarios.errors import ScenarioError
from scenarios.samples import SampleSet
from scenarios.tracks import Tracks


@dataclass(frozen=True)
class WindowConfig:
    """How recordings become samples; defaults follow the paper (20 + 40 frames, stride 1)."""

    obs_frames: int = 20
    fut_frames: int = 40
    stride: int = 1
    min_agents: int = 2
    max_agents: int = 16
    split: tuple[float, float, float] = (0.7, 0.1, 0.2)
    samples_per_scenario: int = 10_000
    split_min_windows: int = 10

    MAX_SAMPLES_PER_SCENARIO: ClassVar[int] = 1_000_000
    """Most samples a scenario may ask for: a simulated scenario keeps every frame it simulates
    in memory until its windows are cut, about 0.5 GB and an hour of highway-env at this
    bound."""

    def __post_init__(self) -> None:
        for name in ("obs_frames", "fut_frames", "stride", "samples_per_scenario"):
            if getattr(self, name) < 1:
                raise ScenarioError(f"window option {name} must be at least 1")
        if self.samples_per_scenario > self.MAX_SAMPLES_PER_SCENARIO:
            raise ScenarioError(
                f"window option samples_per_scenario={self.samples_per_scenario} is above the "
                f"bound of {self.MAX_SAMPLES_PER_SCENARIO:,}"
            )
        if self.min_agents < 1 or self.max_agents < self.min_agents:
            raise ScenarioError("window options need 1 <= min_agents <= max_agents")
        if len(self.split) != 3 or min(self.split) < 0 or abs(sum(self.split) - 1) > 1e-9:
            raise ScenarioError(f"window option split {self.split} must be 3 shares summing to 1")

    @property
    def window_frames(self) -> int:
        """Frames per window: observed plus future."""
        return self.obs_frames + self.fut_frames

    def as_dict(self) -> dict:
        """The config as plain JSON-ready values."""
        return asdict(self) | {"split": list(self.split)}


@dataclass(frozen=True)
class _Candidates:
    """Window starts of one recording with their split, and the (start, segment) pairs."""

    starts: np.ndarray  # int64 [w]
    split: np.ndarray  # int8 [w]
    pair_start: np.ndarray  # int64 [p], sorted by start
    pair_segment: np.ndarray  # int64 [p]


def _candidates(tracks: Tracks, cfg: WindowConfig, recording_split: int | None) -> _Candidates:
    """All windows of one recording with enough agents, before the per-scenario cap."""
    seg_row, seg_f0, seg_len, _ = tracks.segments()
    frames = cfg.window_frames
    long_enough = np.flatnonzero(seg_len >= frames)
    counts = seg_len[long_enough] - frames + 1
    total = int(counts.sum())
    empty = np.zeros(0, dtype=np.int64)
    if total == 0:
        return _Candidates(empty, empty.astype(np.int8), empty, empty)
    segment = np.repeat(long_enough, counts)
    offset = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    start = seg_f0[segment] + offset
    first_frame = int(tracks.frame.min())
    keep = (start - first_frame) % cfg.stride == 0
    start, segment = start[keep], segment[keep]
    order = np.argsort(start, kind="stable")
    start, segment = start[order], segment[order]
    starts, n_agents = np.unique(start, return_counts=True)
    starts = starts[n_agents >= cfg.min_agents]
    if recording_split is None:
        span = int(tracks.frame.max()) - first_frame + 1
        bounds = first_frame + np.round(np.cumsum(cfg.split)[:2] * span).astype(np.int64)
        end = starts + frames - 1
        split = np.full(len(starts), -1, dtype=np.int8)
        split[end < bounds[0]] = 0
        split[(starts >= bounds[0]) & (end < bounds[1])] = 1
        split[starts >= bounds[1]] = 2
    else:
        split = np.full(len(starts), recording_split, dtype=np.int8)
    usable = split >= 0
    pairs = np.isin(start, starts[usable])
    return _Candidates(starts[usable], split[usable], start[pairs], segment[pairs])


def split_counts(tracks: Tracks, cfg: WindowConfig) -> np.ndarray:
    """Usable windows per split (train, val, test) of a recording split in time, before the cap."""
    return np.bincount(_candidates(tracks, cfg, None).split, minlength=3)


def count_windows(tracks: Tracks, cfg: WindowConfig) -> int:
    """Number of usable windows (split boundaries respected) one recording gives, before the cap."""
    return int(split_counts(tracks, cfg).sum())


def _recording_splits(recordings: list[Tracks], cfg: WindowConfig) -> list[int | None]:
    """Per recording: None to split it in time, or the split it goes to whole (short ones)."""
    short = [
        int(t.frame.max() - t.frame.min() + 1) < cfg.split_min_windows * cfg.window_frames
        if len(t)
        else False
        for t in recordings
    ]
    n_short = sum(short)
    if n_short < cfg.split_min_windows:
        return [None] * len(recordings)
    edges = np.cumsum(cfg.split)[:2] * n_short
    result: list[int | None] = []
    rank = 0
    for is_short in short:
        if is_short:
            result.append(int(np.searchsorted(edges, rank + 0.5)))
            rank += 1
        else:
            result.append(None)
    return result


def _select_agents(
    tracks: Tracks, cand: _Candidates, chosen: np.ndarray, cfg: WindowConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For window starts ``chosen`` (sorted): agent counts, first-frame rows and track ids."""
    seg_row, seg_f0, _, seg_tid = tracks.segments()
    pick = np.isin(cand.pair_start, chosen)
    start, segment = cand.pair_start[pick], cand.pair_segment[pick]
    _, group_start, group_size = np.unique(start, return_index=True, return_counts=True)
    width = int(group_size.max())
    slot = np.arange(len(start)) - np.repeat(group_start, group_size)
    window = np.repeat(np.arange(len(chosen)), group_size)
    first_row = seg_row[segment] + (start - seg_f0[segment])
    last_obs = first_row + cfg.obs_frames - 1
    grid = np.full((len(chosen), width), -1, dtype=np.int64)
    grid[window, slot] = np.arange(len(start))
    present = grid >= 0
    safe = np.where(present, grid, 0)
    x = np.where(present, tracks.x[last_obs][safe], np.nan)
    y = np.where(present, tracks.y[last_obs][safe], np.nan)
    ego = present & tracks.ego[last_obs][safe]
    cx, cy = np.nanmean(x, axis=1, keepdims=True), np.nanmean(y, axis=1, keepdims=True)
    to_centre = np.where(present, np.hypot(x - cx, y - cy), np.inf)
    focal = np.where(ego.any(axis=1), np.argmax(ego, axis=1), np.argmin(to_centre, axis=1))
    rows = np.arange(len(chosen))
    to_focal = np.hypot(x - x[rows, focal][:, None], y - y[rows, focal][:, None])
    to_focal = np.where(present, to_focal, np.inf)
    to_focal[rows, focal] = -1.0
    order = np.argsort(to_focal, axis=1, kind="stable")[:, : cfg.max_agents]
    n_agents = np.minimum(group_size, cfg.max_agents)
    keep = np.arange(order.shape[1])[None, :] < n_agents[:, None]
    pair = grid[rows[:, None], order][keep]
    return n_agents, first_row[pair], seg_tid[segment[pair]]


def make_samples(
    recordings: list[Tracks],
    cfg: WindowConfig,
    seed: int,
    spec: str = "",
) -> SampleSet:
    """The SampleSet of one scenario from its recordings, capped at ``samples_per_scenario``."""
    recordings = [t for t in recordings if len(t)]
    if not recordings:
        raise ScenarioError(f"{spec or 'scenario'}: no trajectory rows to make windows from")
    scenario = recordings[0].scenario
    splits = _recording_splits(recordings, cfg)
    cands = [_candidates(t, cfg, s) for t, s in zip(recordings, splits, strict=False)]
    rec_of = np.concatenate([np.full(len(c.starts), i) for i, c in enumerate(cands)])
    n_total = len(rec_of)
    if n_total == 0:
        raise ScenarioError(
            f"{spec or scenario}: no window of {cfg.window_frames} frames with at least "
            f"{cfg.min_agents} agents present throughout"
        )
    keep = np.arange(n_total)
    if n_total > cfg.samples_per_scenario:
        rng = seeds.rng(seed, seeds.WINDOW_CHOICE)
        keep = np.sort(rng.choice(n_total, cfg.samples_per_scenario, replace=False))
    base = np.concatenate([[0], np.cumsum([len(c.starts) for c in cands])])
    parts_counts, parts_rows, parts_tracks = [], [], []
    sample_rec, sample_start, sample_split = [], [], []
    row_base = 0
    for i, (tracks, cand) in enumerate(zip(recordings, cands, strict=False)):
        local = keep[(keep >= base[i]) & (keep < base[i + 1])] - base[i]
        if len(local):
            counts, rows, tids = _select_agents(tracks, cand, cand.starts[local], cfg)
            parts_counts.append(counts)
            parts_rows.append(rows + row_base)
            parts_tracks.append(tids)
            sample_rec.append(np.full(len(local), i, dtype=np.int32))
            sample_start.append(cand.starts[local])
            sample_split.append(cand.split[local])
        row_base += len(tracks)
    counts = np.concatenate(parts_counts)
    lines = next((t.map_lines for t in recordings if t.map_lines), ())
    map_offset = np.concatenate([[0], np.cumsum([len(line) for line in lines])]).astype(np.int64)
    full = SampleSet(
        obs_frames=cfg.obs_frames,
        fut_frames=cfg.fut_frames,
        dt=recordings[0].dt,
        scenarios=(scenario,),
        specs=(spec,),
        recordings=tuple(t.recording for t in recordings),
        row_xy=np.concatenate([np.stack([t.x, t.y], axis=1) for t in recordings]),
        row_vel=np.concatenate([np.stack([t.vx, t.vy], axis=1) for t in recordings]),
        row_heading=np.concatenate([t.heading for t in recordings]),
        sample_scenario=np.zeros(len(counts), dtype=np.int32),
        sample_recording=np.concatenate(sample_rec),
        sample_start=np.concatenate(sample_start),
        sample_split=np.concatenate(sample_split),
        sample_offset=np.concatenate([[0], np.cumsum(counts)]),
        agent_row=np.concatenate(parts_rows),
        agent_track=np.concatenate(parts_tracks),
        map_xy=np.concatenate(lines) if lines else np.zeros((0, 2)),
        map_offset=map_offset,
        map_scenario=np.zeros(len(lines), dtype=np.int32),
        config={"windows": cfg.as_dict(), "seed": seed},
    )
    return full.subset(np.arange(len(full)))
