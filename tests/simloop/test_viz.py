"""The Rerun sink as the online loop uses it: the recorded entities, timelines and faults."""

import json
import subprocess
import sys
import textwrap
import uuid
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
    PredictionsFrame,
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
    assert not map_chunk.is_static
    assert map_chunk.to_record_batch()["scenario"].to_pylist() == [["sumo:merge"]]
    assert map_chunk.to_record_batch()["tick"].to_pylist() == [0]
    for name in CONTRACT:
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


# --- Recording content: a hand-made two-tick run, saved and read back from the .rrd ----------

NAN = np.nan
# VizStyle's documented colours as rerun's packed RGBA (0xRRGGBBAA, alpha 255):
# agent_color (69, 123, 157) = 0x45 0x7B 0x9D; ego_color (230, 57, 70) = 0xE6 0x39 0x46.
AGENT_RGBA = 0x457B9DFF
EGO_RGBA = 0xE63946FF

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


def world_xy(logged) -> np.ndarray:
    """Logged positions (y negated for Rerun's y-down view) back in world axes, float [k, 2]."""
    return np.array(logged, dtype=np.float64).reshape(-1, 2) * [1.0, -1.0] + 0.0


def strips_at(recording, entity, tick):
    """The line strips of ``entity`` at ``tick`` in world axes, float arrays [k, 2]."""
    strips = at_tick(recording, entity, tick)["LineStrips2D:strips"]
    return [world_xy(strip) for strip in strips]


def test_each_agent_point_is_labelled_with_its_track_id(recording):
    for tick, ids, positions in (
        (0, ["7", "42", "105"], [[0.0, 0.0], [10.0, 0.0], [20.0, 5.0]]),
        (1, ["105", "300", "42", "8"], [[20.0, 6.0], [30.0, -2.0], [11.0, 0.0], [-5.0, 3.5]]),
    ):
        row = at_tick(recording, "world/agents", tick)
        assert row["Points2D:labels"] == ids
        assert world_xy(row["Points2D:positions"]).tolist() == positions


def test_the_ego_has_its_own_colour_and_the_other_agents_share_the_agent_colour(recording):
    for tick, ego_index, n in ((0, 1, 3), (1, 2, 4)):
        row = at_tick(recording, "world/agents", tick)
        for column in ("Points2D:colors", "LineStrips2D:colors"):  # centres and footprints
            colors = row[column]
            assert len(colors) == n, column
            others = colors[:ego_index] + colors[ego_index + 1 :]
            assert colors[ego_index] == EGO_RGBA and colors[ego_index] not in others, column
            assert others == [AGENT_RGBA] * (n - 1), column


# VizStyle's documented colour (packed 0xRRGGBBAA) and line radius (m) of each line entity:
# map (150, 150, 150) 0.1; history (120, 160, 190) and predictions (244, 162, 97) 0.12;
# uncertainty (244, 200, 140) 0.08; ground truth (42, 157, 143) 0.12.
LINE_LOOKS = {
    "world/map": (0x969696FF, 0.1),
    "world/history": (0x78A0BEFF, 0.12),
    "world/predictions": (0xF4A261FF, 0.12),
    "world/predictions/uncertainty": (0xF4C88CFF, 0.08),
    "world/ground_truth": (0x2A9D8FFF, 0.12),
}


def test_each_line_entity_has_its_style_colour_and_radius(recording):
    for entity, (rgba, radius) in LINE_LOOKS.items():
        row = at_tick(recording, entity, 0)
        assert row["LineStrips2D:colors"] == [rgba], entity
        assert row["LineStrips2D:radii"] == [pytest.approx(radius)], entity
    agents = at_tick(recording, "world/agents", 0)  # centres 0.4 m, footprint lines 0.08 m
    assert agents["Points2D:radii"] == [pytest.approx(0.4)]
    assert agents["LineStrips2D:radii"] == [pytest.approx(0.08)]


def test_agent_footprints_are_length_by_width_boxes_turned_by_the_heading(recording):
    outlines = strips_at(recording, "world/agents", 0)
    # 7: 4 x 2 m, heading 0, at (0, 0); 42: 4.5 x 1.8 m, heading 0, at (10, 0);
    # 105: 4 x 2 m turned a quarter turn at (20, 5), so 2 m wide in x and 4 m long in y.
    boxes = [([-2.0, -1.0], [2.0, 1.0]), ([7.75, -0.9], [12.25, 0.9]), ([19.0, 3.0], [21.0, 7.0])]
    assert len(outlines) == 3
    for outline, (low, high) in zip(outlines, boxes, strict=True):
        assert len(outline) == 5  # a closed rectangle
        np.testing.assert_allclose(outline[0], outline[-1])
        np.testing.assert_allclose(outline.min(axis=0), low, atol=1e-5)
        np.testing.assert_allclose(outline.max(axis=0), high, atol=1e-5)


def test_each_history_strip_holds_every_observed_frame_of_its_agent(recording):
    # Observed (finite) frames per agent, from TICK0_HISTORY and TICK1_HISTORY.
    assert [len(s) for s in strips_at(recording, "world/history", 0)] == [4, 3, 2]
    assert [len(s) for s in strips_at(recording, "world/history", 1)] == [3, 1, 4, 2]
    assert [s.tolist() for s in strips_at(recording, "world/history", 0)] == [
        [[-3.0, 0.0], [-2.0, 0.0], [-1.0, 0.0], [0.0, 0.0]],
        [[7.0, 0.0], [8.5, 0.0], [10.0, 0.0]],
        [[20.0, 4.0], [20.0, 5.0]],
    ]


def test_one_mean_path_per_predicted_agent_with_the_predicted_points(recording):
    strips = strips_at(recording, "world/predictions", 0)
    assert len(strips) == 2  # 7 and 42 are predicted; 105, also on the tick, is not
    # Frame k of 1..40: track 7 at (k, 0), track 42 at (10, -k / 2).
    assert strips[0].tolist() == [[float(k), 0.0] for k in range(1, 41)]
    assert strips[1].tolist() == [[10.0, -k / 2] for k in range(1, 41)]


def test_ground_truth_strips_are_the_known_actual_futures(recording):
    strips = strips_at(recording, "world/ground_truth", 0)
    assert [s.tolist() for s in strips] == [
        [[1.0, 0.5], [2.0, 1.0], [3.0, 1.5]],
        [[10.0, -0.5], [10.0, -1.0]],  # the unknown (NaN) third frame is left out
    ]


def test_uncertainty_ellipses_at_1_2_3_and_4_s_centred_on_the_mean_path(recording):
    ellipses = strips_at(recording, "world/predictions/uncertainty", 0)
    assert len(ellipses) == 4 * 2  # four horizons x two predicted agents
    # 1, 2, 3, 4 s are frames 10, 20, 30, 40: centres (10, 0) .. (40, 0) for track 7 and
    # (10, -5) .. (10, -20) for track 42; 1-sigma half axes (k / 10, k / 20) = (1, 0.5) .. (4, 2).
    expected = sorted(
        [((10.0 * h, 0.0), (1.0 * h, 0.5 * h)) for h in (1, 2, 3, 4)]
        + [((10.0, -5.0 * h), (1.0 * h, 0.5 * h)) for h in (1, 2, 3, 4)]
    )
    found = sorted(
        (
            tuple(np.round((e.min(axis=0) + e.max(axis=0)) / 2, 4).tolist()),
            tuple(np.round((e.max(axis=0) - e.min(axis=0)) / 2, 4).tolist()),
        )
        for e in ellipses
    )
    assert found == expected
    for ellipse in ellipses:
        np.testing.assert_allclose(ellipse[0], ellipse[-1], atol=1e-5)  # closed


def test_a_tick_without_predictions_clears_the_previous_ones(recording):
    assert strips_at(recording, "world/predictions", 1) == []
    assert strips_at(recording, "world/predictions/uncertainty", 1) == []


def test_metric_series_hold_the_logged_values_per_tick(recording):
    for entity, values in (
        ("metrics/online_ade/merge", [1.25, 1.75]),
        ("metrics/online_cv_ade/merge", [2.0, 2.5]),
    ):
        assert [at_tick(recording, entity, t)["Scalars:scalars"] for t in (0, 1)] == [
            [v] for v in values
        ]


def test_the_saved_blueprint_puts_the_world_map_beside_the_metric_series_with_cv_baselines(
    recorded,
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
        if entity.startswith("view/") and not entity.endswith("/ViewContents")
    }
    (root_id,) = one("viewport", "ViewportBlueprint:root_container")
    root = f"container/{uuid.UUID(bytes=bytes(root_id))}"
    assert one(root, "ContainerBlueprint:container_kind") == [2]  # ContainerKind.Horizontal
    assert one(root, "ContainerBlueprint:col_shares") == [3.0, 2.0]  # the map gets 3/5
    map_view, column = one(root, "ContainerBlueprint:contents")
    assert views[map_view] == ("map", "2D", "world", ["$origin/**"])
    assert one(column, "ContainerBlueprint:container_kind") == [3]  # ContainerKind.Vertical
    assert [views[v] for v in one(column, "ContainerBlueprint:contents")] == [
        (
            "online_ade (and CV)",
            "TimeSeries",
            "metrics",
            ["metrics/online_ade/**", "metrics/online_cv_ade/**"],
        ),
        (
            "holdout_ade (and CV)",
            "TimeSeries",
            "metrics",
            ["metrics/holdout_ade/**", "metrics/holdout_cv_ade/**"],
        ),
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
    (row,) = rows_by_entity(sink.path)["world/history"]
    logged = np.array(row["LineStrips2D:strips"][0], dtype=np.float64).reshape(-1, 2)
    on_screen = logged * [1.0, -1.0]  # Rerun's 2-D view draws y down: what a person sees, y up
    assert _signed_area(path) > 0
    assert _signed_area(on_screen) == pytest.approx(_signed_area(path), rel=1e-5)
