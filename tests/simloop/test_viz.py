"""The Rerun sink as the online loop uses it: the recorded entities, timelines and faults."""

import json
import subprocess
import sys
import textwrap
import uuid
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from bench.rerun_log import FrameShape, synthetic_tick
from simloop.errors import SimloopError
from simloop.viz import (
    AgentsFrame,
    PredictionsFrame,
    RerunSink,
    VizConfig,
    footprint_outlines,
    sigma_ellipses,
)

RERUN_CLI = Path(sys.executable).with_name("rerun")
AGENT_KINDS = ("", "/history", "/prediction", "/prediction/uncertainty", "/ground_truth")
"""The entities of each agent below ``world/agents/<id>``; its CV path is ``world/cv/<id>``."""
CONTRACT = {
    "world/map",
    "legend",
    "events",
    "metrics/online_ade/sumo:merge",
    "metrics/loss",
    *(f"world/agents/{track_id}{kind}" for track_id in (1, 2, 30) for kind in AGENT_KINDS),
    *(f"world/cv/{track_id}" for track_id in (1, 2, 30)),
}


def make_frames(rng, n_agents=30):
    """A tick's agents (agent 0 the ego), their NaN-padded histories and predictions."""
    return synthetic_tick(rng, FrameShape(n_agents=n_agents, n_predicted=n_agents))[:3]


def run_loop(sink, ticks=6, gt_tick=1, seed=0):
    """Drive a sink as the loop does; the ground truth of ``gt_tick`` is logged at the end."""
    rng = np.random.default_rng(seed)
    sink.log_map(
        0,
        0.0,
        "sumo:merge",
        [np.array([[0.0, 0.0], [100.0, 0.0]]), np.array([[0.0, 3.5], [50.0, 3.5], [100.0, 4.0]])],
    )
    sink.log_event(0, 0.0, "scenario sumo:merge")
    for tick in range(ticks):
        agents, history, predictions = make_frames(rng)
        sink.log_tick(tick, tick * 0.1, agents, history, predictions)
        sink.log_scalars(tick, tick * 0.1, {"online_ade/sumo:merge": 1.0 + tick, "loss": 0.5})
    sink.log_ground_truth(gt_tick, gt_tick * 0.1, np.arange(1, 4), rng.normal(size=(3, 40, 2)))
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
    assert not map_chunk.is_static
    assert map_chunk.to_record_batch()["scenario"].to_pylist() == [["sumo:merge"]]
    assert map_chunk.to_record_batch()["tick"].to_pylist() == [0]
    for name in CONTRACT - {"legend"}:
        temporal = [chunk for chunk in chunks[name] if not chunk.is_static]
        assert temporal, name
        for chunk in temporal:
            assert {"tick", "sim_time"} <= set(chunk.timeline_names), name
    for track_id in (1, 30):  # every agent is on every tick
        ticks = [
            t
            for c in chunks[f"world/agents/{track_id}"]
            if not c.is_static
            for t in c.to_record_batch()["tick"].to_pylist()
        ]
        assert sorted(ticks) == list(range(6))


def test_ground_truth_is_logged_on_the_tick_its_prediction_was_made(tmp_path):
    sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path))
    run_loop(sink, ticks=6, gt_tick=2)
    rows = [
        row
        for row in rows_by_entity(sink.path)["world/agents/2/ground_truth"]
        if "tick" in row and row["LineStrips2D:strips"] is not None
    ]
    # an empty placeholder on every tick, and the truth (40 frames) on the tick made, 2
    assert {row["tick"]: [len(s) for s in row["LineStrips2D:strips"]] for row in rows} == {
        0: [],
        1: [],
        2: [40],
        3: [],
        4: [],
        5: [],
    }
    (made,) = [row for row in rows if row["LineStrips2D:strips"]]
    assert made["sim_time"].value == 200_000_000  # ns


@pytest.fixture
def sends(monkeypatch):
    """Every rerun.send_record_batch call's (number of rows, entities, static?), in order."""
    calls = []
    original = rr.send_record_batch

    def counting(batch, *args, **kwargs):
        entities = {
            f.metadata[b"rerun:entity_path"].decode()
            for f in batch.schema
            if f.metadata and b"rerun:entity_path" in f.metadata
        }
        calls.append((batch.num_rows, entities, kwargs.get("index", "auto") is None))
        return original(batch, *args, **kwargs)

    monkeypatch.setattr(rr, "send_record_batch", counting)
    return calls


def test_per_agent_entities_of_batch_ticks_ticks_go_out_in_one_send(tmp_path, log_calls, sends):
    sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path, batch_ticks=4))
    rng = np.random.default_rng(1)
    frames = [make_frames(rng, n_agents=30) for _ in range(8)]
    for tick in range(3):
        sink.log_tick(tick, tick * 0.1, *frames[tick])
    assert sends == [] and not [c for c in log_calls if c.startswith("world")]
    sink.log_tick(3, 0.3, *frames[3])  # the fourth tick sends the four
    agents = {f"/world/agents/{i}" for i in range(1, 31)}
    ((static_rows, static, is_static), follow, (rows, temporal, is_temporal_static)) = sends
    assert (static_rows, is_static, rows, is_temporal_static) == (1, True, 4, False)
    assert agents <= static and agents <= temporal and len(temporal) == 30 * 6
    assert follow == (4, {"/world"}, False)  # the ego's transform goes out before the ticks
    for tick in range(4, 8):
        sink.log_tick(tick, tick * 0.1, *frames[tick])
    assert [(n, is_static) for n, _, is_static in sends[3:]] == [(4, False)] * 2  # no new agents
    sink.log_ground_truth(0, 0.0, np.arange(1, 31), rng.normal(size=(30, 40, 2)))
    assert len(sends) == 5  # held until the next send
    sink.close()
    assert [(n, is_static) for n, _, is_static in sends[5:]] == [(1, False)]  # tick 0's truth
    assert not [c for c in log_calls if c.startswith("world")]


def test_a_sink_that_fails_mid_run_warns_once_and_the_run_goes_on(
    tmp_path, monkeypatch, log_calls, sends
):
    warnings = []
    sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path, batch_ticks=2), warn=warnings.append)
    counting = rr.send_record_batch

    def failing(batch, *args, **kwargs):
        counting(batch, *args, **kwargs)
        if len(sends) > 3:
            raise OSError(28, "No space left on device")

    monkeypatch.setattr(rr, "send_record_batch", failing)
    run_loop(sink, ticks=8)
    calls_when_failed = (len(log_calls), len(sends))
    assert calls_when_failed[1] == 4
    run_loop(sink, ticks=3)
    assert sink.failures == 1 and not sink.enabled
    assert len(warnings) == 1 and "No space left" in warnings[0] and "log_tick" in warnings[0]
    assert (len(log_calls), len(sends)) == calls_when_failed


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
    off, incomplete = report["warnings"]
    assert "log_tick" in off and "recording.rrd has no footer" in incomplete
    assert not (tmp_path / "recording.rrd").exists()
    assert (tmp_path / "recording.rrd.incomplete").stat().st_size > 0


@pytest.mark.skipif(sys.platform != "linux", reason="display detection by environment")
def test_spawn_without_a_display_saves_instead_with_one_warning(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    warnings = []
    sink = RerunSink(VizConfig(mode="spawn", out_dir=tmp_path), warn=warnings.append)
    assert sink.mode == "save" and len(warnings) == 1
    run_loop(sink)
    assert "world/agents/1" in chunks_by_entity(tmp_path / "recording.rrd")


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
    stranger = PredictionsFrame([2, 99], np.zeros((2, 40, 2)), np.ones((2, 40, 2)))
    with pytest.raises(SimloopError, match=r"predictions: track ids \[99\] are not agents"):
        sink.log_tick(0, 0.0, agents, None, stranger)
    assert sink.enabled and sink.failures == 0
    sink.close()


# --- Recording content: a hand-made two-tick run, saved and read back from the .rrd ----------

NAN = np.nan

# Tick 0: three agents, the ego (42) in the middle; 7 and 42 are predicted, 105 is not.
TICK0_AGENTS = AgentsFrame(
    track_ids=[7, 42, 105],
    positions=[[0.0, 0.0], [10.0, 0.0], [20.0, 5.0]],
    headings=[0.0, 0.0, np.pi / 2],
    lengths=[4.0, 4.5, 4.0],
    widths=[2.0, 1.8, 2.0],
    is_ego=[False, True, False],
)
# Observed frames (NaN: not observed yet): 7 all four, 42 the last three, 105 the last two.
TICK0_HISTORY = np.array(
    [
        [[-3.0, 0.0], [-2.0, 0.0], [-1.0, 0.0], [0.0, 0.0]],
        [[NAN, NAN], [7.0, 0.0], [8.5, 0.0], [10.0, 0.0]],
        [[NAN, NAN], [NAN, NAN], [20.0, 4.0], [20.0, 5.0]],
    ]
)
# 40 predicted frames (4 s at the default 10 Hz); frame k (1..40) lies k * 0.1 s ahead.
# Track 7's mean at frame k is (k, 0) m, track 42's (10, -k / 2) m; sigma is (k / 10, k / 20) m,
# rho 0 (axis-aligned ellipses).
FRAME_K = np.arange(1.0, 41.0)
TICK0_PREDICTIONS = PredictionsFrame(
    track_ids=[7, 42],
    mean=np.stack(
        [
            np.stack([FRAME_K, np.zeros(40)], axis=-1),
            np.stack([np.full(40, 10.0), -FRAME_K / 2], axis=-1),
        ]
    ),
    sigma=np.broadcast_to(np.stack([FRAME_K / 10, FRAME_K / 20], axis=-1), (2, 40, 2)),
    # constant velocity: 7 at (k, k / 4), 42 at (10 + k / 10, 0)
    cv=np.stack(
        [
            np.stack([FRAME_K, FRAME_K / 4], axis=-1),
            np.stack([10.0 + FRAME_K / 10, np.zeros(40)], axis=-1),
        ]
    ),
)
# The actual futures of tick 0's predictions, learnt later; 42's third frame is not known.
TICK0_GROUND_TRUTH = np.array(
    [
        [[1.0, 0.5], [2.0, 1.0], [3.0, 1.5]],
        [[10.0, -0.5], [10.0, -1.0], [NAN, NAN]],
    ]
)
# Tick 1: 7 has left, 300 and 8 appeared; the ego (42) is third; no predictions this tick.
TICK1_AGENTS = AgentsFrame(
    track_ids=[105, 300, 42, 8],
    positions=[[20.0, 6.0], [30.0, -2.0], [11.0, 0.0], [-5.0, 3.5]],
    headings=[0.0, 0.0, 0.0, 0.0],
    lengths=[4.0, 4.0, 4.5, 4.0],
    widths=[2.0, 2.0, 1.8, 2.0],
    is_ego=[False, False, True, False],
)
# Observed frames: 105 three, 300 one (it just appeared), 42 four, 8 two.
TICK1_HISTORY = np.array(
    [
        [[NAN, NAN], [20.0, 4.0], [20.0, 5.0], [20.0, 6.0]],
        [[NAN, NAN], [NAN, NAN], [NAN, NAN], [30.0, -2.0]],
        [[7.0, 0.0], [8.5, 0.0], [10.0, 0.0], [11.0, 0.0]],
        [[NAN, NAN], [NAN, NAN], [-5.0, 3.0], [-5.0, 3.5]],
    ]
)


def rows_by_entity(path, blueprint=False):
    """Every row of the file's recording (or blueprint) as {entity: [{column: value}]}."""
    reader = RrdReader(path)
    store = reader.blueprints()[0] if blueprint else None
    rows = {}
    for chunk in reader.stream(store=store):
        name = chunk.entity_path.lstrip("/").replace("\\", "")
        columns = chunk.to_record_batch().to_pydict()
        rows.setdefault(name, []).extend(
            {column: values[i] for column, values in columns.items()} for i in range(chunk.num_rows)
        )
    return rows


@pytest.fixture
def recorded(tmp_path):
    """The recording and blueprint rows of the hand-made run.

    Saved anew for each test (a few ms): with a module-wide recording, only the first test
    would be seen to run the sink, and mutation testing would miss what the others check."""
    sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path))
    sink.log_map(0, 0.0, "merge", [np.array([[0.0, 0.0], [100.0, 0.0]])])
    sink.log_tick(0, 0.0, TICK0_AGENTS, TICK0_HISTORY, TICK0_PREDICTIONS)
    sink.log_scalars(0, 0.0, {"online_ade/merge": 1.25, "online_cv_ade/merge": 2.0})
    sink.log_tick(1, 0.1, TICK1_AGENTS, TICK1_HISTORY)
    sink.log_scalars(1, 0.1, {"online_ade/merge": 1.75, "online_cv_ade/merge": 2.5})
    sink.log_ground_truth(0, 0.0, np.array([7, 42]), TICK0_GROUND_TRUTH)
    sink.close()
    assert sink.failures == 0
    return rows_by_entity(sink.path), rows_by_entity(sink.path, blueprint=True)


@pytest.fixture
def recording(recorded):
    """The recording's rows, {entity: [{column: value}]}."""
    return recorded[0]


def at_tick(recording, entity, tick):
    """The one row of ``entity`` logged at ``tick``."""
    (row,) = [row for row in recording[entity] if row.get("tick") == tick]
    return row


def static_of(recording, entity):
    """The one static row (no timeline) of ``entity``."""
    (row,) = [row for row in recording[entity] if "tick" not in row]
    return row


def world_xy(logged) -> np.ndarray:
    """Logged positions (y negated for Rerun's y-down view) back in world axes, float [k, 2]."""
    return np.array(logged, dtype=np.float64).reshape(-1, 2) * [1.0, -1.0] + 0.0


def strips_at(recording, entity, tick):
    """The line strips of ``entity`` at ``tick`` in world axes, float arrays [k, 2]."""
    strips = at_tick(recording, entity, tick)["LineStrips2D:strips"]
    return [world_xy(strip) for strip in strips]


def test_each_agent_is_labelled_with_its_track_id_just_above_its_footprint(recording):
    # the anchor is straight up (world +y) from the centre by half the diagonal + label_gap
    # (2 m): 4 x 2 m agents by sqrt(20) / 2 + 2, the 4.5 x 1.8 m ego by sqrt(23.49) / 2 + 2
    lift = {4.0: np.sqrt(20.0) / 2 + 2.0, 4.5: np.sqrt(23.49) / 2 + 2.0}
    for tick, agents in ((0, TICK0_AGENTS), (1, TICK1_AGENTS)):
        for track_id, (x, y), length in zip(
            agents.track_ids, agents.positions, agents.lengths, strict=True
        ):
            entity = f"world/agents/{track_id}"
            assert static_of(recording, entity)["Points2D:labels"] == [str(track_id)]
            anchor = world_xy(at_tick(recording, entity, tick)["Points2D:positions"])
            np.testing.assert_allclose(anchor, [[x, y + lift[length]]], atol=1e-5)


def test_the_ego_is_of_the_ego_class_and_every_other_agent_of_the_agent_class(recording):
    for tick, agents in ((0, TICK0_AGENTS), (1, TICK1_AGENTS)):
        for track_id, is_ego in zip(agents.track_ids, agents.is_ego, strict=True):
            row = at_tick(recording, f"world/agents/{track_id}", tick)
            wanted = [1] if is_ego else [2]  # EGO, AGENT
            assert row["Points2D:class_ids"] == wanted and row["LineStrips2D:class_ids"] == wanted


# VizStyle's documented colours as rerun's packed RGBA (0xRRGGBBAA, alpha 255), by class id.
CLASS_LOOKS = {
    1: ("ego", 0xE63946FF),  # (230, 57, 70)
    2: ("agent", 0x457B9DFF),  # (69, 123, 157)
    3: ("history", 0x78A0BEFF),  # (120, 160, 190)
    4: ("prediction", 0xF4A261FF),  # (244, 162, 97)
    5: ("1-sigma", 0xF4C88CFF),  # (244, 200, 140)
    6: ("truth", 0x2A9D8FFF),  # (42, 157, 143)
    7: ("CV", 0x9B59B6FF),  # (155, 89, 182)
    8: ("map", 0x969696FF),  # (150, 150, 150)
}
# Class id and line radius (m) of each path entity: paths 0.12 m, ellipses 0.08 m.
PATH_LOOKS = {
    "history": (3, 0.12),
    "prediction": (4, 0.12),
    "prediction/uncertainty": (5, 0.08),
    "ground_truth": (6, 0.12),
}


def test_the_annotation_context_gives_each_class_its_style_colour_and_name(recording):
    (context,) = static_of(recording, "")["AnnotationContext:context"]
    found = {
        c["class_id"]: (
            c["class_description"]["info"]["label"],
            c["class_description"]["info"]["color"],
        )
        for c in context
    }
    assert found == CLASS_LOOKS


def test_each_path_entity_has_its_class_and_radius_and_no_class_label(recording):
    for track_id in (7, 42, 105, 300, 8):
        for kind, (class_id, radius) in PATH_LOOKS.items():
            row = static_of(recording, f"world/agents/{track_id}/{kind}")
            assert row["LineStrips2D:class_ids"] == [class_id], kind
            assert row["LineStrips2D:radii"] == [pytest.approx(radius)], kind
            assert row["LineStrips2D:show_labels"] == [False], kind
        cv = static_of(recording, f"world/cv/{track_id}")
        assert cv["LineStrips2D:class_ids"] == [7] and cv["LineStrips2D:show_labels"] == [False]
        agent = static_of(recording, f"world/agents/{track_id}")
        assert agent["LineStrips2D:radii"] == [pytest.approx(0.08)]
        assert agent["LineStrips2D:show_labels"] == [False]  # the anchor carries the label
    (legend,) = recording["legend"]
    assert legend["LineStrips2D:class_ids"] == list(CLASS_LOOKS)
    assert legend["LineStrips2D:labels"] == [name for name, _ in CLASS_LOOKS.values()]
    assert at_tick(recording, "world/map", 0)["LineStrips2D:class_ids"] == [8]


def test_agent_footprints_are_length_by_width_boxes_turned_by_the_heading(recording):
    # 7: 4 x 2 m, heading 0, at (0, 0); 42: 4.5 x 1.8 m, heading 0, at (10, 0);
    # 105: 4 x 2 m turned a quarter turn at (20, 5), so 2 m wide in x and 4 m long in y.
    boxes = {
        7: ([-2.0, -1.0], [2.0, 1.0]),
        42: ([7.75, -0.9], [12.25, 0.9]),
        105: ([19.0, 3.0], [21.0, 7.0]),
    }
    for track_id, (low, high) in boxes.items():
        (outline,) = strips_at(recording, f"world/agents/{track_id}", 0)
        assert len(outline) == 5  # a closed rectangle
        np.testing.assert_allclose(outline[0], outline[-1])
        np.testing.assert_allclose(outline.min(axis=0), low, atol=1e-5)
        np.testing.assert_allclose(outline.max(axis=0), high, atol=1e-5)


def test_each_agent_history_holds_every_observed_frame_of_that_agent(recording):
    # Observed (finite) frames, from TICK0_HISTORY and TICK1_HISTORY.
    expected = {
        0: {
            7: [[-3.0, 0.0], [-2.0, 0.0], [-1.0, 0.0], [0.0, 0.0]],
            42: [[7.0, 0.0], [8.5, 0.0], [10.0, 0.0]],
            105: [[20.0, 4.0], [20.0, 5.0]],
        },
        1: {
            105: [[20.0, 4.0], [20.0, 5.0], [20.0, 6.0]],
            300: [[30.0, -2.0]],
            42: [[7.0, 0.0], [8.5, 0.0], [10.0, 0.0], [11.0, 0.0]],
            8: [[-5.0, 3.0], [-5.0, 3.5]],
        },
    }
    for tick, paths in expected.items():
        for track_id, path in paths.items():
            strips = strips_at(recording, f"world/agents/{track_id}/history", tick)
            assert [s.tolist() for s in strips] == [path], (tick, track_id)


def test_each_predicted_agent_has_its_mean_path_and_the_others_an_empty_one(recording):
    # Frame k of 1..40: track 7 at (k, 0), track 42 at (10, -k / 2); 105 is not predicted.
    (seven,) = strips_at(recording, "world/agents/7/prediction", 0)
    (ego,) = strips_at(recording, "world/agents/42/prediction", 0)
    assert seven.tolist() == [[float(k), 0.0] for k in range(1, 41)]
    assert ego.tolist() == [[10.0, -k / 2] for k in range(1, 41)]
    assert strips_at(recording, "world/agents/105/prediction", 0) == []


def test_each_predicted_agent_has_its_constant_velocity_path_beside_the_prediction(recording):
    (seven,) = strips_at(recording, "world/cv/7", 0)
    (ego,) = strips_at(recording, "world/cv/42", 0)
    assert seven.tolist() == [[float(k), k / 4] for k in range(1, 41)]
    np.testing.assert_allclose(ego, [[10.0 + k / 10, 0.0] for k in range(1, 41)], atol=1e-5)
    assert strips_at(recording, "world/cv/105", 0) == []


def test_ground_truth_is_the_known_actual_future_on_the_tick_made_and_empty_elsewhere(recording):
    assert [s.tolist() for s in strips_at(recording, "world/agents/7/ground_truth", 0)] == [
        [[1.0, 0.5], [2.0, 1.0], [3.0, 1.5]]
    ]
    assert [s.tolist() for s in strips_at(recording, "world/agents/42/ground_truth", 0)] == [
        [[10.0, -0.5], [10.0, -1.0]]  # the unknown (NaN) third frame is left out
    ]
    assert strips_at(recording, "world/agents/105/ground_truth", 0) == []
    assert strips_at(recording, "world/agents/42/ground_truth", 1) == []


def test_uncertainty_ellipses_at_1_2_3_and_4_s_centred_on_the_mean_path(recording):
    # 1, 2, 3, 4 s are frames 10, 20, 30, 40: centres (10, 0) .. (40, 0) for track 7 and
    # (10, -5) .. (10, -20) for track 42; 1-sigma half axes (k / 10, k / 20) = (1, 0.5) .. (4, 2).
    for track_id, centre in ((7, lambda h: (10.0 * h, 0.0)), (42, lambda h: (10.0, -5.0 * h))):
        ellipses = strips_at(recording, f"world/agents/{track_id}/prediction/uncertainty", 0)
        found = [
            (
                tuple(np.round((e.min(axis=0) + e.max(axis=0)) / 2, 4).tolist()),
                tuple(np.round((e.max(axis=0) - e.min(axis=0)) / 2, 4).tolist()),
            )
            for e in ellipses
        ]
        assert found == [(centre(h), (1.0 * h, 0.5 * h)) for h in (1, 2, 3, 4)]
        for ellipse in ellipses:
            np.testing.assert_allclose(ellipse[0], ellipse[-1], atol=1e-5)  # closed


def test_a_tick_without_predictions_empties_the_previous_ones(recording):
    for entity in ("world/agents/42/prediction", "world/agents/42/prediction/uncertainty"):
        assert strips_at(recording, entity, 1) == []
    assert strips_at(recording, "world/cv/42", 1) == []


def test_world_moves_by_minus_the_ego_position_so_the_ego_view_follows_the_ego(recording):
    # the ego, 42, is at (10, 0) on tick 0 and (11, 0) on tick 1: world y as logged is negated
    shifts = {row["tick"]: row["Transform3D:translation"] for row in recording["world"]}
    assert shifts == {0: [[-10.0, 0.0, 0.0]], 1: [[-11.0, 0.0, 0.0]]}


def test_an_agent_that_leaves_is_cleared_and_one_that_comes_is_absent_before(recording):
    # 7 is on tick 0 and not on tick 1: a recursive clear of its entity and of its CV path
    for entity in ("world/agents/7", "world/cv/7"):
        assert at_tick(recording, entity, 1)["Clear:is_recursive"] == [True]
        assert at_tick(recording, entity, 1)["LineStrips2D:strips"] is None
    assert "Clear:is_recursive" not in at_tick(recording, "world/agents/42", 1)  # 42 stays
    # 300 comes on tick 1: nothing at all on tick 0 (null, not an empty list)
    for kind in AGENT_KINDS:
        assert at_tick(recording, f"world/agents/300{kind}", 0)["LineStrips2D:strips"] is None


def test_metric_series_hold_the_logged_values_per_tick(recording):
    for entity, values in (
        ("metrics/online_ade/merge", [1.25, 1.75]),
        ("metrics/online_cv_ade/merge", [2.0, 2.5]),
    ):
        assert [at_tick(recording, entity, t)["Scalars:scalars"] for t in (0, 1)] == [
            [v] for v in values
        ]


def test_the_saved_blueprint_puts_the_world_map_beside_the_metric_series_with_cv_baselines(
    recorded, tmp_path
):
    _, blueprint = recorded

    def one(entity, column):
        (row,) = blueprint[entity]
        return row[column]

    views = {
        entity: (
            one(entity, "ViewBlueprint:display_name")[0],
            one(entity, "ViewBlueprint:class_identifier")[0],
            one(entity, "ViewBlueprint:space_origin")[0],
            one(f"{entity}/ViewContents", "ViewContents:query"),
        )
        for entity in blueprint
        if entity.startswith("view/") and entity.count("/") == 1
    }
    (root_id,) = one("viewport", "ViewportBlueprint:root_container")
    root = f"container/{uuid.UUID(bytes=bytes(root_id))}"
    assert one(root, "ContainerBlueprint:container_kind") == [2]  # ContainerKind.Horizontal
    assert one(root, "ContainerBlueprint:col_shares") == [3.0, 2.0]  # the map gets 3/5
    left, column = one(root, "ContainerBlueprint:contents")
    assert one(left, "ContainerBlueprint:container_kind") == [3]  # ContainerKind.Vertical
    tabs, legend = one(left, "ContainerBlueprint:contents")
    assert views[legend] == ("legend", "2D", "legend", ["$origin/**"])
    assert one(left, "ContainerBlueprint:row_shares") == [9.0, 1.0]  # the legend a thin strip
    (legend_bounds,) = blueprint[f"{legend}/VisualBounds2D"]
    (frame,) = legend_bounds["VisualBounds2D:range"]
    (drawn,) = recorded[0]["legend"]
    (legend_chunk,) = chunks_by_entity(tmp_path / "recording.rrd")["legend"]
    assert legend_chunk.is_static  # shown at every tick
    lines = [np.array(strip) for strip in drawn["LineStrips2D:strips"]]
    assert drawn["LineStrips2D:radii"] == [pytest.approx(0.25)]
    for line in lines:  # every line horizontal, 4 m long, inside the legend view's bounds
        assert line[0][1] == line[1][1] == 0.0 and line[1][0] - line[0][0] == 4.0
        assert frame["x_range"][0] < line[0][0] and line[1][0] < frame["x_range"][1]
        assert frame["y_range"][0] < line[0][1] - 0.25 and line[0][1] + 0.25 < frame["y_range"][1]
    starts = [line[0][0] for line in lines]
    assert starts == sorted(starts) and np.diff(starts).min() == 10.0  # side by side, apart
    assert one(tabs, "ContainerBlueprint:container_kind") == [1]  # ContainerKind.Tabs
    assert (
        one(tabs, "ContainerBlueprint:active_tab") == one(tabs, "ContainerBlueprint:contents")[:1]
    )
    ego_view, map_view = one(tabs, "ContainerBlueprint:contents")
    assert views[ego_view] == ("around the ego", "2D", "/", ["+ /world/**"])
    assert views[map_view] == ("map", "2D", "world", ["$origin/**"])
    for view in (ego_view, map_view):
        (cv_hidden,) = blueprint[f"{view}/ViewContents/overrides/world/cv/visualizers"]
        assert cv_hidden["EntityBehavior:visible"] == [False]  # CV paths off until clicked on
    (bounds,) = blueprint[f"{ego_view}/VisualBounds2D"]
    assert bounds["VisualBounds2D:range"] == [{"x_range": [-60.0, 60.0], "y_range": [-30.0, 30.0]}]
    assert one(column, "ContainerBlueprint:container_kind") == [3]  # ContainerKind.Vertical
    assert [views[v] for v in one(column, "ContainerBlueprint:contents")] == [
        (
            "online_ade (and CV, gated)",
            "TimeSeries",
            "metrics",
            ["metrics/online_ade/**", "metrics/online_cv_ade/**", "metrics/online_gated_ade/**"],
        ),
        (
            "holdout_ade (and CV)",
            "TimeSeries",
            "metrics",
            ["metrics/holdout_ade/**", "metrics/holdout_cv_ade/**"],
        ),
        ("cv_gate (CV's share)", "TimeSeries", "metrics", ["metrics/cv_gate/**"]),
        ("loss", "TimeSeries", "metrics", ["metrics/loss/**"]),
        ("memory", "TimeSeries", "metrics", ["metrics/memory/**"]),
        ("weighted_ckld", "TimeSeries", "metrics", ["metrics/weighted_ckld/**"]),
        ("projections", "TimeSeries", "metrics", ["metrics/projections/**"]),
        ("events", "TextLog", "events", ["$origin/**"]),
    ]
    assert one("time_panel", "TimePanelBlueprint:timeline") == ["tick"]


@pytest.mark.parametrize(
    "lines",
    [
        [np.array([[0.0, 0.0], [100.0, 0.0]]), np.array([[0.0, 3.5], [50.0, 3.5], [100.0, 4.0]])],
        [],
    ],
)
def test_the_map_holds_each_road_line_as_one_strip(tmp_path, lines):
    sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path))
    sink.log_map(0, 0.0, "sumo:merge", lines)
    sink.close()
    assert sink.failures == 0
    (row,) = rows_by_entity(sink.path)["world/map"]
    strips = [world_xy(s) for s in row["LineStrips2D:strips"]]
    assert len(strips) == len(lines)
    for strip, line in zip(strips, lines, strict=True):
        np.testing.assert_array_equal(strip, line)


def _signed_area(path: np.ndarray) -> float:
    """Shoelace area of a closed-up path (y up): positive when it turns counter-clockwise."""
    x, y = path[:, 0], path[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def test_a_counter_clockwise_turn_stays_counter_clockwise_on_screen(tmp_path):
    turn = np.linspace(0.0, np.pi, 20)
    path = np.stack([10.0 * np.cos(turn), 10.0 * np.sin(turn)], axis=-1)  # world, y up
    agents, _, _ = make_frames(np.random.default_rng(0), n_agents=2)
    sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path))
    sink.log_tick(0, 0.0, agents, np.stack([path, path + 50.0]))
    sink.close()
    (row,) = [
        row
        for row in rows_by_entity(sink.path)[f"world/agents/{agents.track_ids[0]}/history"]
        if "tick" in row
    ]
    logged = np.array(row["LineStrips2D:strips"][0], dtype=np.float64).reshape(-1, 2)
    on_screen = logged * [1.0, -1.0]  # Rerun's 2-D view draws y down: what a person sees, y up
    assert _signed_area(path) > 0
    assert _signed_area(on_screen) == pytest.approx(_signed_area(path), rel=1e-5)


def test_ticks_without_agents_send_nothing_and_leave_the_sink_on(tmp_path, sends):
    nobody = AgentsFrame([], np.zeros((0, 2)), [], [], [], [])
    sink = RerunSink(VizConfig(mode="save", out_dir=tmp_path, batch_ticks=2))
    sink.log_tick(0, 0.0, nobody)
    sink.log_tick(1, 0.1, nobody)
    assert sends == [] and sink.enabled
    agents, history, _ = make_frames(np.random.default_rng(0), n_agents=2)
    sink.log_tick(2, 0.2, agents, history)
    sink.log_tick(3, 0.3, nobody)  # both leave: cleared on tick 3
    sink.close()
    assert sink.enabled is False and sink.failures == 0
    rows = rows_by_entity(sink.path)["world/agents/1"]
    assert {row["tick"]: row.get("Clear:is_recursive") for row in rows if "tick" in row} == {
        2: None,
        3: [True],
    }
