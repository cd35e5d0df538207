"""SampleSet: scene windows of one or more scenarios, and its file format (``.npz``, versioned).

A SampleSet stores the trajectory rows once and each window as references into them, so a
10,000-sample scenario stays a few megabytes; ``dense(idx)`` gathers padded arrays on demand.

File schema (format version ``FORMAT_VERSION``), a zip of ``.npy`` arrays readable by
``numpy.load``; every array is little-endian and written with fixed zip timestamps, so the same
SampleSet always gives the same bytes:

=================  =============  ==========================================================
array              dtype, shape   meaning
=================  =============  ==========================================================
meta               uint8 [n]      UTF-8 JSON: format, obs_frames, fut_frames, dt, scenarios,
                                  specs, recordings, config (free-form provenance)
row_xy             float64 [R,2]  positions of all referenced trajectory rows (m)
row_vel            float32 [R,2]  velocities (m/s)
row_heading        float32 [R]    heading (rad, CCW from +x)
sample_scenario    int32 [S]      index into meta.scenarios
sample_recording   int32 [S]      index into meta.recordings
sample_start       int64 [S]      first frame of the window
sample_split       int8 [S]       0 train, 1 val, 2 test
sample_offset      int64 [S+1]    agents of sample i are agent_row[offset[i]:offset[i+1]]
agent_row          int64 [K]      row of the agent's first window frame; frames follow
agent_track        int64 [K]      track id of the agent; the focal agent comes first
map_xy             float64 [P,2]  road/lane polyline points (m)
map_offset         int64 [L+1]    polyline j is map_xy[map_offset[j]:map_offset[j+1]]
map_scenario       int32 [L]      scenario of each polyline
=================  =============  ==========================================================
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scenarios.cache import write_atomic
from scenarios.errors import ScenarioError, shown

FORMAT_VERSION = 1
SPLITS = ("train", "val", "test")
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


@dataclass(frozen=True)
class DenseWindows:
    """Padded arrays of some samples: A is the largest agent count among them, focal first."""

    positions: np.ndarray  # float32 [n, A, T, 2], metres, absolute
    velocities: np.ndarray  # float32 [n, A, T, 2], m/s
    headings: np.ndarray  # float32 [n, A, T], rad CCW from +x
    mask: np.ndarray  # bool [n, A], True where an agent is present
    track_ids: np.ndarray  # int64 [n, A], -1 where padded


@dataclass(eq=False)
class SampleSet:
    """Scene windows (obs + fut frames each) of one or more scenarios; see the module schema."""

    obs_frames: int
    fut_frames: int
    dt: float
    scenarios: tuple[str, ...]
    specs: tuple[str, ...]
    recordings: tuple[str, ...]
    row_xy: np.ndarray
    row_vel: np.ndarray
    row_heading: np.ndarray
    sample_scenario: np.ndarray
    sample_recording: np.ndarray
    sample_start: np.ndarray
    sample_split: np.ndarray
    sample_offset: np.ndarray
    agent_row: np.ndarray
    agent_track: np.ndarray
    map_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    map_offset: np.ndarray = field(default_factory=lambda: np.zeros(1, dtype=np.int64))
    map_scenario: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int32))
    config: dict = field(default_factory=dict)

    ARRAYS = {
        "row_xy": np.float64,
        "row_vel": np.float32,
        "row_heading": np.float32,
        "sample_scenario": np.int32,
        "sample_recording": np.int32,
        "sample_start": np.int64,
        "sample_split": np.int8,
        "sample_offset": np.int64,
        "agent_row": np.int64,
        "agent_track": np.int64,
        "map_xy": np.float64,
        "map_offset": np.int64,
        "map_scenario": np.int32,
    }

    def __post_init__(self) -> None:
        for name, dtype in self.ARRAYS.items():
            setattr(self, name, np.ascontiguousarray(getattr(self, name), dtype=dtype))
        self.scenarios, self.specs = tuple(self.scenarios), tuple(self.specs)
        self.recordings = tuple(self.recordings)
        if len(self.sample_offset) != len(self) + 1:
            raise ScenarioError("sample set: sample_offset must have one entry per sample plus one")

    @property
    def window_frames(self) -> int:
        """Frames per window: observed plus future."""
        return self.obs_frames + self.fut_frames

    def __len__(self) -> int:
        return len(self.sample_start)

    @property
    def agents_per_sample(self) -> np.ndarray:
        """Number of agents of each sample."""
        return np.diff(self.sample_offset)

    def split_indices(self, split: str, scenario: str | None = None) -> np.ndarray:
        """Indices of the samples of one split ('train', 'val', 'test'), optionally one scenario."""
        keep = self.sample_split == SPLITS.index(split)
        if scenario is not None:
            keep &= self.sample_scenario == self.scenarios.index(scenario)
        return np.flatnonzero(keep)

    def dense(self, idx: np.ndarray | None = None) -> DenseWindows:
        """Padded arrays for samples ``idx`` (all samples when None), focal agent at index 0."""
        idx = np.arange(len(self)) if idx is None else np.asarray(idx, dtype=np.int64)
        counts = self.agents_per_sample[idx]
        _n, width, frames = len(idx), int(counts.max(initial=0)), self.window_frames
        slot = np.arange(width)
        mask = slot[None, :] < counts[:, None]
        agent = np.where(mask, self.sample_offset[idx][:, None] + slot[None, :], 0)
        rows = self.agent_row[agent][..., None] + np.arange(frames)
        rows = np.where(mask[..., None], rows, 0)
        zero = ~mask[..., None]
        positions = np.where(zero[..., None], 0.0, self.row_xy[rows]).astype(np.float32)
        velocities = np.where(zero[..., None], 0.0, self.row_vel[rows]).astype(np.float32)
        headings = np.where(zero, 0.0, self.row_heading[rows]).astype(np.float32)
        track_ids = np.where(mask, self.agent_track[agent], -1)
        return DenseWindows(positions, velocities, headings, mask, track_ids)

    def map_lines(self, scenario: str) -> list[np.ndarray]:
        """Road and lane polylines of one scenario, each an (n, 2) array in metres."""
        code = self.scenarios.index(scenario)
        return [
            self.map_xy[self.map_offset[j] : self.map_offset[j + 1]]
            for j in np.flatnonzero(self.map_scenario == code)
        ]

    def subset(self, idx: np.ndarray) -> SampleSet:
        """A SampleSet of samples ``idx`` (in that order), sharing nothing mutable with this one."""
        idx = np.asarray(idx, dtype=np.int64)
        counts = self.agents_per_sample[idx]
        offset = np.concatenate([[0], np.cumsum(counts)])
        agents = np.repeat(self.sample_offset[idx], counts) + (
            np.arange(offset[-1]) - np.repeat(offset[:-1], counts)
        )
        return _pruned(
            self,
            sample_scenario=self.sample_scenario[idx],
            sample_recording=self.sample_recording[idx],
            sample_start=self.sample_start[idx],
            sample_split=self.sample_split[idx],
            sample_offset=offset,
            agent_row=self.agent_row[agents],
            agent_track=self.agent_track[agents],
        )

    @classmethod
    def concat(cls, parts: list[SampleSet]) -> SampleSet:
        """One SampleSet holding the samples of ``parts`` in order (same window lengths)."""
        if not parts:
            raise ScenarioError("cannot concatenate zero sample sets")
        first = parts[0]
        for part in parts[1:]:
            if (part.obs_frames, part.fut_frames, part.dt) != (
                first.obs_frames,
                first.fut_frames,
                first.dt,
            ):
                raise ScenarioError("cannot concatenate sample sets with different windows")
        names = [
            [_qualified(name, spec) for name, spec in zip(p.scenarios, p.specs, strict=False)]
            for p in parts
        ]
        scenarios = list(dict.fromkeys(name for part_names in names for name in part_names))
        specs = [""] * len(scenarios)
        recordings: list[str] = []
        columns: dict[str, list[np.ndarray]] = {name: [] for name in cls.ARRAYS}
        row_base = sample_base = map_base = 0
        for part, part_names in zip(parts, names, strict=True):
            code = np.array([scenarios.index(name) for name in part_names], dtype=np.int32)
            for name, spec in zip(part_names, part.specs, strict=False):
                specs[scenarios.index(name)] = specs[scenarios.index(name)] or spec
            columns["row_xy"].append(part.row_xy)
            columns["row_vel"].append(part.row_vel)
            columns["row_heading"].append(part.row_heading)
            columns["sample_scenario"].append(code[part.sample_scenario])
            columns["sample_recording"].append(part.sample_recording + len(recordings))
            columns["sample_start"].append(part.sample_start)
            columns["sample_split"].append(part.sample_split)
            columns["sample_offset"].append(part.sample_offset[:-1] + sample_base)
            columns["agent_row"].append(part.agent_row + row_base)
            columns["agent_track"].append(part.agent_track)
            columns["map_xy"].append(part.map_xy)
            columns["map_offset"].append(part.map_offset[:-1] + map_base)
            columns["map_scenario"].append(code[part.map_scenario])
            recordings += part.recordings
            row_base += len(part.row_xy)
            sample_base += len(part.agent_row)
            map_base += len(part.map_xy)
        columns["sample_offset"].append(np.array([sample_base]))
        columns["map_offset"].append(np.array([map_base]))
        return cls(
            obs_frames=first.obs_frames,
            fut_frames=first.fut_frames,
            dt=first.dt,
            scenarios=tuple(scenarios),
            specs=tuple(specs),
            recordings=tuple(recordings),
            config=first.config,
            **{name: np.concatenate(values) for name, values in columns.items()},
        )

    def meta(self) -> dict:
        """The JSON metadata stored beside the arrays."""
        return {
            "format": FORMAT_VERSION,
            "obs_frames": self.obs_frames,
            "fut_frames": self.fut_frames,
            "dt": self.dt,
            "scenarios": list(self.scenarios),
            "specs": list(self.specs),
            "recordings": list(self.recordings),
            "config": self.config,
        }

    def to_bytes(self) -> bytes:
        """The file contents: deterministic for equal SampleSets."""
        buffer = io.BytesIO()
        with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED) as archive:
            meta = np.frombuffer(json.dumps(self.meta(), sort_keys=True).encode(), dtype=np.uint8)
            for name, array in [("meta", meta)] + [(n, getattr(self, n)) for n in self.ARRAYS]:
                entry = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
                payload = io.BytesIO()
                np.lib.format.write_array(payload, np.ascontiguousarray(array), allow_pickle=False)
                archive.writestr(entry, payload.getvalue())
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes, where: str) -> SampleSet:
        """Parse file contents; ScenarioError naming ``where`` if corrupt or of another version."""
        try:
            with zipfile.ZipFile(io.BytesIO(data)) as archive:
                if archive.testzip() is not None:
                    raise ValueError("checksum mismatch")
                arrays = {
                    name[: -len(".npy")]: np.lib.format.read_array(
                        io.BytesIO(archive.read(name)), allow_pickle=False
                    )
                    for name in archive.namelist()
                }
            meta = json.loads(arrays.pop("meta").tobytes().decode())
        except (zipfile.BadZipFile, ValueError, KeyError, OSError, EOFError) as exc:
            raise ScenarioError(f"{where}: not a readable sample set ({exc})") from None
        if meta.get("format") != FORMAT_VERSION:
            raise ScenarioError(
                f"{where}: sample set format {meta.get('format')}, this simloop reads "
                f"{FORMAT_VERSION}; regenerate it"
            )
        missing = sorted(set(cls.ARRAYS) - set(arrays))
        if missing:
            raise ScenarioError(f"{where}: sample set lacks arrays {', '.join(missing)}")
        try:
            samples = cls(
                obs_frames=meta["obs_frames"],
                fut_frames=meta["fut_frames"],
                dt=meta["dt"],
                scenarios=meta["scenarios"],
                specs=meta["specs"],
                recordings=meta["recordings"],
                config=meta["config"],
                **{name: arrays[name] for name in cls.ARRAYS},
            )
        except KeyError as exc:
            raise ScenarioError(f"{where}: sample set metadata lacks {exc}") from None
        except (TypeError, ValueError) as exc:
            raise ScenarioError(f"{where}: not a readable sample set ({exc})") from None
        except ScenarioError as exc:
            raise ScenarioError(f"{where}: {exc}") from None
        problem = samples.schema_problem()
        if problem:
            raise ScenarioError(f"{where}: {problem}")
        return samples

    def schema_problem(self) -> str | None:
        """The first way this SampleSet breaks the file schema (shapes, finite values, indices
        in range, monotonic offsets, split codes), as "array NAME: ...", or None."""
        if not (_whole(self.obs_frames) and _whole(self.fut_frames) and self.obs_frames >= 1):
            return f"metadata: obs_frames={self.obs_frames}, fut_frames={self.fut_frames}"
        if not (isinstance(self.dt, int | float) and 0 < self.dt < np.inf):
            return f"metadata: dt={self.dt!r} is not a positive number"
        n_rows, n_agents = len(self.row_xy), len(self.agent_row)
        shapes = {
            "row_xy": (n_rows, 2),
            "row_vel": (n_rows, 2),
            "row_heading": (n_rows,),
            "sample_scenario": (len(self),),
            "sample_recording": (len(self),),
            "sample_split": (len(self),),
            "sample_offset": (len(self) + 1,),
            "agent_row": (n_agents,),
            "agent_track": (n_agents,),
            "map_xy": (len(self.map_xy), 2),
            "map_offset": (len(self.map_scenario) + 1,),
        }
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                return f"array {name}: shape {getattr(self, name).shape}, want {shape}"
        for name in ("row_xy", "row_vel", "row_heading", "map_xy"):
            if not np.isfinite(getattr(self, name)).all():
                return f"array {name}: holds NaN or infinite values"
        ranges = {
            "sample_scenario": len(self.scenarios),
            "sample_recording": len(self.recordings),
            "sample_split": len(SPLITS),
            "map_scenario": len(self.scenarios),
            "agent_row": n_rows - self.window_frames + 1,
        }
        for name, stop in ranges.items():
            values = getattr(self, name)
            if len(values) and (values.min() < 0 or values.max() >= stop):
                return f"array {name}: values outside 0..{stop - 1}"
        for name, total in (("sample_offset", n_agents), ("map_offset", len(self.map_xy))):
            offsets = getattr(self, name)
            if offsets[0] != 0 or offsets[-1] != total or (np.diff(offsets) < 0).any():
                return f"array {name}: not non-decreasing from 0 to {total}"
        return None

    def save(self, path: Path) -> None:
        """Write the file atomically (a temporary file renamed into place)."""
        write_atomic(Path(path), self.to_bytes())

    @classmethod
    def load(cls, path: Path) -> SampleSet:
        """Read a file written by ``save``; ScenarioError naming the file if it is not one."""
        path = Path(path)
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise ScenarioError(f"{shown(path)}: cannot read ({exc.strerror})") from None
        return cls.from_bytes(data, str(path))


def _whole(value: object) -> bool:
    """Whether ``value`` is an int (not a bool)."""
    return isinstance(value, int) and not isinstance(value, bool)


def _pruned(base: SampleSet, **samples: np.ndarray) -> SampleSet:
    """A SampleSet with ``samples`` columns, keeping only the rows and recordings they use."""
    n_rows, first = len(base.row_xy), samples["agent_row"]
    edges = (
        np.bincount(first, minlength=n_rows + 1)
        - np.bincount(first + base.window_frames, minlength=n_rows + base.window_frames + 1)[
            : n_rows + 1
        ]
    )
    rows = np.flatnonzero(np.cumsum(edges)[:n_rows] > 0)
    remap = np.full(len(base.row_xy), -1, dtype=np.int64)
    remap[rows] = np.arange(len(rows))
    used_rec, rec_code = np.unique(samples["sample_recording"], return_inverse=True)
    samples["agent_row"] = remap[samples["agent_row"]]
    samples["sample_recording"] = rec_code.astype(np.int32)
    return SampleSet(
        obs_frames=base.obs_frames,
        fut_frames=base.fut_frames,
        dt=base.dt,
        scenarios=base.scenarios,
        specs=base.specs,
        recordings=tuple(base.recordings[i] for i in used_rec),
        row_xy=base.row_xy[rows],
        row_vel=base.row_vel[rows],
        row_heading=base.row_heading[rows],
        map_xy=base.map_xy,
        map_offset=base.map_offset,
        map_scenario=base.map_scenario,
        config=base.config,
        **samples,
    )


def _qualified(name: str, spec: str) -> str:
    """A scenario's name in a concatenated set: ``source:name`` from its spec, so scenarios of
    the same name from two sources (highway-env's merge, SUMO's) stay apart; as it is when the
    spec names no source or the name has it already."""
    source, colon, _ = spec.partition(":")
    if not colon or name.startswith(f"{source}:"):
        return name
    return f"{source}:{name}"
