"""The online loop and its commands as a user runs them, on the test-only fake source."""

import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import simloop.loop as loop_module
from dgsm.online import OnlineLearner
from scenarios import spec as spec_module
from simloop import viz
from simloop.cli import main
from simloop.errors import SimloopError
from simloop.loop import LoopConfig
from simloop.metrics import OnlineMetrics, reproducible
from tests.scenarios import fake_source
from tests.simloop.test_report import png_links, section, table_rows
from tests.simloop.test_viz import chunks_by_entity
from tests.typed_keys import key_mismatches

FAST = [
    "--seconds-per-scenario",
    "15",
    "--eval-every",
    "40",
    "--train-every",
    "4",
    "--min-cases",
    "20",
    "--reallocate-every",
    "20",
    "--divergence-delay",
    "20",
    "--warmup-windows",
    "2",
    "--quiet",
]


@pytest.fixture(autouse=True)
def fake(monkeypatch, tmp_path):
    monkeypatch.setitem(spec_module.SOURCES, "fake", "tests.scenarios.fake_source")
    monkeypatch.setenv("SIMLOOP_CACHE", str(tmp_path / "cache"))


def run(out: Path, stream="fake:lanes,fake:lanes?speed=25&rate=0.1", *extra) -> int:
    return main(["run", "--stream", stream, "--out", str(out), *FAST, *extra])


def test_run_writes_metrics_report_and_a_valid_recording(tmp_path, capsys):
    out = tmp_path / "run"
    assert run(out) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    # what loop_metrics wrote and what its type names are the same keys, entries included
    assert key_mismatches(metrics, OnlineMetrics) == []
    assert all(metrics[key] for key in ("online", "segments", "forgetting_curve", "online_curve"))
    online = metrics["online"]["fake:lanes"]
    assert online["predictions"] > 50 and online["train_steps"] > 10
    assert online["ade"] > 0 and online["fde"] >= online["ade"] * 0.5
    assert metrics["faults"] == {"simulator_restarts": 0, "sink_failures": 0}
    assert len(metrics["segments"]) == 2 and metrics["realtime_factor"] > 0
    assert (out / "report.md").exists() and (out / "checkpoint.pt").exists()
    rerun = Path(sys.executable).parent / "rerun"
    verify = subprocess.run(
        [str(rerun), "rrd", "verify", str(out / "recording.rrd")], capture_output=True, text=True
    )
    assert verify.returncode == 0, verify.stderr
    printed = capsys.readouterr().out
    assert "open the recording with" in printed and "recording.rrd" in printed


def online_scores(out: Path, *extra: str) -> dict:
    """``run`` of fake:lanes into ``out`` with ``extra`` options: its online figures."""
    assert run(out, "fake:lanes", *extra) == 0
    return json.loads((out / "metrics.json").read_text())["online"]["fake:lanes"]


def test_the_learner_trains_on_every_simulated_agent_but_scores_the_perceived_ones(tmp_path):
    """``--train-agents all`` (the default) adds the traffic beyond the ego's 15 m to what is
    learnt from; what is predicted, scored and held out stays the perceived scene (30 s: the
    traffic's windows are complete from the second training block on)."""
    radius = ("--perception-radius", "15", "--seconds-per-scenario", "30")
    perceived = online_scores(tmp_path / "perceived", *radius, "--train-agents", "perceived")
    every = online_scores(tmp_path / "all", *radius)
    assert every["windows"] > 2 * perceived["windows"] > 0
    for key in ("predictions", "scored_agents", "holdout_windows", "cv_ade", "cv_fde"):
        assert every[key] == perceived[key], key
    assert every["ade"] != perceived["ade"]


def test_each_training_tick_takes_updates_per_tick_optimiser_steps(tmp_path):
    one = online_scores(tmp_path / "one")["train_steps"]
    assert online_scores(tmp_path / "three", "--updates-per-tick", "3")["train_steps"] == 3 * one
    assert one > 0


AGENT_KINDS = ("history", "prediction", "prediction/uncertainty", "ground_truth")


def _drawn(chunks) -> bool:
    """Whether any temporal row of the chunks draws at least one line strip."""
    return any(
        strips
        for chunk in chunks
        if not chunk.is_static
        for strips in chunk.to_record_batch()["LineStrips2D:strips"].to_pylist()
    )


def test_recording_holds_the_entity_contract(tmp_path):
    out = tmp_path / "run"
    assert run(out, "fake:lanes") == 0
    chunks = chunks_by_entity(str(out / "recording.rrd"))
    paths = set(chunks)
    for entity in ("", "legend", "world/map"):  # "": the annotation context at /
        assert entity in paths
    # one subtree per track id, with every path entity, and its constant-velocity path
    ids = {p.split("/")[2] for p in paths if p.startswith("world/agents/")}
    assert len(ids) > 3 and all(i.isdigit() for i in ids)
    for i in ids:
        for entity in (f"world/agents/{i}", f"world/cv/{i}"):
            assert entity in paths
        for kind in AGENT_KINDS:
            assert f"world/agents/{i}/{kind}" in paths
    # the one-entity layout is gone
    for old in ("world/agents", "world/history", "world/predictions", "world/ground_truth"):
        assert old not in paths
    # and the entities hold data, not only empty placeholders
    for kind in AGENT_KINDS:
        assert any(_drawn(chunks[f"world/agents/{i}/{kind}"]) for i in ids), kind
    assert any(_drawn(chunks[f"world/cv/{i}"]) for i in ids)
    for group in ("online_ade", "online_cv_ade", "holdout_ade", "holdout_cv_ade"):
        assert f"metrics/{group}/fake:lanes" in paths


@pytest.mark.determinism
def test_same_seed_same_learning(tmp_path):
    assert run(tmp_path / "a", "fake:lanes") == 0
    assert run(tmp_path / "b", "fake:lanes") == 0
    a, b = (json.loads((tmp_path / n / "metrics.json").read_text()) for n in "ab")
    assert a["online"] == b["online"] and a["forgetting_curve"] == b["forgetting_curve"]


@pytest.mark.parametrize("strategy", ["gsm", "dgsm"])
def test_the_second_scenario_trains_under_memory_of_the_first(tmp_path, monkeypatch, strategy):
    projections_at_start = []
    original_begin = OnlineLearner.begin_scenario

    def count_projections(self, name):
        projections_at_start.append((name, self.counters.projections))
        return original_begin(self, name)

    monkeypatch.setattr(OnlineLearner, "begin_scenario", count_projections)
    out = tmp_path / strategy
    argv = ["--strategy", strategy, "--rerun", "off"]
    assert run(out, "fake:lanes,fake:weave", *argv) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    first, second = metrics["segments"]
    assert (first["scenario"], second["scenario"]) == ("fake:lanes", "fake:weave")
    assert first["memory"] == {}
    # M_cl (3,500) is far above what segment 1 stored, so its memory is every training window
    lanes_windows = metrics["online"]["fake:lanes"]["windows"]
    assert lanes_windows > 0 and second["memory"] == {"fake:lanes": lanes_windows}
    if strategy == "dgsm":
        assert second["weighted_ckld"]["fake:lanes"] > 0 and not second["divergence_fallback"]
    else:
        assert second["weighted_ckld"] == {}
    # nothing was projected before segment 2 began; the run's projections are all segment 2's
    assert projections_at_start == [("fake:lanes", 0), ("fake:weave", 0)]
    assert metrics["projections"] > 0
    # held out at every 40th tick and each segment's last (149, 299); a scenario's held-out
    # block is its ticks 75-149, whose first window (60 ticks) ends 134 ticks in: lanes is
    # measured from 149 on, weave (ticks 150-299) only at 299 (150 + 134 = 284 > 280)
    curve = metrics["forgetting_curve"]
    assert [p["tick"] for p in curve if "fake:lanes" in p["ade"]] == [149, 160, 200, 240, 280, 299]
    assert [p["tick"] for p in curve if "fake:weave" in p["ade"]] == [299]


@pytest.mark.determinism
def test_a_dgsm_run_gives_the_same_results_with_its_fits_beside_the_loop_or_in_it(
    tmp_path, monkeypatch
):
    argv = ["--strategy", "dgsm", "--rerun", "off", "--mdn-epochs", "4"]
    assert run(tmp_path / "worker", "fake:lanes,fake:weave", *argv) == 0
    monkeypatch.setattr(loop_module, "divergence_planner", lambda train: None)
    assert run(tmp_path / "inline", "fake:lanes,fake:weave", *argv) == 0
    beside, inline = (
        json.loads((tmp_path / name / "metrics.json").read_text()) for name in ("worker", "inline")
    )
    assert beside["divergence_timing"]["in_worker"] and not inline["divergence_timing"]["in_worker"]
    assert beside["divergence_timing"]["worker_faults"] == 0
    # measured on segment 2's traffic until some tick, in effect --divergence-delay (20) later
    asked = beside["segments"][1]["allocation_tick"]
    assert asked is not None and beside["segments"][1]["start_tick"] < asked
    assert beside["segments"][1]["weighted_ckld"]["fake:lanes"] > 0
    assert reproducible(beside) == reproducible(inline)


def _window_end_frames(windows: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The source frame of each window's last frame, found from its first agent's positions:
    the frames where it was at its last position and, a window earlier, at its first (with
    every agent trained on, another vehicle passes the same spot at another frame)."""

    def frames_at(positions: np.ndarray) -> list[set]:
        near = np.abs(positions[:, None, :] - rows[None, :, 1:]).max(axis=2) < 1e-3
        return [set(rows[hit, 0].tolist()) for hit in near]

    window = windows.shape[2]
    starts = frames_at(windows[:, 0, 0].astype(float))
    frames = [
        sorted(f for f in ends if f - window + 1 in first)
        for ends, first in zip(frames_at(windows[:, 0, -1].astype(float)), starts, strict=True)
    ]
    assert all(len(f) == 1 for f in frames), "a window position matches no or several frames"
    return np.array([f[0] for f in frames], dtype=np.int64)


@pytest.mark.parametrize(("seconds", "block"), [(15, 75), (30, 100)])
def test_training_windows_never_hold_a_held_out_frame(tmp_path, monkeypatch, seconds, block):
    emitted = []
    original_next = fake_source._Run.__next__

    def record(self):
        chunk = original_next(self)
        emitted.append(np.stack([chunk.frame, chunk.x, chunk.y], axis=1))
        return chunk

    buffers = {}
    original_end = OnlineLearner.end_scenario

    def snapshot(self):
        if self.current is not None:
            buffers[self.current] = (
                self.recent.arrays()[0].copy(),
                self.holdout[self.current].arrays()[0].copy(),
            )
        return original_end(self)

    monkeypatch.setattr(fake_source._Run, "__next__", record)
    monkeypatch.setattr(OnlineLearner, "end_scenario", snapshot)
    out = tmp_path / "r"
    assert run(out, "fake:lanes", "--seconds-per-scenario", str(seconds), "--rerun", "off") == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["segments"][0]["block_ticks"] == block
    rows = np.concatenate(emitted)
    training, held = buffers["fake:lanes"]
    window = LoopConfig().window
    train_end = _window_end_frames(training, rows)
    held_end = _window_end_frames(held, rows)
    assert len(held_end) >= LoopConfig().min_holdout_windows and len(train_end) >= 5
    # every held-out window lies inside the held-out block, the second one of the scenario
    assert (held_end - window + 1 >= block).all() and (held_end < 2 * block).all()
    # no training window touches a frame of the held-out block
    train_start = train_end - window + 1
    assert ((train_end < block) | (train_start >= 2 * block)).all()
    assert metrics["online"]["fake:lanes"]["holdout_windows"] == len(held_end)
    assert metrics["online"]["fake:lanes"]["windows"] == len(train_end)


def _cv_guess(observed: np.ndarray, frames: int) -> np.ndarray:
    """Independent constant velocity: the last observed displacement of paths [..., To, 2]
    extrapolated over ``frames`` steps, [..., frames, 2]."""
    velocity = observed[..., -1, :] - observed[..., -2, :]
    steps = np.arange(1, frames + 1)[:, None]
    return observed[..., -1, None, :] + steps * velocity[..., None, :]


def _cv_errors(observed: np.ndarray, future: np.ndarray) -> np.ndarray:
    """Per-step distances [..., Tf] of the independent constant velocity of paths [..., To, 2]
    from the true future [..., Tf, 2]."""
    return np.linalg.norm(_cv_guess(observed, future.shape[-2]) - future, axis=-1)


def test_cv_is_scored_on_the_same_agents_and_windows_as_the_model(tmp_path, monkeypatch):
    made, scored = {}, []

    class RecordingSink(viz.RerunSink):
        def log_tick(self, tick, sim_time, agents, history=None, predictions=None):
            if predictions is not None:
                # history: every agent's, in the order of agents; the predicted ones' picked
                where = {int(t): i for i, t in enumerate(agents.track_ids)}
                observed = history[[where[int(t)] for t in predictions.track_ids]]
                # the CV paths the sink draws are the CV of the same observed windows
                np.testing.assert_allclose(
                    predictions.cv, _cv_guess(observed, predictions.cv.shape[1]), atol=1e-3
                )
                made[tick] = (predictions.track_ids.copy(), observed, predictions.mean)
            return super().log_tick(tick, sim_time, agents, history, predictions)

        def log_ground_truth(self, tick_made, sim_time_made, track_ids, paths):
            scored.append((tick_made, np.asarray(track_ids).copy(), np.asarray(paths).copy()))
            return super().log_ground_truth(tick_made, sim_time_made, track_ids, paths)

    holdout = {}
    original_end = OnlineLearner.end_scenario

    def snapshot(self):
        holdout.update({name: b.arrays() for name, b in self.holdout.items()})
        return original_end(self)

    monkeypatch.setattr(loop_module, "RerunSink", RecordingSink)
    monkeypatch.setattr(OnlineLearner, "end_scenario", snapshot)
    out = tmp_path / "cv"
    assert run(out, "fake:weave,fake:lanes", "--rerun", "off") == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for segment in metrics["segments"]:
        sums = np.zeros(4)
        agents = 0
        for tick, ids, future in scored:
            if not segment["start_tick"] <= tick < segment["end_tick"]:
                continue
            all_ids, history, mean = made[tick]
            rows = [int(np.flatnonzero(all_ids == i)[0]) for i in ids]
            model = np.linalg.norm(mean[rows] - future, axis=-1)
            cv = _cv_errors(history[rows], future)
            sums += [model.mean(1).sum(), model[:, -1].sum(), cv.mean(1).sum(), cv[:, -1].sum()]
            agents += len(ids)
        online = metrics["online"][segment["scenario"]]
        assert agents == online["scored_agents"] > 0
        expected = dict(zip(("ade", "fde", "cv_ade", "cv_fde"), sums / agents, strict=True))
        assert {k: online[k] for k in expected} == pytest.approx(expected, abs=2e-4)
    assert metrics["online"]["fake:weave"]["cv_ade"] > 0.1
    assert metrics["online"]["fake:lanes"]["cv_ade"] == pytest.approx(0.0, abs=1e-3)
    last = metrics["forgetting_curve"][-1]
    assert set(last["cv_ade"]) == set(last["ade"]) == {"fake:weave", "fake:lanes"}
    for name, (positions, mask) in holdout.items():
        obs_frames = LoopConfig().obs_frames
        errors = _cv_errors(positions[:, :, :obs_frames], positions[:, :, obs_frames:])
        assert last["cv_ade"][name] == pytest.approx(errors.mean(-1)[mask].mean(), abs=2e-4)
    assert all(set(p["cv_ade"]) == set(p["ade"]) for p in metrics["forgetting_curve"])
    assert all(p["cv_ade"] >= 0 for p in metrics["online_curve"])


def test_every_logged_agent_and_prediction_carries_its_own_track_id(tmp_path, monkeypatch):
    """The fake lanes put track k on y = 3.5 (k mod 3) and flag the oldest live track as the
    ego, so a label, history or prediction handed to the sink under another agent's id shows
    up as a point off its lane."""
    ticks = []

    class RecordingSink(viz.RerunSink):
        def log_tick(self, tick, sim_time, agents, history=None, predictions=None):
            ticks.append((agents, None if history is None else history.copy(), predictions))
            return super().log_tick(tick, sim_time, agents, history, predictions)

    monkeypatch.setattr(loop_module, "RerunSink", RecordingSink)
    assert run(tmp_path / "r", "fake:lanes", "--rerun", "off") == 0
    predicted = 0
    for agents, history, predictions in ticks:
        lane = 3.5 * (agents.track_ids % 3)
        np.testing.assert_allclose(agents.positions[:, 1], lane, atol=1e-6)
        assert agents.is_ego.sum() == 1
        assert agents.track_ids[agents.is_ego][0] == agents.track_ids.min()
        # every agent's observed path, in the order of agents: it ends where the agent is and
        # every frame it was seen lies on its lane
        assert history.shape[0] == len(agents.track_ids)
        np.testing.assert_allclose(history[:, -1], agents.positions, atol=1e-4)
        seen = np.isfinite(history[:, :, 1])
        np.testing.assert_allclose(
            history[:, :, 1][seen], np.broadcast_to(lane[:, None], seen.shape)[seen]
        )
        if predictions is None:
            continue
        predicted += len(predictions.track_ids)
        assert set(predictions.track_ids) <= set(agents.track_ids)
        where = {int(t): i for i, t in enumerate(agents.track_ids)}
        rows = [where[int(t)] for t in predictions.track_ids]
        assert np.isfinite(history[rows]).all()  # a predicted agent was seen throughout
        lanes = 3.5 * (predictions.track_ids % 3)
        np.testing.assert_allclose(predictions.mean[:, 0, 1], lanes, atol=0.5)
        expected = np.broadcast_to(lanes[:, None], predictions.cv.shape[:2])
        np.testing.assert_allclose(predictions.cv[:, :, 1], expected, atol=1e-4)
    assert predicted > 100


def test_a_crashing_simulator_is_restarted_and_counted(tmp_path):
    out = tmp_path / "crash"
    assert run(out, "fake:lanes?fail_after=1") == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["faults"]["simulator_restarts"] >= 1
    assert metrics["online"]["fake:lanes"]["sim_seconds"] == pytest.approx(15.0)


@pytest.mark.parametrize(
    ("owner", "name", "after"),
    [
        # the per-agent ticks go out in batches (15 sends in this run): the 8th fails
        (viz.rr, "send_record_batch", 8),
        # the map, scalars and events are logged at once (90 calls in this run): the 45th fails
        (viz.rr.RecordingStream, "log", 45),
    ],
    ids=["batch", "log"],
)
def test_a_failing_sink_warns_once_and_the_run_goes_on(
    tmp_path, monkeypatch, capsys, owner, name, after
):
    failing, calls = _raise_after(getattr(owner, name), after)
    monkeypatch.setattr(owner, name, failing)
    out = tmp_path / "sink"
    assert run(out, "fake:lanes") == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["faults"]["sink_failures"] == 1
    assert metrics["online"]["fake:lanes"]["predictions"] > 50
    assert capsys.readouterr().err.count("warning") == 1
    assert calls["n"] == after  # the sink went quiet after the fault


def _raise_after(call, after: int):
    """``call`` that raises a full disk on its ``after``-th call, and its call count."""
    state = {"n": 0}

    def call_or_fail(*args, **kwargs):
        state["n"] += 1
        if state["n"] == after:
            raise OSError(28, "No space left on device")
        return call(*args, **kwargs)

    return call_or_fail, state


def test_ctrl_c_stops_cleanly_with_everything_written(tmp_path, monkeypatch):
    original = OnlineLearner.train_step
    state = {"n": 0}

    def interrupt(self):
        state["n"] += 1
        if state["n"] == 20:
            raise KeyboardInterrupt
        return original(self)

    monkeypatch.setattr(OnlineLearner, "train_step", interrupt)
    out = tmp_path / "stop"
    assert run(out) == 130
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True
    assert (out / "report.md").exists() and (out / "recording.rrd").stat().st_size > 0


def test_a_source_recording_at_another_rate_is_refused_in_one_line(tmp_path, monkeypatch, capsys):
    from_rows = fake_source.Tracks.from_rows
    monkeypatch.setattr(
        fake_source.Tracks, "from_rows", lambda rows, **meta: from_rows(rows, **meta, dt=0.2)
    )
    out = tmp_path / "slow"
    assert run(out, "fake:lanes") == 2
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [
        "simloop: error: fake:lanes: frames 0.2 s apart; the online loop ticks every 0.1 s"
    ]


def test_bad_options_are_one_line_errors(tmp_path, capsys):
    assert (
        main(
            [
                "run",
                "--stream",
                "fake:lanes",
                "--out",
                str(tmp_path / "x"),
                "--seconds-per-scenario",
                "-1",
            ]
        )
        == 2
    )
    assert "--seconds-per-scenario -1.0: must be positive" in capsys.readouterr().err
    assert (
        main(["run", "--stream", "fake:lanes", "--out", str(tmp_path / "x"), "--strategy", "gem"])
        == 2
    )
    assert "unknown strategy 'gem'" in capsys.readouterr().err


def test_15_s_stress_measures_forgetting_and_bwt_of_every_earlier_scenario(tmp_path):
    out = tmp_path / "stress"
    assert (
        main(
            [
                "stress",
                "--stream",
                "fake:lanes,fake:weave",
                "--perturbations",
                "abrupt,recurring",
                "--strategies",
                "vanilla,gsm",
                "--out",
                str(out),
                *FAST,
            ]
        )
        == 0
    )
    assert FAST[FAST.index("--seconds-per-scenario") + 1] == "15"
    figures = json.loads((out / "stress.json").read_text())["runs"]
    assert set(figures) == {"abrupt", "recurring"}
    earlier = {"abrupt": ["fake:lanes"], "recurring": ["fake:weave"]}
    lanes, weave = "fake:lanes", "fake:weave"
    segments = {"abrupt": [lanes, weave], "recurring": [lanes, weave, lanes]}
    for perturbation, by_strategy in figures.items():
        assert set(by_strategy) == {"vanilla", "gsm"}
        for strategy, figure in by_strategy.items():
            assert figure["earlier_scenarios"] == earlier[perturbation]
            for name in figure["earlier_scenarios"]:
                assert isinstance(figure["forgetting"][name], float), (perturbation, strategy)
                assert isinstance(figure["bwt_per_scenario"][name], float)
            assert isinstance(figure["bwt"], float) and isinstance(figure["mean_forgetting"], float)
            assert figure["mean_online_cv_ade"] > 0 and figure["mean_final_holdout_cv_ade"] > 0
            run_metrics = json.loads((out / perturbation / strategy / "metrics.json").read_text())
            ran = run_metrics["segments"]
            assert [s["scenario"] for s in ran] == segments[perturbation]
            if perturbation == "recurring":  # d1 again, in the same variant
                assert ran[2]["seed"] == ran[0]["seed"]
            for name in figure["earlier_scenarios"]:
                measured = [p for p in run_metrics["forgetting_curve"] if name in p["ade"]]
                assert len(measured) >= 2 and all(name in p["cv_ade"] for p in measured)
    report = out / "report.md"
    rows = table_rows(section(report.read_text(), "Figures per perturbation and strategy"))
    assert len(rows) == 4
    for row in rows:
        forgetting, bwt, per_scenario = row[2], row[3], row[8]
        assert forgetting[0] in "+-" and bwt[0] in "+-", row
        assert "n/a" not in per_scenario and per_scenario.startswith("fake:")
    assert {p.name for p in png_links(report)} == {
        "holdout_ade_1_abrupt.png",
        "holdout_ade_2_recurring.png",
        "stress_forgetting.png",
    }
    assert all(p.exists() for p in png_links(report))


@pytest.mark.parametrize("command", ["run", "stress"])
def test_a_scenario_too_short_to_hold_out_is_refused_up_front(tmp_path, capsys, command):
    out = tmp_path / "short"
    argv = [command, "--stream", "fake:lanes,fake:weave", "--out", str(out)]
    assert main([*argv, "--seconds-per-scenario", "12.7", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith(
        "simloop: error: --seconds-per-scenario 12.7: at least 12.8 s are needed to hold out 5 "
        "windows of 6.0 s"
    )
    assert not out.exists()


def test_blocks_scale_with_the_scenario_and_keep_the_default_for_long_ones():
    cfg = LoopConfig()
    assert [cfg.block_length(t) for t in (128, 150, 200, 400, 600)] == [64, 75, 100, 100, 100]
    LoopConfig(seconds_per_scenario=12.8)
    with pytest.raises(SimloopError, match=r"block_ticks 60: must be at least 64"):
        LoopConfig(block_ticks=60)


def test_each_scenario_logs_its_map_on_its_first_tick(tmp_path):
    out = tmp_path / "maps"
    assert run(out, "fake:lanes,fake:weave") == 0
    chunks = chunks_by_entity(out / "recording.rrd")["world/map"]
    assert not any(chunk.is_static for chunk in chunks)
    rows = sorted(
        (tick, scenario)
        for chunk in chunks
        for tick, scenario in zip(
            chunk.to_record_batch()["tick"].to_pylist(),
            chunk.to_record_batch()["scenario"].to_pylist(),
            strict=True,
        )
    )
    assert rows == [(0, ["fake:lanes"]), (150, ["fake:weave"])]  # 15 s per scenario


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_serve_prints_the_live_viewer_url_and_keeps_the_recording(tmp_path, capsys):
    grpc, web = _free_port(), _free_port()
    out = tmp_path / "served"
    ports = ["--rerun-port", str(grpc), "--rerun-web-port", str(web)]
    assert run(out, "fake:lanes", "--rerun", "serve", *ports) == 0
    url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
    assert f"watch the run live at {url}" in capsys.readouterr().out.splitlines()
    assert "world/map" in chunks_by_entity(out / "recording.rrd")


def test_a_taken_serve_port_is_refused_in_one_line_before_the_run(tmp_path, capsys):
    out = tmp_path / "taken"
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        ports = ["--rerun-port", str(port), "--rerun-web-port", str(_free_port())]
        assert run(out, "fake:lanes", "--rerun", "serve", *ports) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"simloop: error: --rerun-port {port}: 127.0.0.1:{port} is in use (another viewer or "
        "run?); choose another port"
    ]
    assert not out.exists()
