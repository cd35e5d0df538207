"""The online loop and its commands as a user runs them, on the test-only fake source."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dgsm.online import OnlineLearner
from scenarios import spec as spec_module
from simloop import viz
from simloop.cli import main
from tests.simloop.test_viz import chunks_by_entity

RUN_KEYS = {
    "online",
    "forgetting_curve",
    "realtime_factor",
    "seconds",
    "rerun_seconds",
    "faults",
    "config",
}
FAST = [
    "--seconds-per-scenario",
    "12",
    "--eval-every",
    "40",
    "--train-every",
    "4",
    "--min-cases",
    "20",
    "--reallocate-every",
    "20",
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
    assert RUN_KEYS <= set(metrics)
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


def test_recording_holds_the_entity_contract(tmp_path):
    out = tmp_path / "run"
    assert run(out, "fake:lanes") == 0
    paths = set(chunks_by_entity(str(out / "recording.rrd")))
    for entity in (
        "world/map",
        "world/agents",
        "world/history",
        "world/predictions",
        "world/ground_truth",
    ):
        assert entity in paths
    assert any(p.startswith("metrics/online_ade/") for p in paths)


def test_same_seed_same_learning(tmp_path):
    assert run(tmp_path / "a", "fake:lanes") == 0
    assert run(tmp_path / "b", "fake:lanes") == 0
    a, b = (json.loads((tmp_path / n / "metrics.json").read_text()) for n in "ab")
    assert a["online"] == b["online"] and a["forgetting_curve"] == b["forgetting_curve"]


def test_held_out_windows_never_overlap_training_windows(tmp_path, monkeypatch):
    seen = []
    original = OnlineLearner.add_window

    def record(self, positions, mask, holdout):
        seen.append((self.train_steps, holdout))
        return original(self, positions, mask, holdout)

    import simloop.loop as loop_module

    ticks = []
    original_resolve = loop_module.OnlineLoop._resolve

    def resolve(self, name, pending, history, score):
        before = len(seen)
        original_resolve(self, name, pending, history, score)
        ticks.extend([(self.tick, kind) for _, kind in seen[before:]])

    monkeypatch.setattr(OnlineLearner, "add_window", record)
    monkeypatch.setattr(loop_module.OnlineLoop, "_resolve", resolve)
    assert run(tmp_path / "r", "fake:lanes", "--seconds-per-scenario", "60") == 0
    held = [(t - 59, t) for t, kind in ticks if kind]
    train = [(t - 59, t) for t, kind in ticks if not kind]
    assert held and train
    for start, end in train:
        assert all(end < s or start > e for s, e in held)


def test_a_crashing_simulator_is_restarted_and_counted(tmp_path):
    out = tmp_path / "crash"
    assert run(out, "fake:lanes?fail_after=1") == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["faults"]["simulator_restarts"] >= 1
    assert metrics["online"]["fake:lanes"]["sim_seconds"] == pytest.approx(12.0)


def test_a_failing_sink_warns_once_and_the_run_goes_on(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(viz.rr.RecordingStream, "log", _raise_after(viz.rr.RecordingStream.log))
    out = tmp_path / "sink"
    assert run(out, "fake:lanes") == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["faults"]["sink_failures"] == 1
    assert metrics["online"]["fake:lanes"]["predictions"] > 50
    assert capsys.readouterr().err.count("warning") == 1


def _raise_after(log, after: int = 200):
    state = {"n": 0}

    def log_or_fail(self, *args, **kwargs):
        state["n"] += 1
        if state["n"] == after:
            raise OSError(28, "No space left on device")
        return log(self, *args, **kwargs)

    return log_or_fail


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


def test_stress_compares_strategies_under_perturbations(tmp_path):
    out = tmp_path / "stress"
    assert (
        main(
            [
                "stress",
                "--stream",
                "fake:lanes,fake:lanes?speed=25",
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
    figures = json.loads((out / "stress.json").read_text())
    assert (out / "report.md").exists()
    text = json.dumps(figures)
    for name in ("abrupt", "recurring", "vanilla", "gsm"):
        assert name in text
    assert (out / "recurring" / "gsm" / "metrics.json").exists()
