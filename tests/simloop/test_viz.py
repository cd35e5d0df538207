"""The Rerun sink as the online loop uses it: the recorded entities, timelines and faults."""

import json
import subprocess
import sys
import textwrap
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from bench.rerun_log import FrameShape, synthetic_tick
from simloop.errors import SimloopError
from simloop.viz import (
    AgentsFrame,
    RerunSink,
    VizConfig,
    footprint_outlines,
    sigma_ellipses,
)

RERUN_CLI = Path(sys.executable).with_name("rerun")
WORLD_PER_TICK = {
    "world/agents",
    "world/history",
    "world/predictions",
    "world/predictions/uncertainty",
}
CONTRACT = WORLD_PER_TICK | {
    "world/map",
    "world/ground_truth",
    "events",
    "metrics/online_ade/sumo:merge",
    "metrics/loss",
}


def make_frames(rng, n_agents=30):
    """A tick's agents (agent 0 the ego), their NaN-padded histories and predictions."""
    return synthetic_tick(rng, FrameShape(n_agents=n_agents, n_predicted=n_agents))[:3]


def run_loop(sink, ticks=6, gt_tick=1, seed=0):
    """Drive a sink as the loop does; the ground truth of ``gt_tick`` is logged at the end."""
    rng = np.random.default_rng(seed)
    sink.log_map(
        "sumo:merge",
        [np.array([[0.0, 0.0], [100.0, 0.0]]), np.array([[0.0, 3.5], [50.0, 3.5], [100.0, 4.0]])],
    )
    sink.log_event(0, 0.0, "scenario sumo:merge")
    for tick in range(ticks):
        agents, history, predictions = make_frames(rng)
        sink.log_tick(tick, tick * 0.1, agents, history, predictions)
        sink.log_scalars(tick, tick * 0.1, {"online_ade/sumo:merge": 1.0 + tick, "loss": 0.5})
    sink.log_ground_truth(gt_tick, gt_tick * 0.1, np.arange(3), rng.normal(size=(3, 40, 2)))
    sink.close()


def chunks_by_entity(path):
    """The chunks of the file's recording, keyed by entity path (unescaped, no leading /)."""
    found = {}
    for chunk in RrdReader(path).stream():
        name = chunk.entity_path.lstrip("/").replace("\\", "")
        found.setdefault(name, []).append(chunk)
    return found


@pytest.fixture
def log_calls(monkeypatch):
    """Every RecordingStream.log call's entity path, in order."""
    calls = []
    original = rr.RecordingStream.log

    def counting(self, entity_path, *args, **kwargs):
        calls.append(entity_path if isinstance(entity_path, str) else "/".join(entity_path))
        return original(self, entity_path, *args, **kwargs)

    monkeypatch.setattr(rr.RecordingStream, "log", counting)
    return calls


def test_save_writes_a_verified_rrd_with_the_contract_entities_and_timelines(tmp_path):
    sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path / "run", seed=3))
    run_loop(sink)
    assert sink.path == tmp_path / "run" / "recording.rrd" and sink.failures == 0
    verify = subprocess.run(
        [str(RERUN_CLI), "rrd", "verify", str(sink.path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert verify.returncode == 0, verify.stderr
    chunks = chunks_by_entity(sink.path)
    assert CONTRACT <= set(chunks)
    (map_chunk,) = chunks["world/map"]
    assert map_chunk.is_static
    assert map_chunk.to_record_batch()["scenario"].to_pylist() == [["sumo:merge"]]
    for name in CONTRACT - {"world/map"}:
        for chunk in chunks[name]:
            assert {"tick", "sim_time"} <= set(chunk.timeline_names), name
    ticks = [t for c in chunks["world/agents"] for t in c.to_record_batch()["tick"].to_pylist()]
    assert sorted(ticks) == list(range(6))


def test_ground_truth_is_logged_on_the_tick_its_prediction_was_made(tmp_path):
    sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path))
    run_loop(sink, ticks=6, gt_tick=2)
    (chunk,) = chunks_by_entity(sink.path)["world/ground_truth"]
    batch = chunk.to_record_batch()
    assert batch["tick"].to_pylist() == [2]
    assert batch["sim_time"].cast("int64").to_pylist() == [200_000_000]


def test_one_log_call_per_entity_per_tick(tmp_path, log_calls):
    sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path))
    rng = np.random.default_rng(1)
    for tick in range(3):
        del log_calls[:]
        sink.log_tick(tick, tick * 0.1, *make_frames(rng, n_agents=30))
        assert Counter(log_calls) == Counter(WORLD_PER_TICK)
    del log_calls[:]
    sink.log_ground_truth(0, 0.0, np.arange(30), rng.normal(size=(30, 40, 2)))
    assert log_calls == ["world/ground_truth"]
    sink.close()


def test_a_sink_that_fails_mid_run_warns_once_and_the_run_goes_on(tmp_path, monkeypatch, log_calls):
    warnings = []
    sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path), warn=warnings.append)
    original = rr.RecordingStream.log

    def failing(self, *args, **kwargs):
        if len(log_calls) > 10:
            raise OSError(28, "No space left on device")
        return original(self, *args, **kwargs)

    monkeypatch.setattr(rr.RecordingStream, "log", failing)
    run_loop(sink, ticks=8)
    calls_when_failed = len(log_calls)
    run_loop(sink, ticks=3)
    assert sink.failures == 1 and not sink.enabled
    assert len(warnings) == 1 and "No space left" in warnings[0]
    assert len(log_calls) == calls_when_failed


DISK_FULL_SCRIPT = textwrap.dedent("""
    import json, resource, signal, sys
    import numpy as np
    sys.path.insert(0, {root!r})
    from bench.rerun_log import synthetic_tick
    from simloop.viz import RerunSink, VizConfig
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, 300_000))
    warnings = []
    sink = RerunSink(VizConfig(mode="save", out_dir={out!r}, flush_every_ticks=5,
                               flush_timeout_s=0.5), warn=warnings.append)
    rng = np.random.default_rng(0)
    frames = [synthetic_tick(rng)[:3] for _ in range(4)]
    for tick in range(400):
        sink.log_tick(tick, tick * 0.1, *frames[tick % 4])
    sink.close()
    print(json.dumps({{"failures": sink.failures, "warnings": warnings, "ticks": tick + 1}}))
""")


@pytest.mark.skipif(sys.platform != "linux", reason="file size limit via RLIMIT_FSIZE")
def test_a_full_disk_disables_the_sink_once_and_the_run_goes_on(tmp_path):
    root = str(Path(__file__).parents[2])
    script = DISK_FULL_SCRIPT.format(root=root, out=str(tmp_path))
    result = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.splitlines()[-1])
    assert report["ticks"] == 400 and report["failures"] == 1
    (warning,) = report["warnings"]
    assert "log_tick" in warning
    assert (tmp_path / "recording.rrd").stat().st_size > 0


@pytest.mark.skipif(sys.platform != "linux", reason="display detection by environment")
def test_spawn_without_a_display_saves_instead_with_one_warning(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    warnings = []
    sink = RerunSink(VizConfig(mode="spawn", out_dir=tmp_path), warn=warnings.append)
    assert sink.mode == "save" and len(warnings) == 1
    run_loop(sink)
    assert "world/agents" in chunks_by_entity(tmp_path / "recording.rrd")


def test_spawn_whose_viewer_fails_saves_instead_with_one_warning(tmp_path, monkeypatch):
    monkeypatch.setenv("DISPLAY", ":99")

    def no_viewer(self, **kwargs):
        raise RuntimeError("failed to start rerun viewer")

    monkeypatch.setattr(rr.RecordingStream, "spawn", no_viewer)
    with pytest.warns(RuntimeWarning, match="saving instead"):
        sink = RerunSink(VizConfig(mode="spawn", out_dir=tmp_path))
    run_loop(sink)
    assert sink.mode == "save" and sink.failures == 0
    assert (tmp_path / "recording.rrd").stat().st_size > 0


def test_off_writes_nothing_and_logs_nothing(tmp_path, log_calls):
    sink = RerunSink(VizConfig(mode="off", out_dir=tmp_path / "run"))
    run_loop(sink)
    assert not sink.enabled and log_calls == [] and not (tmp_path / "run").exists()


def test_same_seed_same_recording_id_other_seed_differs(tmp_path):
    ids = []
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path / name, seed=seed))
        sink.close()
        (recording,) = RrdReader(sink.path).recordings()
        assert recording.application_id == "simloop"
        ids.append(recording.recording_id)
    assert ids[0] == ids[1] != ids[2]


def test_footprints_turn_with_the_heading():
    outline = footprint_outlines(
        np.array([[10.0, 5.0]]), np.array([np.pi / 2]), np.array([4.0]), np.array([2.0])
    )[0]
    np.testing.assert_allclose(outline.min(axis=0), [9.0, 3.0], atol=1e-9)
    np.testing.assert_allclose(outline.max(axis=0), [11.0, 7.0], atol=1e-9)
    np.testing.assert_allclose(outline[0], outline[-1])


def test_ellipses_lie_at_one_sigma_of_the_correlated_gaussian():
    mean, sigma, rho = np.array([[3.0, -1.0]]), np.array([[2.0, 0.5]]), np.array([0.7])
    points = sigma_ellipses(mean, sigma, rho, vertices=16)[0]
    cov = np.array([[4.0, 0.7 * 2.0 * 0.5], [0.7 * 2.0 * 0.5, 0.25]])
    offsets = points - mean
    mahalanobis = np.einsum("ni,ij,nj->n", offsets, np.linalg.inv(cov), offsets)
    np.testing.assert_allclose(mahalanobis, 1.0, rtol=1e-9)


def test_bad_input_raises_simloop_error_and_leaves_the_sink_on(tmp_path):
    with pytest.raises(SimloopError, match="mode"):
        VizConfig(mode="video")
    with pytest.raises(SimloopError, match="AgentsFrame.positions"):
        AgentsFrame(
            np.arange(3), np.zeros((2, 2)), np.zeros(3), np.ones(3), np.ones(3), np.zeros(3, bool)
        )
    sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path))
    agents, _, _ = make_frames(np.random.default_rng(0), n_agents=3)
    with pytest.raises(SimloopError, match="history"):
        sink.log_tick(0, 0.0, agents, np.zeros((3, 20, 3)))
    with pytest.raises(SimloopError, match="scalar name"):
        sink.log_scalars(0, 0.0, {"online_ade//merge": 1.0})
    assert sink.enabled and sink.failures == 0
    sink.close()
