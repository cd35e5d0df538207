"""The Rerun sink's modes, fallbacks, faults and inputs, with rerun's network parts faked.

No viewer is started and nothing listens beyond 127.0.0.1: spawn, the gRPC sinks and the web
viewer are replaced by recorders, while the ``.rrd`` written beside every stream is real.
"""

import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from simloop.errors import SimloopError
from simloop.viz import (
    AgentsFrame,
    PredictionsFrame,
    RerunSink,
    VizConfig,
    footprint_outlines,
    grpc_url,
    has_display,
    sigma_ellipses,
    taken_ports,
    viewer_url,
)

# One agent at the origin, heading +x, 4 x 2 m; nothing predicted.
ONE_AGENT = AgentsFrame(
    track_ids=[1],
    positions=[[0.0, 0.0]],
    headings=[0.0],
    lengths=[4.0],
    widths=[2.0],
    is_ego=[True],
)


# Its footprint as logged: corners (+-2, +-1) m, y negated on screen.
ONE_AGENT_OUTLINE = [[2.0, -1.0], [-2.0, -1.0], [-2.0, 1.0], [2.0, 1.0], [2.0, -1.0]]


def rows_of(path, entity, static=None):
    """Every row of ``entity`` in the file's recording, as {column: value} dicts; only the
    static or only the temporal ones when ``static`` is True or False."""
    rows = []
    for chunk in RrdReader(path).stream():
        if static is not None and chunk.is_static != static:
            continue
        if chunk.entity_path.lstrip("/").replace("\\", "") == entity:
            columns = chunk.to_record_batch().to_pydict()
            rows += [{c: v[i] for c, v in columns.items()} for i in range(chunk.num_rows)]
    return rows


def assert_holds_one_agent_tick(path):
    """The file holds ONE_AGENT's footprint, logged at tick 0, as its one timed row."""
    (row,) = rows_of(path, "world/agents/1", static=False)
    assert row["tick"] == 0 and row["LineStrips2D:strips"] == [ONE_AGENT_OUTLINE]


def has_manifest(path) -> bool:
    """Whether the .rrd ends in a footer (chunk manifest): only then can a LazyStore open it."""
    try:
        RrdReader(path).store()
    except RuntimeError as exc:
        assert "without footer" in str(exc)
        return False
    return True


class FakeGrpcSink:
    """Stands in for rr.GrpcSink (same signature): remembers the URL, connects nowhere."""

    def __init__(self, url=None):
        self.url = url


class FakeServerSink:
    """Stands in for rr.GrpcServerSink (same signature): remembers its settings, binds nothing."""

    def __init__(self, bind_ip="0.0.0.0", port=9876, *, server_memory_limit="1GiB"):
        self.settings = {"bind_ip": bind_ip, "port": port, "memory": server_memory_limit}


class FakeRerun:
    """What the sink asked of rerun's network side: spawns, sink sets, web viewers, disconnects."""

    def __init__(self):
        self.spawned = []
        self.sink_sets = []
        self.web_viewers = []
        self.disconnected = []


@pytest.fixture
def fake_rerun(monkeypatch):
    """Fakes spawn, GrpcSink, GrpcServerSink and serve_web_viewer; ``set_sinks`` is recorded
    and passes on only the real FileSinks, so the .rrd beside the stream is still written."""
    fake = FakeRerun()
    set_sinks, disconnect = rr.RecordingStream.set_sinks, rr.RecordingStream.disconnect

    def spawn(self, **kwargs):
        fake.spawned.append(kwargs)

    def recording_set_sinks(self, *sinks, default_blueprint=None):
        fake.sink_sets.append((sinks, default_blueprint))
        files = [s for s in sinks if isinstance(s, rr.FileSink)]
        set_sinks(self, *files, default_blueprint=default_blueprint)

    def recording_disconnect(self):
        fake.disconnected.append(self)
        disconnect(self)

    monkeypatch.setattr(rr.RecordingStream, "spawn", spawn)
    monkeypatch.setattr(rr.RecordingStream, "set_sinks", recording_set_sinks)
    monkeypatch.setattr(rr.RecordingStream, "disconnect", recording_disconnect)
    monkeypatch.setattr(rr, "GrpcSink", FakeGrpcSink)
    monkeypatch.setattr(rr, "GrpcServerSink", FakeServerSink)
    monkeypatch.setattr(rr, "serve_web_viewer", lambda **kwargs: fake.web_viewers.append(kwargs))
    return fake


def log_one_tick_and_close(sink):
    sink.log_tick(0, 0.0, ONE_AGENT)
    sink.close()


def assert_beside_file_holds_the_run(sink, directory):
    """The stream's .rrd twin: at ``directory``/recording.rrd, with the agents and a blueprint."""
    assert sink.path == directory / "recording.rrd"
    assert_holds_one_agent_tick(sink.path)
    assert len(RrdReader(sink.path).blueprints()) == 1


# --- spawn ------------------------------------------------------------------------------------


@pytest.mark.parametrize("display", [{"DISPLAY": ":0"}, {"WAYLAND_DISPLAY": "wayland-0"}])
def test_spawn_with_a_display_starts_a_viewer_on_grpc_port_and_streams_to_it(
    tmp_path, monkeypatch, fake_rerun, display
):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    for name, value in display.items():
        monkeypatch.setenv(name, value)
    warnings = []
    out = tmp_path / "runs" / "spawn"  # two levels that do not exist yet
    sink = RerunSink(VizConfig(mode="spawn", out_dir=out, grpc_port=9877), warn=warnings.append)
    assert warnings == [] and sink.mode == "spawn" and sink.enabled
    # The viewer is started without connecting the stream; the sinks are set right after.
    assert fake_rerun.spawned == [{"port": 9877, "connect": False}]
    assert sink.url == "rerun+http://127.0.0.1:9877/proxy" and sink.viewer_url is None
    ((grpc, file_sink), blueprint) = fake_rerun.sink_sets[0]
    assert len(fake_rerun.sink_sets) == 1 and blueprint is not None
    assert isinstance(grpc, FakeGrpcSink) and grpc.url == "rerun+http://127.0.0.1:9877/proxy"
    assert isinstance(file_sink, rr.FileSink)
    log_one_tick_and_close(sink)
    assert sink.failures == 0
    assert_beside_file_holds_the_run(sink, out)
    assert has_manifest(sink.path)  # write_footer defaults to True


@pytest.mark.skipif(sys.platform != "linux", reason="display detection by environment")
def test_spawn_without_a_display_warns_in_one_line_and_saves(tmp_path, monkeypatch, fake_rerun):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    warnings = []
    sink = RerunSink(VizConfig(mode="spawn", out_dir=tmp_path), warn=warnings.append)
    assert warnings == ["rerun spawn: no display (DISPLAY/WAYLAND_DISPLAY); saving instead"]
    assert sink.mode == "save" and sink.url is None and fake_rerun.spawned == []
    log_one_tick_and_close(sink)
    assert_beside_file_holds_the_run(sink, tmp_path)


def test_spawn_whose_viewer_fails_names_the_error_and_saves(tmp_path, monkeypatch, fake_rerun):
    monkeypatch.setenv("DISPLAY", ":0")

    def no_viewer(self, **kwargs):
        raise RuntimeError("no rerun binary on PATH")

    monkeypatch.setattr(rr.RecordingStream, "spawn", no_viewer)
    warnings = []
    sink = RerunSink(VizConfig(mode="spawn", out_dir=tmp_path), warn=warnings.append)
    assert warnings == [
        "rerun spawn: the viewer did not start (no rerun binary on PATH); saving instead"
    ]
    assert sink.mode == "save" and sink.url is None and sink.enabled
    assert fake_rerun.sink_sets == []  # save mode: stream.save, no gRPC sink
    log_one_tick_and_close(sink)
    assert_beside_file_holds_the_run(sink, tmp_path)


# --- connect and serve ------------------------------------------------------------------------


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_connect_streams_to_the_given_url_and_writes_the_rrd_beside_it(tmp_path, fake_rerun):
    url = "rerun+http://127.0.0.1:9999/proxy"
    config = VizConfig(mode="connect", out_dir=tmp_path, connect_url=url, write_footer=False)
    sink = RerunSink(config)
    assert sink.mode == "connect" and sink.url == url and sink.viewer_url is None
    ((grpc, file_sink), blueprint) = fake_rerun.sink_sets[0]
    assert len(fake_rerun.sink_sets) == 1 and blueprint is not None
    assert isinstance(grpc, FakeGrpcSink) and grpc.url == url
    assert isinstance(file_sink, rr.FileSink)
    log_one_tick_and_close(sink)
    assert sink.failures == 0
    assert_beside_file_holds_the_run(sink, tmp_path)
    assert not has_manifest(sink.path)  # write_footer=False


def test_serve_hosts_grpc_and_the_web_viewer_and_reports_their_urls(tmp_path, fake_rerun):
    config = VizConfig(
        mode="serve",
        out_dir=tmp_path,
        bind="0.0.0.0",
        grpc_port=9877,
        web_port=9091,
        server_memory_limit="256MiB",
    )
    sink = RerunSink(config)
    assert sink.mode == "serve" and sink.enabled
    ((server, file_sink), blueprint) = fake_rerun.sink_sets[0]
    assert len(fake_rerun.sink_sets) == 1 and blueprint is not None
    assert isinstance(server, FakeServerSink) and isinstance(file_sink, rr.FileSink)
    assert server.settings == {"bind_ip": "0.0.0.0", "port": 9877, "memory": "256MiB"}
    # Bound to every interface, reached from this machine at 127.0.0.1.
    assert sink.url == "rerun+http://127.0.0.1:9877/proxy"
    assert fake_rerun.web_viewers == [
        {"web_port": 9091, "open_browser": False, "connect_to": "rerun+http://127.0.0.1:9877/proxy"}
    ]
    # The gRPC URL percent-encoded as a whole: + %2B, : %3A, / %2F.
    assert (
        sink.viewer_url
        == "http://127.0.0.1:9091/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9877%2Fproxy"
    )
    log_one_tick_and_close(sink)
    assert len(fake_rerun.disconnected) == 1  # keep_serving is off: close ends the server
    assert_beside_file_holds_the_run(sink, tmp_path)
    assert has_manifest(sink.path)


def test_keep_serving_holds_the_server_until_ctrl_c(tmp_path, monkeypatch, fake_rerun):
    sink = RerunSink(VizConfig(mode="serve", out_dir=tmp_path, keep_serving=True))
    log_one_tick_and_close(sink)
    assert not sink.enabled and fake_rerun.disconnected == []  # still serving after close
    naps = []

    def sleep(seconds):
        assert seconds > 0
        naps.append(seconds)
        if len(naps) == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(time, "sleep", sleep)
    sink.serve_until_interrupted()  # Ctrl-C on the third nap ends it without raising
    assert len(naps) == 3 and len(fake_rerun.disconnected) == 1
    sink.serve_until_interrupted()  # nothing held any more: returns at once
    assert len(naps) == 3 and len(fake_rerun.disconnected) == 1
    assert_beside_file_holds_the_run(sink, tmp_path)


@pytest.mark.parametrize("mode", ["off", "save"])
def test_serve_until_interrupted_returns_at_once_when_nothing_is_served(
    tmp_path, monkeypatch, mode
):
    sink = RerunSink(VizConfig(mode=mode, out_dir=tmp_path, keep_serving=True))
    sink.close()
    monkeypatch.setattr(time, "sleep", lambda seconds: pytest.fail("it waited"))
    sink.serve_until_interrupted()


# --- the sink's own state ---------------------------------------------------------------------


def test_off_sink_is_idle_from_the_start(tmp_path):
    warnings = []
    sink = RerunSink(VizConfig(mode="off", out_dir=tmp_path / "run"), warn=warnings.append)
    assert not sink.enabled and sink.mode == "off"
    assert sink.path is None and sink.url is None and sink.viewer_url is None
    assert sink.seconds == 0.0
    log_one_tick_and_close(sink)
    sink.log_scalars(0, 0.0, {"loss": 1.0})
    assert sink.failures == 0 and warnings == [] and sink.seconds == 0.0
    assert not (tmp_path / "run").exists()


def test_seconds_counts_the_wall_time_spent_inside_the_sink(tmp_path):
    started = time.perf_counter()
    sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path))
    opened = sink.seconds
    log_one_tick_and_close(sink)
    elapsed = time.perf_counter() - started
    assert 0.0 < opened < sink.seconds <= elapsed


def test_the_stream_is_flushed_every_flush_every_ticks_and_at_close(tmp_path, monkeypatch):
    flushes = []
    ticks = []
    original = rr.RecordingStream.flush

    def flush(self, *args, **kwargs):
        flushes.append((ticks[-1] if ticks else 0, kwargs.get("timeout_sec")))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(rr.RecordingStream, "flush", flush)
    config = VizConfig(mode="save", out_dir=tmp_path, flush_every_ticks=3, flush_timeout_s=2.5)
    sink = RerunSink(config)
    for tick in range(1, 8):
        ticks.append(tick)
        sink.log_tick(tick, tick * 0.1, ONE_AGENT)
    sink.close()
    # In the 3rd and 6th log_tick, then at close after the 7th; each with the timeout.
    assert flushes == [(3, 2.5), (6, 2.5), (7, 2.5)]


def test_the_recording_is_named_and_identified_by_application_and_seed(tmp_path):
    ids = []
    for app in ("bench", "sweep"):
        config = VizConfig(
            mode="save",
            out_dir=tmp_path / app,
            application_id=app,
            seed=4,
            recording_name="merge, seed 4",
        )
        sink = RerunSink(config)
        sink.close()
        (recording,) = RrdReader(sink.path).recordings()
        assert recording.application_id == app
        ids.append(recording.recording_id)
        names = [
            r["RecordingInfo:name"]
            for r in rows_of(sink.path, "__properties")
            if "RecordingInfo:name" in r
        ]
        assert names == [["merge, seed 4"]]
    assert ids[0] != ids[1]  # the same seed under another application id


def test_an_unnamed_recording_carries_no_name(tmp_path):
    sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path))
    sink.close()
    assert all("RecordingInfo:name" not in r for r in rows_of(sink.path, "__properties"))


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_save_without_footer_writes_no_manifest(tmp_path):
    sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path, write_footer=False))
    log_one_tick_and_close(sink)
    assert_holds_one_agent_tick(sink.path)
    assert not has_manifest(sink.path)


# --- faults -----------------------------------------------------------------------------------


@pytest.fixture
def release_thread(monkeypatch):
    """Every stream the sink lets go, via the daemon thread; disconnect waits for ``go``."""
    go = threading.Event()
    released = []
    original = rr.RecordingStream.disconnect

    def slow_disconnect(self):
        go.wait(10)
        released.append(self)
        original(self)

    monkeypatch.setattr(rr.RecordingStream, "disconnect", slow_disconnect)
    monkeypatch.setattr(rr, "unregister_shutdown", lambda: released.append("exit hook off"))
    yield go, released
    go.set()


def release_threads(before):
    """The threads named rerun-release that were not running at ``before``."""
    return [t for t in threading.enumerate() if t.name == "rerun-release" and t not in before]


def test_an_open_that_fails_warns_once_and_leaves_the_sink_off(tmp_path, release_thread, log_calls):
    go, released = release_thread
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("")
    warnings = []
    before = threading.enumerate()
    sink = RerunSink(VizConfig(mode="save", out_dir=blocker), warn=warnings.append)
    assert warnings == [
        f"rerun sink (save) off after FileExistsError in open: [Errno 17] File exists: "
        f"'{blocker}'; the run goes on without visualisation"
    ]
    assert not sink.enabled and sink.failures == 1
    (thread,) = release_threads(before)
    assert thread.daemon
    go.set()
    thread.join(10)
    assert len(released) == 2 and released[0] == "exit hook off"
    assert isinstance(released[1], rr.RecordingStream)
    log_one_tick_and_close(sink)  # no-ops that do not raise
    sink.log_scalars(1, 0.1, {"loss": 1.0})
    assert log_calls == [] and sink.failures == 1 and len(warnings) == 1


def test_a_stream_that_cannot_be_made_leaves_rerun_exit_hook_alone(tmp_path, monkeypatch):
    def no_stream(*args, **kwargs):
        raise RuntimeError("no rerun runtime")

    hooks = []
    monkeypatch.setattr(rr, "RecordingStream", no_stream)
    monkeypatch.setattr(rr, "unregister_shutdown", lambda: hooks.append("off"))
    warnings = []
    before = threading.enumerate()
    sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path), warn=warnings.append)
    assert warnings == [
        "rerun sink (save) off after RuntimeError in open: no rerun runtime; "
        "the run goes on without visualisation"
    ]
    assert not sink.enabled and sink.failures == 1 and hooks == []
    assert release_threads(before) == []


def full_disk_in(monkeypatch, where, streams):
    """Make the call that ``where`` (a sink method) ends in raise a full disk, recording the
    stream it was made on: ``rr.send_record_batch`` for log_tick (whose ticks go out in
    batches), ``RecordingStream.log`` for log_event (logged at once)."""

    def full_disk(stream):
        streams.append(stream)
        raise OSError(28, "No space left on device")

    def failing_send(batch, recording=None, **kwargs):
        full_disk(recording)

    def failing_log(self, *args, **kwargs):
        full_disk(self)

    if where == "log_tick":
        monkeypatch.setattr(rr, "send_record_batch", failing_send)
        monkeypatch.setattr(rr.RecordingStream, "log", lambda self, *a, **k: streams.append(self))
    else:
        monkeypatch.setattr(rr.RecordingStream, "log", failing_log)
        monkeypatch.setattr(rr, "send_record_batch", lambda *a, **k: streams.append(a))


@pytest.mark.parametrize("where", ["log_tick", "log_event"])
def test_a_fault_mid_run_lets_the_stream_go_on_a_daemon_thread_without_blocking(
    tmp_path, monkeypatch, release_thread, where
):
    go, released = release_thread
    warnings = []
    # batch_ticks 1: each log_tick sends its tick at once
    config = VizConfig(mode="save", out_dir=tmp_path, batch_ticks=1)
    sink = RerunSink(config, warn=warnings.append)
    streams = []
    full_disk_in(monkeypatch, where, streams)
    before = threading.enumerate()
    if where == "log_tick":  # returns while the disconnect still hangs
        sink.log_tick(3, 0.3, ONE_AGENT)
    else:
        sink.log_event(3, 0.3, "scenario merge")
    assert warnings == [
        f"rerun sink (save) off after OSError in {where}: [Errno 28] No space left on device; "
        "the run goes on without visualisation"
    ]
    (thread,) = release_threads(before)
    assert thread.daemon and thread.is_alive() and released == ["exit hook off"]
    go.set()
    thread.join(10)
    assert isinstance(streams[0], rr.RecordingStream)
    assert released == ["exit hook off", streams[0]]
    # quiet from then on: nothing is logged or sent
    sink.log_tick(4, 0.4, ONE_AGENT)
    sink.log_event(4, 0.4, "scenario merge")
    sink.log_scalars(4, 0.4, {"loss": 1.0})
    sink.close()
    assert len(streams) == 1 and sink.failures == 1 and len(warnings) == 1


def test_a_fault_in_the_batch_sent_at_close_is_counted_and_warned_once(tmp_path, monkeypatch):
    monkeypatch.setattr(rr, "unregister_shutdown", lambda: None)
    warnings = []
    sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path), warn=warnings.append)
    streams = []
    full_disk_in(monkeypatch, "log_tick", streams)
    sink.log_tick(0, 0.0, ONE_AGENT)  # held: fewer than batch_ticks (20) ticks
    assert streams == [] and sink.enabled
    sink.close()
    assert len(streams) == 1 and sink.failures == 1 and not sink.enabled
    assert warnings == [
        "rerun sink (save) off after OSError in close: [Errno 28] No space left on device; "
        "the run goes on without visualisation"
    ]


def test_a_second_fault_while_letting_the_stream_go_is_swallowed(tmp_path, monkeypatch):
    hooked = []
    monkeypatch.setattr(threading, "excepthook", hooked.append)
    monkeypatch.setattr(rr, "unregister_shutdown", lambda: None)
    config = VizConfig(mode="save", out_dir=tmp_path, batch_ticks=1)
    sink = RerunSink(config, warn=lambda message: None)

    def hung_writer(*args, **kwargs):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(rr, "send_record_batch", hung_writer)
    monkeypatch.setattr(rr.RecordingStream, "disconnect", hung_writer)
    before = threading.enumerate()
    sink.log_tick(0, 0.0, ONE_AGENT)  # batch_ticks 1: sent, and failing, at once
    threads = release_threads(before)
    for thread in threads:  # it may be done already
        thread.join(10)
    assert hooked == [] and sink.failures == 1 and not sink.enabled


@pytest.fixture
def log_calls(monkeypatch):
    """Every RecordingStream.log call's entity path, and "send_record_batch" for each batch
    sent (the per-agent ticks)."""
    calls = []
    original, send = rr.RecordingStream.log, rr.send_record_batch

    def counting(self, entity_path, *args, **kwargs):
        calls.append(entity_path)
        return original(self, entity_path, *args, **kwargs)

    def counting_send(*args, **kwargs):
        calls.append("send_record_batch")
        return send(*args, **kwargs)

    monkeypatch.setattr(rr.RecordingStream, "log", counting)
    monkeypatch.setattr(rr, "send_record_batch", counting_send)
    return calls


# --- configuration ----------------------------------------------------------------------------


def test_out_dir_given_as_text_becomes_a_path():
    config = VizConfig(out_dir="runs/merge")
    assert isinstance(config.out_dir, Path) and config.out_dir == Path("runs/merge")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"mode": "video"}, "viz mode 'video': want one of off, save, spawn, connect, serve"),
        ({"grpc_port": 0}, "viz grpc_port 0: want a port in 1..65535"),
        ({"web_port": 65536}, "viz web_port 65536: want a port in 1..65535"),
        ({"horizons_s": ()}, "viz horizons_s (): want positive seconds"),
        ({"horizons_s": (1.0, 0.0)}, "viz horizons_s (1.0, 0.0): want positive seconds"),
        ({"horizons_s": (-1.0, 2.0)}, "viz horizons_s (-1.0, 2.0): want positive seconds"),
        ({"ellipse_vertices": 2}, "viz ellipse_vertices 2: want at least 3"),
        ({"batch_ticks": 0}, "viz batch_ticks 0: want >= 1"),
        ({"flush_every_ticks": 0}, "viz flush_every_ticks 0: want >= 1"),
        ({"flush_timeout_s": 0.0}, "viz flush_timeout_s 0.0: want positive"),
        ({"flush_timeout_s": float("nan")}, "viz flush_timeout_s nan: want positive"),
    ],
)
def test_a_bad_config_names_the_field_and_the_value(kwargs, message):
    with pytest.raises(SimloopError) as raised:
        VizConfig(**kwargs)
    assert str(raised.value) == message


def test_the_limits_of_the_config_are_accepted():
    config = VizConfig(
        grpc_port=1,
        web_port=65535,
        horizons_s=(0.1,),
        ellipse_vertices=3,
        batch_ticks=1,
        flush_every_ticks=1,
        flush_timeout_s=0.5,
    )
    assert (config.grpc_port, config.web_port, config.ellipse_vertices) == (1, 65535, 3)
    assert VizConfig(grpc_port=65535, web_port=1).grpc_port == 65535


# --- input frames -----------------------------------------------------------------------------


def agents(**changes):
    """Three agents, changed by ``changes``."""
    fields = {
        "track_ids": [1, 2, 3],
        "positions": np.zeros((3, 2)),
        "headings": np.zeros(3),
        "lengths": np.ones(3),
        "widths": np.ones(3),
        "is_ego": [True, False, False],
    }
    return AgentsFrame(**(fields | changes))


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"track_ids": [[1], [2], [3]]}, "AgentsFrame.track_ids: shape (3, 1), want [*]"),
        ({"positions": np.zeros((2, 2))}, "AgentsFrame.positions: shape (2, 2), want [3, 2]"),
        ({"headings": np.zeros(2)}, "AgentsFrame.headings: shape (2,), want [3]"),
        ({"lengths": np.ones((3, 1))}, "AgentsFrame.lengths: shape (3, 1), want [3]"),
        ({"widths": np.ones(4)}, "AgentsFrame.widths: shape (4,), want [3]"),
        ({"is_ego": [True]}, "AgentsFrame.is_ego: shape (1,), want [3]"),
    ],
)
def test_a_bad_agents_frame_names_the_field_its_shape_and_the_wanted_one(changes, message):
    with pytest.raises(SimloopError) as raised:
        agents(**changes)
    assert str(raised.value) == f"viz input {message}"


def test_an_agents_frame_holds_int64_ids_float64_geometry_and_bool_ego_flags():
    frame = agents(
        track_ids=np.array([1, 2, 3], dtype=np.uint16),
        positions=[[0, 0], [1, 2], [3, 4]],
        headings=[0, 1, 2],
        lengths=[4, 4, 5],
        widths=[2, 2, 2],
        is_ego=[1, 0, 0],
    )
    assert frame.track_ids.dtype == np.int64 and frame.is_ego.dtype == np.bool_
    for array in (frame.positions, frame.headings, frame.lengths, frame.widths):
        assert array.dtype == np.float64
    assert frame.is_ego.tolist() == [True, False, False]


def predictions(**changes):
    """Two predicted agents over 5 frames, changed by ``changes``."""
    fields = {"track_ids": [1, 2], "mean": np.zeros((2, 5, 2)), "sigma": np.ones((2, 5, 2))}
    return PredictionsFrame(**(fields | changes))


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"track_ids": [[1, 2]]}, "PredictionsFrame.track_ids: shape (1, 2), want [*]"),
        ({"mean": np.zeros((2, 5))}, "PredictionsFrame.mean: shape (2, 5), want [2, *, 2]"),
        ({"mean": np.zeros((3, 5, 2))}, "PredictionsFrame.mean: shape (3, 5, 2), want [2, *, 2]"),
        ({"sigma": np.ones((2, 4, 2))}, "PredictionsFrame.sigma: shape (2, 4, 2), want [2, 5, 2]"),
        ({"rho": np.zeros((2, 4))}, "PredictionsFrame.rho: shape (2, 4), want [2, 5]"),
        ({"cv": np.zeros((2, 4, 2))}, "PredictionsFrame.cv: shape (2, 4, 2), want [2, 5, 2]"),
    ],
)
def test_a_bad_predictions_frame_names_the_field_its_shape_and_the_wanted_one(changes, message):
    with pytest.raises(SimloopError) as raised:
        predictions(**changes)
    assert str(raised.value) == f"viz input {message}"


def test_predictions_without_rho_are_uncorrelated_and_a_given_rho_is_kept():
    frame = predictions(track_ids=np.array([1, 2], dtype=np.int32))
    assert frame.track_ids.dtype == np.int64
    assert frame.rho.shape == (2, 5) and not frame.rho.any()
    rho = np.full((2, 5), 0.5)
    np.testing.assert_array_equal(predictions(rho=rho).rho, rho)


# --- geometry ---------------------------------------------------------------------------------


def test_footprint_corners_go_front_left_rear_left_rear_right_front_right_and_close():
    outlines = footprint_outlines(
        np.array([[0.0, 0.0], [10.0, 5.0]]),
        np.array([0.0, np.pi / 2]),
        np.array([4.0, 4.0]),
        np.array([3.0, 3.0]),
    )
    # Heading 0: half length 2 along x, half width 1.5 along y.
    np.testing.assert_allclose(
        outlines[0], [[2, 1.5], [-2, 1.5], [-2, -1.5], [2, -1.5], [2, 1.5]], atol=1e-12
    )
    # Heading +90 deg turns (x, y) into (-y, x): (2, 1.5) -> (-1.5, 2), then add (10, 5).
    np.testing.assert_allclose(
        outlines[1], [[8.5, 7], [8.5, 3], [11.5, 3], [11.5, 7], [8.5, 7]], atol=1e-12
    )


def test_sigma_ellipse_points_at_quarter_turns():
    mean = np.array([[3.0, -1.0], [0.0, 0.0]])
    sigma = np.array([[2.0, 1.0], [2.0, 1.0]])
    points = sigma_ellipses(mean, sigma, np.array([0.0, 0.6]), vertices=4)
    # Unit circle at 0, 90, 180, 270, 360 deg; x = 2 cos, y = 1 * (rho cos + sqrt(1 - rho^2) sin).
    # rho 0: an axis-aligned ellipse about (3, -1).
    np.testing.assert_allclose(points[0], [[5, -1], [3, 0], [1, -1], [3, -2], [5, -1]], atol=1e-12)
    # rho 0.6, sqrt(1 - 0.36) = 0.8: y = 0.6 cos + 0.8 sin.
    np.testing.assert_allclose(
        points[1], [[2, 0.6], [0, 0.8], [-2, -0.6], [0, -0.8], [2, 0.6]], atol=1e-12
    )


@pytest.mark.parametrize("rho, slope", [(1.5, 1.0), (-1.5, -1.0)])
def test_a_correlation_past_one_draws_the_line_of_full_correlation(rho, slope):
    points = sigma_ellipses(np.zeros((1, 2)), np.array([[2.0, 1.0]]), np.array([rho]), 4)[0]
    # Clipped to +-1: y = +-cos, so x = 2 cos, y = +-x / 2, never NaN.
    np.testing.assert_allclose(
        points, [[2, slope], [0, 0], [-2, -slope], [0, 0], [2, slope]], atol=1e-12
    )


def test_uncertainty_ellipses_sit_at_the_horizons_that_the_prediction_reaches(tmp_path):
    # Horizons 0.1, 1, 2.5 and 3 s at 10 Hz are frames 1, 10, 25 and 30; the prediction has
    # 25 frames, so 3 s is left out. The mean at frame k is (k, 0) m, sigma (2, 1) m, rho 0.
    frames = np.arange(1.0, 26.0)
    config = VizConfig(
        mode="save", out_dir=tmp_path, horizons_s=(3.0, 2.5, 1.0, 0.1), ellipse_vertices=4
    )
    sink = RerunSink(config)
    sink.log_tick(
        0,
        0.0,
        ONE_AGENT,
        predictions=PredictionsFrame(
            track_ids=[1],
            mean=np.stack([frames, np.zeros(25)], axis=-1)[None],
            sigma=np.full((1, 25, 2), [2.0, 1.0]),
        ),
    )
    sink.close()
    assert sink.failures == 0
    (row,) = rows_of(sink.path, "world/agents/1/prediction/uncertainty", static=False)
    logged = [np.array(s, dtype=np.float64) * [1.0, -1.0] for s in row["LineStrips2D:strips"]]
    # Around centre (c, 0): (c + 2, 0), (c, 1), (c - 2, 0), (c, -1), back to (c + 2, 0).
    for ellipse, c in zip(logged, (1.0, 10.0, 25.0), strict=True):
        np.testing.assert_allclose(
            ellipse, [[c + 2, 0], [c, 1], [c - 2, 0], [c, -1], [c + 2, 0]], atol=1e-5
        )
    assert len(logged) == 3


# --- addresses --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bind, host", [("0.0.0.0", "127.0.0.1"), ("", "127.0.0.1"), ("192.168.1.5", "192.168.1.5")]
)
def test_served_urls_use_the_bound_host_or_127_0_0_1_for_every_interface(bind, host):
    config = VizConfig(mode="serve", bind=bind, grpc_port=9000, web_port=9100)
    assert grpc_url(config) == f"rerun+http://{host}:9000/proxy"
    assert viewer_url(config) == (
        f"http://{host}:9100/?url=rerun%2Bhttp%3A%2F%2F{host}%3A9000%2Fproxy"
    )


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture
def held_port():
    """A port another program holds: a socket listening on 127.0.0.1."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        yield holder.getsockname()[1]


def test_taken_ports_is_empty_when_both_ports_are_free():
    config = VizConfig(mode="serve", grpc_port=free_port(), web_port=free_port())
    assert taken_ports(config) == []


def test_taken_ports_names_the_option_of_each_port_in_use(held_port):
    grpc = VizConfig(mode="serve", bind="127.0.0.1", grpc_port=held_port, web_port=free_port())
    assert taken_ports(grpc) == [f"--rerun-port {held_port}: 127.0.0.1:{held_port} is in use"]
    web = VizConfig(mode="serve", grpc_port=free_port(), web_port=held_port)
    assert taken_ports(web) == [f"--rerun-web-port {held_port}: 0.0.0.0:{held_port} is in use"]


@pytest.mark.parametrize("mode", ["off", "save", "spawn", "connect"])
def test_taken_ports_checks_nothing_outside_serve(held_port, mode):
    assert taken_ports(VizConfig(mode=mode, grpc_port=held_port, web_port=held_port)) == []


@pytest.mark.parametrize(
    "environ, expected",
    [
        ({"DISPLAY": ":0"}, True),
        ({"WAYLAND_DISPLAY": "wayland-0"}, True),
        ({"DISPLAY": ":0", "WAYLAND_DISPLAY": "wayland-0"}, True),
        ({}, False),
        ({"DISPLAY": "", "WAYLAND_DISPLAY": ""}, False),
        ({"display": ":0", "wayland_display": "wayland-0"}, False),  # names are case-sensitive
    ],
)
def test_a_display_on_linux_is_display_or_wayland_display(monkeypatch, environ, expected):
    monkeypatch.setattr("sys.platform", "linux")
    monkeypatch.setenv("DISPLAY", ":1")  # the given environ is read, not the process's
    assert has_display(environ) is expected


@pytest.mark.parametrize("platform", ["darwin", "win32"])
def test_macos_and_windows_always_have_a_display(monkeypatch, platform):
    monkeypatch.setattr("sys.platform", platform)
    assert has_display({}) is True


def test_has_display_reads_the_process_environment_by_default(monkeypatch):
    monkeypatch.setattr("sys.platform", "linux")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setenv("DISPLAY", ":3")
    assert has_display() is True
    monkeypatch.delenv("DISPLAY")
    assert has_display() is False


@pytest.mark.parametrize("bind", ["::", "localhost", "127.0.0.256", "0.0.0.0:80"])
def test_a_bind_address_that_is_no_ipv4_address_is_refused(bind):
    with pytest.raises(SimloopError) as error:
        VizConfig(mode="serve", bind=bind)
    assert str(error.value) == (
        f"--rerun-bind {bind!r}: want an IPv4 address (127.0.0.1: this machine only; 0.0.0.0: "
        "every interface)"
    )


def test_connect_goes_to_the_viewer_rerun_starts_by_default():
    assert VizConfig().connect_url == "rerun+http://127.0.0.1:9876/proxy"
