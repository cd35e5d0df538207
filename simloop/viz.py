"""Rerun visualisation of the online loop: entities, a default blueprint and a fault-tolerant sink.

Entity contract (the blueprint and the tests rely on it; units are metres and seconds):

- ``world/map``: LineStrips2D, the road and lane polylines of the scenario in force, logged
  on the tick its first frame arrives (empty for a scenario without a map), so scrubbing to
  any tick shows that tick's roads; the scenario name rides along.
- ``world/agents/<track_id>``: the agent's footprint (LineStrips2D, a length x width
  rectangle turned by the heading: Rerun 0.41's Boxes2D cannot turn) and a Points2D anchor
  just above it that carries the label (the track id), so the label does not cover the car.
- ``world/agents/<track_id>/history``: the observed path (the frames the predictor saw).
- ``world/agents/<track_id>/prediction``: the mean predicted path.
- ``world/agents/<track_id>/prediction/uncertainty``: closed 1-sigma ellipses of the predicted
  Gaussian at a few horizons (1, 2, 3, 4 s by default), drawn as polylines because
  Ellipses2D cannot turn and the predicted Gaussian is correlated (rho).
- ``world/agents/<track_id>/ground_truth``: the actual future, on the tick the prediction was
  made, once it is known (an empty placeholder until then).
- ``world/cv/<track_id>``: the constant-velocity path of the same prediction. Hidden in the
  default blueprint (one click on ``world/cv`` shows them all): Rerun 0.41's view queries
  have no wildcard inside a path, so a ``cv`` child of every agent could not be hidden.
- An agent that leaves is cleared (recursive ``Clear`` of both its entities) on the first
  tick it is missing; an agent without a prediction at a tick gets empty paths there, so no
  stale path stays on screen.
- ``legend``: one short line per class, labelled, in its own view. Every entity above has a
  class id (ego, agent, history, prediction, uncertainty, truth, CV, map) whose colour and
  name come from the annotation context at ``/``.
- ``metrics/<name>``: Scalars, e.g. ``metrics/online_ade/<scenario>``, ``metrics/loss``.
- ``events``: TextLog: scenario changes and memory allocations (a WARN when the divergence
  fell back to an equal split, with the reason).

Orientation: world y points up, Rerun's 2-D view points y down, and 2-D views ignore view
coordinates; so every position is logged with y negated (``screen_xy``), which shows north
up and keeps a counter-clockwise roundabout counter-clockwise. A selected point's y reads
negated.

Timelines: ``tick`` (sequence) and ``sim_time`` (duration, seconds). The per-agent entities
of ``batch_ticks`` ticks go out in one ``send_record_batch`` (``simloop.agent_columns``), never
one log call per agent, so a live viewer lags by that many ticks. Inputs that are paths take
NaN-padded arrays ``[n, T, 2]``: the non-finite points of a path are left out.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import ipaddress
import os
import socket
import sys
import threading
import time
import types
import urllib.parse
import uuid
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pyarrow as pa

from scenarios.tracks import FRAME_SECONDS
from simloop import agent_columns as columns
from simloop.errors import SimloopError


def _lazy_module(name: str) -> types.ModuleType:
    """The module ``name``, imported on the first use of one of its attributes (the recipe of
    ``importlib.util.LazyLoader``): a command that logs nothing does not pay rerun's 0.6 s."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    if spec is None or spec.loader is None:
        raise ModuleNotFoundError(f"no module named {name!r}", name=name)
    spec.loader = importlib.util.LazyLoader(spec.loader)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


rr = _lazy_module("rerun")

MODES = ("off", "save", "spawn", "connect", "serve")
"""off: nothing; save: DIR/recording.rrd; spawn: a native viewer (falls back to save without a
display); connect: a running viewer at a gRPC URL; serve: a gRPC server plus the web viewer."""

RECORDING_FILE = "recording.rrd"
LEGEND_LINE = (4.0, 10.0)
"""Legend: each class's line length and the spacing of the lines, side by side (world units
of the legend view, which fits them all)."""
RGB = tuple[int, int, int]


@dataclass(frozen=True)
class VizStyle:
    """Colours (RGB) and line or point radii (metres) of the entities."""

    ego_color: RGB = (230, 57, 70)
    agent_color: RGB = (69, 123, 157)
    map_color: RGB = (150, 150, 150)
    history_color: RGB = (120, 160, 190)
    prediction_color: RGB = (244, 162, 97)
    uncertainty_color: RGB = (244, 200, 140)
    ground_truth_color: RGB = (42, 157, 143)
    cv_color: RGB = (155, 89, 182)
    map_radius: float = 0.1
    path_radius: float = 0.12
    outline_radius: float = 0.08
    anchor_radius: float = 0.05
    label_gap: float = 2.0
    """Label anchor: this far beyond the agent's bounding circle, straight up on screen."""

    def classes(self) -> tuple[tuple[int, str, RGB], ...]:
        """(class id, name, colour) of each kind of thing drawn: the annotation context."""
        return (
            (columns.EGO, "ego", self.ego_color),
            (columns.AGENT, "agent", self.agent_color),
            (columns.HISTORY, "history", self.history_color),
            (columns.PREDICTION, "prediction", self.prediction_color),
            (columns.UNCERTAINTY, "1-sigma", self.uncertainty_color),
            (columns.GROUND_TRUTH, "truth", self.ground_truth_color),
            (columns.CV, "CV", self.cv_color),
            (columns.MAP, "map", self.map_color),
        )


@dataclass(frozen=True)
class VizConfig:
    """Where the recording goes, how it is identified, and what the uncertainty looks like."""

    mode: str = "off"
    out_dir: Path = Path(".")
    """Every mode but off writes ``out_dir / recording.rrd``; spawn, connect and serve stream
    live beside it."""
    connect_url: str = "rerun+http://127.0.0.1:9876/proxy"
    """connect: the viewer's URL (a viewer started with ``rerun`` listens here). With no viewer
    there, opening waits about 5 s and the first flush disables the sink."""
    grpc_port: int = 9876
    """spawn: the viewer's port; serve: the gRPC server's port."""
    bind: str = "127.0.0.1"
    """serve: the IPv4 address the gRPC server listens on (127.0.0.1: this machine only;
    0.0.0.0 or empty: every interface)."""
    web_port: int = 9090
    """serve: the port of the web viewer."""
    open_browser: bool = False
    """serve: open the web viewer in the default browser."""
    keep_serving: bool = False
    """serve: ``close`` leaves the server and viewer up; ``serve_until_interrupted`` ends them
    on Ctrl-C."""
    server_memory_limit: str = "1GiB"
    """serve: data the gRPC server keeps for late viewers (static data is never dropped)."""
    application_id: str = "simloop"
    seed: int = 0
    """The recording id is derived from (application_id, seed): same run, same id."""
    recording_name: str | None = None
    log_wall_time: bool = False
    """Also stamp rows with the wall clock (rerun's log_time); off keeps runs reproducible."""
    horizons_s: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0)
    """Horizons of the 1-sigma ellipses, seconds after the last observed frame."""
    ellipse_vertices: int = 24
    ego_view_half_width: float = 60.0
    """Metres either side of the ego in the view that follows it (half that above and below)."""
    batch_ticks: int = 20
    """Ticks of per-agent entities sent together; a live viewer lags by this many ticks."""
    flush_every_ticks: int = 100
    """Flush the stream every this many ``log_tick`` calls; a stalled sink shows up here."""
    flush_timeout_s: float = 3.0
    """A flush that takes longer than this counts as a failure of the sink."""
    write_footer: bool = True
    """save: write the chunk manifest at close (random access for readers)."""
    metric_groups: tuple[str, ...] = (
        "online_ade",
        "holdout_ade",
        "cv_gate",
        "loss",
        "memory",
        "weighted_ckld",
        "projections",
    )
    """One time-series view per group, ``metrics/<group>``, in the default blueprint."""
    baselines: tuple[tuple[str, tuple[str, ...]], ...] = (
        ("online_ade", ("online_cv_ade", "online_gated_ade")),
        ("holdout_ade", ("holdout_cv_ade",)),
    )
    """(group, companion groups): constant velocity's series (and, online, what the CV gate
    delivered) share the group's view."""
    style: VizStyle = field(default_factory=VizStyle)

    def __post_init__(self) -> None:
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        if self.mode not in MODES:
            raise SimloopError(f"viz mode {self.mode!r}: want one of {', '.join(MODES)}")
        if self.bind:
            try:
                ipaddress.IPv4Address(self.bind)
            except ValueError:
                raise SimloopError(
                    f"--rerun-bind {self.bind!r}: want an IPv4 address (127.0.0.1: this "
                    "machine only; 0.0.0.0: every interface)"
                ) from None
        for name in ("grpc_port", "web_port"):
            port = getattr(self, name)
            if not 0 < port < 65536:
                raise SimloopError(f"viz {name} {port}: want a port in 1..65535")
        if not self.horizons_s or min(self.horizons_s) <= 0:
            raise SimloopError(f"viz horizons_s {self.horizons_s}: want positive seconds")
        if not self.ego_view_half_width > 0:
            raise SimloopError(f"viz ego_view_half_width {self.ego_view_half_width}: want > 0")
        if self.ellipse_vertices < 3:
            raise SimloopError(f"viz ellipse_vertices {self.ellipse_vertices}: want at least 3")
        if self.batch_ticks < 1:
            raise SimloopError(f"viz batch_ticks {self.batch_ticks}: want >= 1")
        if self.flush_every_ticks < 1:
            raise SimloopError(f"viz flush_every_ticks {self.flush_every_ticks}: want >= 1")
        if not self.flush_timeout_s > 0:
            raise SimloopError(f"viz flush_timeout_s {self.flush_timeout_s}: want positive")


def _float_array(name: str, value: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` as a float64 array whose shape matches ``shape`` (None: any length)."""
    array = np.asarray(value, dtype=np.float64)
    _check_shape(name, array, shape)
    return array


def _check_shape(name: str, array: np.ndarray, shape: tuple[int | None, ...]) -> None:
    """Raise SimloopError unless ``array.shape`` matches ``shape`` (None: any length)."""
    fits = array.ndim == len(shape) and all(
        want is None or got == want for got, want in zip(array.shape, shape, strict=True)
    )
    if not fits:
        wanted = "[" + ", ".join("*" if n is None else str(n) for n in shape) + "]"
        raise SimloopError(f"viz input {name}: shape {array.shape}, want {wanted}")


@dataclass(eq=False)
class AgentsFrame:
    """The agents at one tick: ids, centres [n, 2] m, headings [n] rad CCW from +x, sizes [n] m."""

    track_ids: np.ndarray
    positions: np.ndarray
    headings: np.ndarray
    lengths: np.ndarray
    widths: np.ndarray
    is_ego: np.ndarray

    def __post_init__(self) -> None:
        self.track_ids = np.asarray(self.track_ids, dtype=np.int64)
        _check_shape("AgentsFrame.track_ids", self.track_ids, (None,))
        n = len(self.track_ids)
        self.positions = _float_array("AgentsFrame.positions", self.positions, (n, 2))
        self.headings = _float_array("AgentsFrame.headings", self.headings, (n,))
        self.lengths = _float_array("AgentsFrame.lengths", self.lengths, (n,))
        self.widths = _float_array("AgentsFrame.widths", self.widths, (n,))
        self.is_ego = np.asarray(self.is_ego, dtype=bool)
        _check_shape("AgentsFrame.is_ego", self.is_ego, (n,))


@dataclass(eq=False)
class PredictionsFrame:
    """Predicted Gaussians: means [m, Tf, 2] m, std devs [m, Tf, 2] m, correlation [m, Tf];
    the constant-velocity paths [m, Tf, 2] m of the same agents."""

    track_ids: np.ndarray
    mean: np.ndarray
    sigma: np.ndarray
    rho: np.ndarray | None = None
    """None means uncorrelated (axis-aligned ellipses)."""
    cv: np.ndarray | None = None
    """None: no constant-velocity paths."""

    def __post_init__(self) -> None:
        self.track_ids = np.asarray(self.track_ids, dtype=np.int64)
        _check_shape("PredictionsFrame.track_ids", self.track_ids, (None,))
        m = len(self.track_ids)
        self.mean = _float_array("PredictionsFrame.mean", self.mean, (m, None, 2))
        frames = self.mean.shape[1]
        self.sigma = _float_array("PredictionsFrame.sigma", self.sigma, (m, frames, 2))
        self.rho = (
            np.zeros((m, frames))
            if self.rho is None
            else _float_array("PredictionsFrame.rho", self.rho, (m, frames))
        )
        if self.cv is not None:
            self.cv = _float_array("PredictionsFrame.cv", self.cv, (m, frames, 2))


def recording_id_for(application_id: str, seed: int) -> str:
    """The recording id (a UUID string) of a run: the same (application id, seed), the same id."""
    return str(uuid.uuid5(uuid.NAMESPACE_URL, f"simloop/{application_id}/{seed}"))


def _served_host(config: VizConfig) -> str:
    """The host a browser on this machine reaches the served run at."""
    return "127.0.0.1" if config.bind in ("0.0.0.0", "") else config.bind


def grpc_url(config: VizConfig) -> str:
    """serve: the URL of the gRPC server the run streams to."""
    return f"rerun+http://{_served_host(config)}:{config.grpc_port}/proxy"


def viewer_url(config: VizConfig) -> str:
    """serve: the address of the web viewer showing the run live."""
    quoted = urllib.parse.quote(grpc_url(config), safe="")
    return f"http://{_served_host(config)}:{config.web_port}/?url={quoted}"


def taken_ports(config: VizConfig) -> list[str]:
    """serve: which of its two ports (``--rerun-port``, ``--rerun-web-port``) another program
    holds, as option-naming texts; empty when both are free or the mode is not serve."""
    if config.mode != "serve":
        return []
    taken = []
    for option, host, port in (
        ("--rerun-port", config.bind, config.grpc_port),
        ("--rerun-web-port", "0.0.0.0", config.web_port),
    ):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
            try:
                probe.bind((host, port))
            except OSError:
                taken.append(f"{option} {port}: {host}:{port} is in use")
    return taken


def has_display(environ: Mapping[str, str] | None = None) -> bool:
    """True where a viewer window can open: DISPLAY or WAYLAND_DISPLAY set, or macOS/Windows."""
    if sys.platform in ("darwin", "win32"):
        return True
    env = os.environ if environ is None else environ
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


VIEW_NAMES = {
    "online_ade": "online_ade (and CV, gated)",
    "holdout_ade": "holdout_ade (and CV)",
    "cv_gate": "cv_gate (CV's share)",
}
"""Titles of the default blueprint's metric views where the group's name alone says too little."""


def default_blueprint(config: VizConfig) -> rr.blueprint.Blueprint:
    """The default layout: two 2-D tabs, the view that follows the ego (``world`` translated by
    minus the ego's position, ``ego_view_half_width`` either side) and the whole ``map``, both
    with ``world/cv`` hidden, above the legend; beside them a column of ``metrics`` time series
    and the events."""
    baselines = dict(config.baselines)
    series = [
        rr.blueprint.TimeSeriesView(
            origin="metrics",
            contents=[f"metrics/{name}/**" for name in (group, *baselines.get(group, ()))],
            name=VIEW_NAMES.get(group, group),
        )
        for group in config.metric_groups
    ]
    hide_cv = {"world/cv": rr.blueprint.EntityBehavior(visible=False)}
    half = config.ego_view_half_width
    ego = rr.blueprint.Spatial2DView(
        origin="/",
        contents=["+ /world/**"],
        name="around the ego",
        overrides=hide_cv,
        visual_bounds=rr.blueprint.VisualBounds2D(
            x_range=[-half, half], y_range=[-half / 2, half / 2]
        ),
    )
    world = rr.blueprint.Spatial2DView(origin="world", name="map", overrides=hide_cv)
    legend = rr.blueprint.Spatial2DView(
        origin="legend",
        name="legend",
        visual_bounds=rr.blueprint.VisualBounds2D(
            x_range=[-3.0, LEGEND_LINE[1] * len(config.style.classes())], y_range=[-2.0, 2.0]
        ),
    )
    return rr.blueprint.Blueprint(
        rr.blueprint.Horizontal(
            rr.blueprint.Vertical(
                rr.blueprint.Tabs(ego, world, active_tab=0), legend, row_shares=[9, 1]
            ),
            rr.blueprint.Vertical(
                *series, rr.blueprint.TextLogView(origin="events", name="events")
            ),
            column_shares=[3, 2],
        ),
        rr.blueprint.TimePanel(timeline="tick"),
    )


def footprint_outlines(
    positions: np.ndarray, headings: np.ndarray, lengths: np.ndarray, widths: np.ndarray
) -> np.ndarray:
    """Closed outlines [n, 5, 2] (metres) of length x width rectangles turned by heading."""
    corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1], [1, 1]], dtype=np.float64) / 2
    local = corners[None] * np.stack([lengths, widths], axis=-1)[:, None, :]
    cos, sin = np.cos(headings)[:, None], np.sin(headings)[:, None]
    x = cos * local[..., 0] - sin * local[..., 1]
    y = sin * local[..., 0] + cos * local[..., 1]
    return np.stack([x, y], axis=-1) + positions[:, None, :]


def sigma_ellipses(
    mean: np.ndarray, sigma: np.ndarray, rho: np.ndarray, vertices: int
) -> np.ndarray:
    """Closed 1-sigma ellipses [..., vertices + 1, 2] (metres) of bivariate Gaussians.

    The image of the unit circle under the Cholesky factor of the covariance: the points at
    Mahalanobis distance 1 from the mean.
    """
    angle = np.linspace(0.0, 2.0 * np.pi, vertices + 1)
    cos, sin = np.cos(angle), np.sin(angle)
    sx, sy, r = sigma[..., 0, None], sigma[..., 1, None], np.clip(rho, -1.0, 1.0)[..., None]
    x = sx * cos
    y = sy * (r * cos + np.sqrt(1.0 - r * r) * sin)
    return np.stack([x, y], axis=-1) + mean[..., None, :]


def screen_xy(points: np.ndarray) -> np.ndarray:
    """World positions [..., 2] (metres, y up) as logged: float32 with y negated, so that
    Rerun's y-down 2-D view shows them y up."""
    screen = np.array(points, dtype=np.float32)
    screen[..., 1] *= -1.0
    return screen


def polyline_strips(lines: Sequence[np.ndarray]) -> pa.ListArray:
    """Line strips (screen axes, ``screen_xy``) from polylines, each (k, 2) metres."""
    counts = np.array([len(line) for line in lines], dtype=np.int64)
    points = [np.asarray(line, dtype=np.float64).reshape(-1, 2) for line in lines]
    flat = screen_xy(np.concatenate([np.zeros((0, 2)), *points])).reshape(-1)
    values = pa.FixedSizeListArray.from_arrays(pa.array(flat), type=columns.VEC2)
    return pa.ListArray.from_arrays(
        pa.array(columns.list_offsets(counts)), values, type=columns.STRIP
    )


_Method = TypeVar("_Method", bound=Callable[..., None])


def _guarded(method: _Method, name: str | None = None) -> _Method:
    """Run a sink method only while the sink is live; time it; a rerun or OS fault disables it
    (the warning names the method, or ``name``)."""
    where = name or method.__name__

    @functools.wraps(method)
    def guarded(self: RerunSink, *args: Any, **kwargs: Any) -> None:
        if self._stream is None:
            return
        started = time.perf_counter()
        try:
            with rr.error_utils.catch_and_log_exceptions(
                context=f"simloop.viz.{where}", strict=True
            ):
                method(self, *args, **kwargs)
        except SimloopError:
            raise
        except Exception as exc:
            self._disable(where, exc, self._stream)
        finally:
            self.seconds += time.perf_counter() - started

    return guarded  # type: ignore[return-value]


class RerunSink:
    """Logs the online loop to Rerun; after any fault of rerun or the disk it warns once and idles.

    ``mode`` is the mode in effect (spawn may fall back to save), ``path`` the .rrd written in
    save mode, ``url`` the gRPC URL in connect/serve mode (``viewer_url`` the web viewer's),
    ``failures`` the faults met (0 or 1) and ``seconds`` the wall time spent inside the sink.
    """

    def __init__(self, config: VizConfig, warn: Callable[[str], None] | None = None) -> None:
        self.config = config
        self.mode = config.mode
        self.path: Path | None = None
        self.url: str | None = None
        self.viewer_url: str | None = None
        self.failures = 0
        self._release: threading.Thread | None = None
        self.seconds = 0.0
        self._warn = warn or _warn_runtime
        self._stream: rr.RecordingStream | None = None
        self._held: rr.RecordingStream | None = None
        self._time: tuple[int, float] | None = None
        self._ticks_since_flush = 0
        style = config.style
        self._agents = columns.AgentColumns(
            columns.AgentLooks(style.path_radius, style.outline_radius, style.anchor_radius)
        )
        if config.mode == "off":
            return
        started = time.perf_counter()
        stream = None
        try:
            with rr.error_utils.catch_and_log_exceptions(context="simloop.viz.open", strict=True):
                stream = rr.RecordingStream(
                    config.application_id,
                    recording_id=recording_id_for(config.application_id, config.seed),
                )
                stream.set_log_time_enabled(config.log_wall_time)
                if config.recording_name is not None:
                    stream.send_recording_name(config.recording_name)
                self._open(stream, default_blueprint(config))
                _log_classes(stream, config.style)
            self._stream = stream
        except Exception as exc:
            self._disable("open", exc, stream)
        finally:
            self.seconds += time.perf_counter() - started

    @property
    def enabled(self) -> bool:
        """True while the sink records (not off, not closed, no fault met)."""
        return self._stream is not None

    def _open(self, stream: rr.RecordingStream, blueprint: rr.blueprint.Blueprint) -> None:
        """Attach the stream to the sink of ``self.mode``."""
        config = self.config
        if self.mode == "spawn":
            if not has_display():
                self._warn("rerun spawn: no display (DISPLAY/WAYLAND_DISPLAY); saving instead")
                self.mode = "save"
            else:
                try:
                    stream.spawn(port=config.grpc_port, connect=False)
                    self.url = f"rerun+http://127.0.0.1:{config.grpc_port}/proxy"
                except Exception as exc:
                    self._warn(f"rerun spawn: the viewer did not start ({exc}); saving instead")
                    self.mode = "save"
        config.out_dir.mkdir(parents=True, exist_ok=True)
        self.path = config.out_dir / RECORDING_FILE
        if self.mode == "save":
            stream.save(self.path, default_blueprint=blueprint, write_footer=config.write_footer)
            return
        file_sink = rr.FileSink(self.path, write_footer=config.write_footer)
        if self.mode == "spawn":
            stream.set_sinks(rr.GrpcSink(self.url), file_sink, default_blueprint=blueprint)
        elif self.mode == "connect":
            stream.set_sinks(
                rr.GrpcSink(config.connect_url), file_sink, default_blueprint=blueprint
            )
            self.url = config.connect_url
        elif self.mode == "serve":
            server = rr.GrpcServerSink(
                config.bind, config.grpc_port, server_memory_limit=config.server_memory_limit
            )
            stream.set_sinks(server, file_sink, default_blueprint=blueprint)
            self.url = grpc_url(config)
            rr.serve_web_viewer(
                web_port=config.web_port, open_browser=config.open_browser, connect_to=self.url
            )
            self.viewer_url = viewer_url(config)

    def _disable(self, where: str, exc: Exception, stream: rr.RecordingStream | None) -> None:
        """Count the fault, let the stream go (later calls are no-ops) and warn once.

        After a fault rerun's file writer may hang, and then so does every disconnect of its
        stream, rerun's exit hook included: the stream is disconnected on a daemon thread (which
        holds it, so no destructor blocks this thread) and the exit hook is unregistered.
        """
        self.failures += 1
        self._stream = None
        if stream is not None:
            rr.unregister_shutdown()
            self._release = threading.Thread(
                target=_disconnect_quietly, args=(stream,), name="rerun-release", daemon=True
            )
            self._release.start()
        self._warn(
            f"rerun sink ({self.mode}) off after {type(exc).__name__} in {where}: {exc}; "
            "the run goes on without visualisation"
        )

    def _at(self, tick: int, sim_time: float) -> rr.RecordingStream:
        """The stream with its time set to (tick, sim_time seconds)."""
        stream = self._stream
        assert stream is not None
        if self._time != (tick, sim_time):
            stream.set_time("tick", sequence=tick)
            stream.set_time("sim_time", duration=sim_time)
            self._time = (tick, sim_time)
        return stream

    @_guarded
    def log_map(
        self, tick: int, sim_time: float, scenario: str, lines: Sequence[np.ndarray]
    ) -> None:
        """Log the road and lane polylines (each (k, 2) metres) of the scenario that starts at
        ``tick`` as ``world/map``; no lines clear the previous scenario's map.

        The scenario name rides along as an ``AnyValues`` field, shown on selecting the map.
        """
        stream = self._at(tick, sim_time)
        stream.log(
            "world/map",
            rr.LineStrips2D(
                polyline_strips(lines),
                class_ids=columns.MAP,
                radii=self.config.style.map_radius,
                show_labels=False,
            ),
            rr.AnyValues(scenario=scenario),
        )

    @_guarded
    def log_tick(
        self,
        tick: int,
        sim_time: float,
        agents: AgentsFrame,
        history: np.ndarray | None = None,
        predictions: PredictionsFrame | None = None,
    ) -> None:
        """Log one tick: the agents, their observed paths [n, Th, 2] (NaN-padded, in the order
        of ``agents``) and the predictions of some of them.

        Every live agent gets every path entity at every tick (empty where there is nothing),
        so the viewer never shows a stale prediction. The tick is held and sent with the next
        ``batch_ticks - 1`` ticks (or at ``close``).
        """
        style = self.config.style
        n = len(agents.track_ids)
        outlines = footprint_outlines(
            agents.positions, agents.headings, agents.lengths, agents.widths
        )
        lift = np.hypot(agents.lengths, agents.widths) / 2 + style.label_gap
        anchors = agents.positions + np.stack([np.zeros(n), lift], axis=1)
        paths: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        if history is not None:
            observed = _float_array("history", history, (n, None, 2))
            paths["history"] = (agents.track_ids, screen_xy(observed[:, None]))
        if predictions is not None:
            ids = predictions.track_ids
            if not np.isin(ids, agents.track_ids).all():
                strangers = sorted(set(ids.tolist()) - set(agents.track_ids.tolist()))
                raise SimloopError(f"viz predictions: track ids {strangers} are not agents")
            mean, ellipses = self._prediction_geometry(predictions)
            paths["prediction"] = (ids, screen_xy(mean[:, None]))
            paths["prediction/uncertainty"] = (ids, screen_xy(ellipses))
            if predictions.cv is not None:
                paths["cv"] = (ids, screen_xy(predictions.cv[:, None]))
        self._agents.add_tick(
            tick,
            sim_time,
            agents.track_ids,
            agents.is_ego,
            screen_xy(agents.positions),
            screen_xy(outlines),
            screen_xy(anchors),
            paths,
        )
        if len(self._agents) >= self.config.batch_ticks:
            self._send_agents()
        self._ticks_since_flush += 1
        if self._ticks_since_flush >= self.config.flush_every_ticks:
            self._ticks_since_flush = 0
            self._stream.flush(timeout_sec=self.config.flush_timeout_s)

    def _send_agents(self) -> None:
        """Send the held per-agent rows: the new entities' static columns, the transform that
        follows the ego, and the ticks."""
        static, ticks, follow = self._agents.take()
        if static is not None:
            rr.send_record_batch(static, recording=self._stream, index=None)
        for batch in (follow, ticks):  # the ego's transform first: a live view never lags it
            if batch is not None:
                rr.send_record_batch(batch, recording=self._stream, index=["tick", "sim_time"])

    def _prediction_geometry(self, predictions: PredictionsFrame) -> tuple[np.ndarray, np.ndarray]:
        """Mean paths [m, Tf, 2] and 1-sigma ellipses [m, horizons, vertices + 1, 2], metres."""
        vertices = self.config.ellipse_vertices
        frames = predictions.mean.shape[1]
        steps = np.rint(np.asarray(self.config.horizons_s) / FRAME_SECONDS).astype(int)
        index = np.unique(steps[(steps >= 1) & (steps <= frames)]) - 1
        ellipses = sigma_ellipses(
            predictions.mean[:, index],
            predictions.sigma[:, index],
            predictions.rho[:, index],
            vertices,
        )
        return predictions.mean, ellipses

    @_guarded
    def log_ground_truth(
        self, tick_made: int, sim_time_made: float, track_ids: np.ndarray, paths: np.ndarray
    ) -> None:
        """Log the actual futures [k, Tf, 2] (NaN-padded) on the tick their prediction was made.

        One call per tick made, with all its agents: a second call for the same tick replaces
        the first in the viewer.
        """
        ids = np.asarray(track_ids, dtype=np.int64)
        _check_shape("track_ids", ids, (None,))
        futures = _float_array("paths", paths, (len(ids), None, 2))
        self._agents.add_truth(tick_made, sim_time_made, ids, screen_xy(futures))

    @_guarded
    def log_scalars(self, tick: int, sim_time: float, values: Mapping[str, float]) -> None:
        """Log each value under ``metrics/<name>``; a name may hold ``/`` (``online_ade/merge``)."""
        stream = self._at(tick, sim_time)
        for name, value in values.items():
            parts = name.split("/")
            if not all(parts):
                raise SimloopError(f"viz scalar name {name!r}: empty path part")
            stream.log(["metrics", *parts], rr.Scalars(float(value)))

    @_guarded
    def log_event(self, tick: int, sim_time: float, text: str, level: str = "INFO") -> None:
        """Log a text event (e.g. a scenario change) at ``events``."""
        self._at(tick, sim_time).log("events", rr.TextLog(text, level=level))

    def close(self) -> None:
        """Flush and close the sink (the .rrd is complete afterwards, or renamed
        ``recording.rrd.incomplete``: see ``_check_recording``); later calls are no-ops.
        A sink a fault disabled gets up to ``flush_timeout_s`` for its stream to finish closing
        (on its own thread), so a process that exits right after does not tear it down midway."""
        _guarded(RerunSink._flush_and_disconnect, "close")(self)
        if self._release is not None:
            self._release.join(self.config.flush_timeout_s)
        self._check_recording()

    def _flush_and_disconnect(self) -> None:
        stream = self._stream
        assert stream is not None
        self._send_agents()
        stream.flush(timeout_sec=self.config.flush_timeout_s)
        self._stream = None
        if self.config.keep_serving and self.mode == "serve":
            self._held = stream
        else:
            stream.disconnect()

    def _check_recording(self) -> None:
        """After closing: a recording without its footer (the disk filled up, or the writer
        stopped after a fault) is renamed to ``NAME.incomplete`` and warned about, so no
        half-written ``recording.rrd`` is left behind; ``path`` is then None."""
        path = self.path
        if path is None or not self.config.write_footer or not path.exists():
            return
        if self._held is not None or _has_footer(path):  # a held stream writes it later
            return
        incomplete = path.with_name(f"{path.name}.incomplete")
        os.replace(path, incomplete)
        self.failures = max(self.failures, 1)
        self.path = None
        self._warn(
            f"rerun sink: {path.name} has no footer (a full disk, or the writer stopped); kept "
            f"as {incomplete.name}, which rerun may not open"
        )

    def serve_until_interrupted(self) -> None:
        """keep_serving: block with the viewer up until Ctrl-C, then end the server."""
        stream, self._held = self._held, None
        if stream is None:
            return
        try:
            while True:
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            stream.disconnect()

    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def _log_classes(stream: rr.RecordingStream, style: VizStyle) -> None:
    """The annotation context at ``/`` (one name and colour per class id) and the legend: a
    short labelled line per class, side by side."""
    classes = style.classes()
    stream.log(
        "/",
        rr.AnnotationContext(
            [rr.AnnotationInfo(id=i, label=name, color=color) for i, name, color in classes]
        ),
        static=True,
    )
    stream.log(
        "legend",
        rr.LineStrips2D(
            [
                [(LEGEND_LINE[1] * item, 0.0), (LEGEND_LINE[1] * item + LEGEND_LINE[0], 0.0)]
                for item in range(len(classes))
            ],
            class_ids=[i for i, _, _ in classes],
            labels=[name for _, name, _ in classes],
            radii=0.25,
        ),
        static=True,
    )


def _disconnect_quietly(stream: rr.RecordingStream) -> None:
    """Disconnect a stream whose sink failed; a second fault changes nothing."""
    with contextlib.suppress(Exception):
        stream.disconnect()


RRD_FOOTER_MAGIC = b"RRF2FOOT"
"""What an .rrd file (rerun 0.41) ends with, before a 4-byte version, once its footer is
written; a file cut short by a full disk lacks it (``rerun rrd verify``: "Missing RRD
footer")."""


def _has_footer(path: Path) -> bool:
    """Whether the .rrd file at ``path`` ends in its footer."""
    with path.open("rb") as file:
        file.seek(0, os.SEEK_END)
        if file.tell() < len(RRD_FOOTER_MAGIC) + 4:
            return False
        file.seek(-(len(RRD_FOOTER_MAGIC) + 4), os.SEEK_END)
        return file.read(len(RRD_FOOTER_MAGIC)) == RRD_FOOTER_MAGIC


def _warn_runtime(message: str) -> None:
    """Default ``warn``: a RuntimeWarning pointing at the caller of the sink."""
    warnings.warn(message, RuntimeWarning, stacklevel=4)
