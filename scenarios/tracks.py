"""Tracks: a columnar record of one run, recorded or simulated, in one trajectory format."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scenarios.errors import ScenarioError

AGENT_TYPES = ("car", "pedestrian", "bicycle", "truck")
"""Agent type codes: ``Tracks.agent_type`` holds the index into this tuple."""

FLOAT_COLUMNS = ("x", "y", "vx", "vy", "heading", "length", "width")
INT_COLUMNS = ("track_id", "frame")
COLUMNS = (*INT_COLUMNS, *FLOAT_COLUMNS, "agent_type", "ego")
"""Every per-row column of Tracks, in order."""


FRAME_SECONDS = 0.1
"""Seconds per frame of the trajectory format: the 10 Hz of the paper's data and of
INTERACTION. Every source records at this rate by default, and one tick of simloop's online
loop is one frame."""


@dataclass(eq=False)
class Tracks:
    """One run (recorded or simulated) as columns, one row per (track, frame).

    Units: x, y in metres (length and width too); vx, vy in m/s; heading in radians,
    counter-clockwise from +x; frame counts steps of ``dt`` seconds (10 Hz by default).
    Rows are sorted by (track_id, frame) and each (track_id, frame) appears once.
    ``ego`` marks the rows of the vehicle the stream is driven by (all False for recordings).
    ``map_lines`` are road and lane polylines (each an (n, 2) array in metres) for drawing.
    """

    track_id: np.ndarray
    frame: np.ndarray
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    heading: np.ndarray
    length: np.ndarray
    width: np.ndarray
    agent_type: np.ndarray
    scenario: str
    source: str
    recording: str
    dt: float = FRAME_SECONDS
    ego: np.ndarray | None = None
    map_lines: tuple[np.ndarray, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        n = len(self.track_id)
        self.track_id = np.ascontiguousarray(self.track_id, dtype=np.int64)
        self.frame = np.ascontiguousarray(self.frame, dtype=np.int64)
        for name in FLOAT_COLUMNS:
            setattr(self, name, np.ascontiguousarray(getattr(self, name), dtype=np.float64))
        self.agent_type = np.ascontiguousarray(self.agent_type, dtype=np.int8)
        self.ego = (
            np.zeros(n, dtype=bool)
            if self.ego is None
            else np.ascontiguousarray(self.ego, dtype=bool)
        )
        self._validate(n)

    def _validate(self, n: int) -> None:
        where = f"tracks of {self.source}:{self.scenario} ({self.recording})"
        for name in COLUMNS:
            column = getattr(self, name)
            if column.shape != (n,):
                raise ScenarioError(f"{where}: column {name} has shape {column.shape}, want ({n},)")
        if not self.dt > 0:
            raise ScenarioError(f"{where}: dt must be positive, got {self.dt}")
        for name in FLOAT_COLUMNS:
            bad = ~np.isfinite(getattr(self, name))
            if bad.any():
                i = int(np.argmax(bad))
                raise ScenarioError(
                    f"{where}: non-finite {name} at track {self.track_id[i]} frame {self.frame[i]}"
                )
        if n and ((self.agent_type < 0) | (self.agent_type >= len(AGENT_TYPES))).any():
            raise ScenarioError(f"{where}: agent_type codes must index {AGENT_TYPES}")
        if n > 1:
            dtrack = np.diff(self.track_id)
            dframe = np.diff(self.frame)
            order_ok = (dtrack > 0) | ((dtrack == 0) & (dframe > 0))
            if not order_ok.all():
                i = int(np.argmax(~order_ok)) + 1
                raise ScenarioError(
                    f"{where}: rows not sorted by (track, frame) or duplicated at track "
                    f"{self.track_id[i]} frame {self.frame[i]}"
                )

    def __len__(self) -> int:
        return len(self.track_id)

    @property
    def n_tracks(self) -> int:
        """Number of distinct track ids."""
        return int(len(np.unique(self.track_id)))

    @property
    def n_frames(self) -> int:
        """Number of distinct frames with at least one row."""
        return int(len(np.unique(self.frame)))

    def segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Split tracks at frame gaps: (row_start, first_frame, n_frames, track_id) per segment."""
        n = len(self)
        if n == 0:
            empty = np.zeros(0, dtype=np.int64)
            return empty, empty, empty, empty
        new = np.ones(n, dtype=bool)
        new[1:] = (np.diff(self.track_id) != 0) | (np.diff(self.frame) != 1)
        starts = np.flatnonzero(new)
        lengths = np.diff(np.append(starts, n))
        return starts, self.frame[starts], lengths, self.track_id[starts]

    @property
    def track_breaks(self) -> int:
        """Number of places where a track was split because of a frame gap."""
        return len(self.segments()[0]) - self.n_tracks

    @classmethod
    def concat(cls, parts: list[Tracks]) -> Tracks:
        """One Tracks from consecutive chunks of the same run (ids stable across chunks)."""
        if not parts:
            raise ScenarioError("cannot concatenate zero chunks of tracks")
        first = parts[0]
        columns = {name: np.concatenate([getattr(p, name) for p in parts]) for name in COLUMNS}
        order = np.lexsort((columns["frame"], columns["track_id"]))
        columns = {name: values[order] for name, values in columns.items()}
        lines = next((p.map_lines for p in parts if p.map_lines), ())
        return cls(
            **columns,
            scenario=first.scenario,
            source=first.source,
            recording=first.recording,
            dt=first.dt,
            map_lines=lines,
        )

    def mirrored(self) -> Tracks:
        """These tracks reflected across the x axis (y, vy, heading and the map negated): the
        same traffic as it would drive on the other side of the road, a right-hand roundabout
        turning clockwise, a merge joining from the left."""
        columns = {name: getattr(self, name) for name in COLUMNS}
        heading = np.mod(np.pi - self.heading, 2 * np.pi) - np.pi  # -heading in [-pi, pi)
        columns.update(y=-self.y, vy=-self.vy, heading=heading)
        return type(self)(
            **columns,
            scenario=self.scenario,
            source=self.source,
            recording=self.recording,
            dt=self.dt,
            map_lines=tuple(line * np.array([1.0, -1.0]) for line in self.map_lines),
        )

    @classmethod
    def from_rows(cls, rows: dict[str, np.ndarray], **meta) -> Tracks:
        """Tracks from unsorted columns: sorts rows by (track_id, frame) first."""
        order = np.lexsort((rows["frame"], rows["track_id"]))
        return cls(**{name: np.asarray(v)[order] for name, v in rows.items()}, **meta)
