"""The SUMO worker process: one libsumo simulation, stepped in chunks, answered over a pipe.

libsumo holds one simulation per process, so every stream runs its own worker. The worker
steps at ``step_length`` seconds, reads every vehicle with libsumo's plain getters (faster
here than subscriptions), converts front-bumper positions and compass angles to centres and
headings with numpy, and sends one chunk of columns per request.

Protocol (parent -> worker): ``"chunk"`` asks for the next chunk; closing the pipe ends it.
Worker -> parent: ``("ready", lane_shapes)`` once after the warm-up, then ``("chunk", columns)``
per request; ``("fault", text)`` if the simulation raised; ``("fatal", text)`` if libsumo
cannot be imported (a restart would not help).
"""

from __future__ import annotations

import contextlib
import io
import signal
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from scenarios.tracks import AGENT_TYPES

AGENT_CAR = AGENT_TYPES.index("car")


@dataclass(frozen=True)
class RunRequest:
    """Everything one SUMO run needs: input files, seed, stepping and where its ids start."""

    net_file: str
    additional_files: tuple[str, ...]
    route_files: tuple[str, ...]
    seed: int
    step_length_s: float
    warmup_steps: int
    chunk_frames: int
    first_frame: int
    first_track_id: int
    sumo_options: tuple[str, ...]
    agent_codes: tuple[tuple[str, int], ...]


def sumo_command(request: RunRequest) -> list[str]:
    """The libsumo.start argument list for ``request`` (deterministic given its seed)."""
    return [
        "sumo",
        "--net-file",
        request.net_file,
        "--additional-files",
        ",".join(request.additional_files),
        "--route-files",
        ",".join(request.route_files),
        "--step-length",
        repr(request.step_length_s),
        "--seed",
        str(request.seed),
        "--no-step-log",
        "true",
        "--no-warnings",
        "true",
        "--duration-log.disable",
        "true",
        "--xml-validation",
        "never",
        *request.sumo_options,
    ]


def import_libsumo() -> Any:
    """The libsumo module, imported without its pyarrow version chatter on stdout."""
    with contextlib.redirect_stdout(io.StringIO()):
        import libsumo
    return libsumo


def lane_shapes(libsumo: Any) -> tuple[np.ndarray, ...]:
    """Centre lines of all non-internal lanes of the loaded network, (n, 2) arrays in metres."""
    lanes = sorted(lane for lane in libsumo.lane.getIDList() if not lane.startswith(":"))
    return tuple(np.asarray(libsumo.lane.getShape(lane), dtype=np.float64) for lane in lanes)


class TrackRegistry(dict):
    """SUMO vehicle id -> track id, handing out the next integer on first sight.

    Also records each track's length, width (m) and agent type code from its vehicle type.
    """

    def __init__(self, libsumo: Any, first_track_id: int, agent_codes: dict[str, int]) -> None:
        super().__init__()
        self._libsumo = libsumo
        self._agent_codes = agent_codes
        self._types: dict[str, tuple[float, float, int]] = {}
        self.first_track_id = first_track_id
        self.bodies: list[tuple[float, float, int]] = []

    def __missing__(self, vehicle_id: str) -> int:
        type_id = self._libsumo.vehicle.getTypeID(vehicle_id)
        if type_id not in self._types:
            types = self._libsumo.vehicletype
            self._types[type_id] = (
                types.getLength(type_id),
                types.getWidth(type_id),
                self._agent_codes.get(type_id, AGENT_CAR),
            )
        track_id = self.first_track_id + len(self.bodies)
        self.bodies.append(self._types[type_id])
        self[vehicle_id] = track_id
        return track_id


class ChunkReader:
    """Steps the running simulation and returns chunks of vehicle rows as numpy columns."""

    def __init__(self, libsumo: Any, request: RunRequest) -> None:
        self._libsumo = libsumo
        self._chunk_frames = request.chunk_frames
        self._next_frame = request.first_frame
        self._tracks = TrackRegistry(libsumo, request.first_track_id, dict(request.agent_codes))
        self._ego = -1

    def read_chunk(self) -> dict[str, np.ndarray]:
        """The next ``chunk_frames`` steps as columns sorted by (track_id, frame); SI units."""
        libsumo = self._libsumo
        step = libsumo.simulationStep
        vehicle_ids = libsumo.vehicle.getIDList
        position, angle, speed = (
            libsumo.vehicle.getPosition,
            libsumo.vehicle.getAngle,
            libsumo.vehicle.getSpeed,
        )
        tracks = self._tracks
        n = self._chunk_frames
        track_ids: list[int] = []
        fronts: list[tuple[float, float]] = []
        angles: list[float] = []
        speeds: list[float] = []
        counts = np.empty(n, dtype=np.int64)
        ego_per_frame = np.empty(n, dtype=np.int64)
        for k in range(n):
            step()
            ids = vehicle_ids()
            frame_tracks = [tracks[v] for v in ids]
            if self._ego not in frame_tracks:
                self._ego = min(frame_tracks, default=-1)
            track_ids.extend(frame_tracks)
            fronts.extend(map(position, ids))
            angles.extend(map(angle, ids))
            speeds.extend(map(speed, ids))
            counts[k] = len(ids)
            ego_per_frame[k] = self._ego
        frames = np.repeat(np.arange(self._next_frame, self._next_frame + n), counts)
        self._next_frame += n
        return vehicle_columns(
            np.asarray(track_ids, dtype=np.int64),
            frames,
            np.asarray(fronts, dtype=np.float64).reshape(-1, 2),
            np.asarray(angles, dtype=np.float64),
            np.asarray(speeds, dtype=np.float64),
            np.asarray(tracks.bodies, dtype=np.float64).reshape(-1, 3),
            tracks.first_track_id,
            np.repeat(ego_per_frame, counts),
        )


def vehicle_columns(
    track_id: np.ndarray,
    frame: np.ndarray,
    front: np.ndarray,
    angle_deg: np.ndarray,
    speed: np.ndarray,
    bodies: np.ndarray,
    first_track_id: int,
    ego_track: np.ndarray,
) -> dict[str, np.ndarray]:
    """Tracks columns from SUMO readings, sorted by (track_id, frame).

    ``front`` is SUMO's front-bumper position (m), ``angle_deg`` its compass angle (degrees
    clockwise from north); the result holds centres (front - heading * length / 2), headings in
    radians counter-clockwise from +x in [-pi, pi), and velocity components in m/s.
    ``bodies`` rows are (length, width, agent code) per track from ``first_track_id`` on.
    """
    heading = np.mod(np.radians(90.0 - angle_deg) + np.pi, 2 * np.pi) - np.pi
    cos, sin = np.cos(heading), np.sin(heading)
    body = bodies[track_id - first_track_id]
    half_length = 0.5 * body[:, 0]
    order = np.lexsort((frame, track_id))
    columns = {
        "track_id": track_id,
        "frame": frame,
        "x": front[:, 0] - cos * half_length,
        "y": front[:, 1] - sin * half_length,
        "vx": speed * cos,
        "vy": speed * sin,
        "heading": heading,
        "length": body[:, 0],
        "width": body[:, 1],
        "agent_type": body[:, 2].astype(np.int8),
        "ego": track_id == ego_track,
    }
    return {name: values[order] for name, values in columns.items()}


def serve(conn: Connection, request: RunRequest) -> None:
    """Worker entry: run one SUMO simulation, answering chunk requests until the pipe closes.
    Ctrl-C and SIGHUP, which reach the whole process group, are the parent's to answer; SIGTERM
    ends the worker (the parent stops it so), even where the parent ignores it (a job worker)."""
    for signum in (signal.SIGINT, signal.SIGHUP):
        signal.signal(signum, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        libsumo = import_libsumo()
    except ImportError as error:
        conn.send(
            ("fatal", f"libsumo cannot be imported in the SUMO worker: {error} (install libsumo)")
        )
        return
    try:
        libsumo.start(sumo_command(request))
        reader = ChunkReader(libsumo, request)
        for _ in range(request.warmup_steps):
            libsumo.simulationStep()
        conn.send(("ready", lane_shapes(libsumo)))
        while conn.recv() == "chunk":
            conn.send(("chunk", reader.read_chunk()))
    except (EOFError, BrokenPipeError):
        return
    except Exception as error:  # any failure of the run is reported; the parent restarts it
        with contextlib.suppress(OSError):
            conn.send(("fault", f"{type(error).__name__}: {error}".splitlines()[0]))
