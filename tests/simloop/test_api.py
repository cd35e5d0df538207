"""The Python API gives what the command gives, from a script or a notebook."""

import json

import pytest

import simloop
from dgsm.divergence import DivergenceConfig
from scenarios import spec as spec_module
from scenarios.samples import SampleSet
from simloop.cli import main
from simloop.errors import SimloopError
from simloop.metrics import OnlineMetrics
from tests.command import run_script

STREAM = "fake:lanes,fake:weave"
SETTINGS = {"epochs": 1, "batch_size": 16, "memory_cl": 20}
DIVERGENCE = DivergenceConfig(min_cases=0, epochs=2)


@pytest.fixture(autouse=True)
def fake(monkeypatch, tmp_path):
    monkeypatch.setitem(spec_module.SOURCES, "fake", "tests.scenarios.fake_source")
    monkeypatch.setenv("SIMLOOP_CACHE", str(tmp_path / "cache"))


def test_generate_is_the_command_s_sample_set(tmp_path):
    samples = simloop.generate(STREAM, samples=60, seed=3)
    out = tmp_path / "w.npz"
    assert main(["generate", STREAM, "--samples", "60", "--seed", "3", "--out", str(out)]) == 0
    assert samples.to_bytes() == SampleSet.load(out).to_bytes()


def test_train_gives_the_command_s_metrics(tmp_path):
    results = simloop.train(
        simloop.stream(STREAM), strategy="dgsm", samples=60, divergence=DIVERGENCE, **SETTINGS
    )
    argv = ["train", "--stream", STREAM, "--strategy", "dgsm", "--samples", "60", "--quiet"]
    argv += ["--epochs", "1", "--batch-size", "16", "--memory-cl", "20", "--min-cases", "0"]
    assert main([*argv, "--mdn-epochs", "2", "--out", str(tmp_path / "run")]) == 0
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert results["scenarios"] == ["fake:lanes", "fake:weave"] and results.out is None
    assert results["ade"] == metrics["ade"] and results["cv_ade"] == metrics["cv_ade"]
    assert json.loads(results.to_json())["ade"] == metrics["ade"]


def test_run_returns_the_online_metrics_and_writes_into_out(tmp_path):
    out = tmp_path / "online"
    results = simloop.run("fake:lanes", seconds_per_scenario=13, rerun="save", out=out)
    assert set(results) == OnlineMetrics.__required_keys__ and results.out == out
    assert results["online"]["fake:lanes"]["predictions"] > 0
    assert (out / "recording.rrd").exists() and (out / "metrics.json").exists()
    with pytest.raises(SimloopError, match="holds an earlier run"):
        simloop.run("fake:lanes", seconds_per_scenario=13, out=out)


def test_an_unknown_setting_is_one_line_naming_the_configs():
    with pytest.raises(SimloopError, match="unknown setting 'epoch': not a field of TrainConfig"):
        simloop.train(STREAM, samples=60, epoch=1)


def test_a_script_without_a_main_guard_generates_sumo_scenarios(tmp_path):
    script = tmp_path / "notebook_like.py"
    script.write_text(
        "import simloop\n"
        "samples = simloop.generate('sumo:merge', samples=20, seed=1)\n"
        "print(len(samples), simloop.__version__)\n"
    )
    done = run_script(script, tmp_path / "cache")
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["20", simloop.__version__]


def test_run_takes_a_predictor_class_an_object_and_a_strategy_class():
    from tests.dgsm.user_predictor import DriftPredictor
    from tests.dgsm.user_strategy import CountingStrategy

    settings = {"seconds_per_scenario": 20, "warmup_windows": 2}
    CountingStrategy.batches.clear()
    by_class = simloop.run(
        "fake:lanes", predictor=DriftPredictor, strategy=CountingStrategy, **settings
    )
    assert by_class["config"]["train"]["predictor"] == "tests.dgsm.user_predictor:DriftPredictor"
    assert by_class["config"]["train"]["strategy"] == "tests.dgsm.user_strategy:CountingStrategy"
    steps = by_class["online"]["fake:lanes"]["train_steps"]
    assert steps > 0 and len(CountingStrategy.batches) == steps
    made = simloop.PredictorSetup(20, 40, 0, "cpu", simloop.api.ONLINE_TRAINING)
    by_object = simloop.run("fake:lanes", predictor=DriftPredictor(made), **settings)
    assert (
        by_object["online"]
        == simloop.run("fake:lanes", predictor=DriftPredictor, **settings)["online"]
    )
    cv = simloop.run("fake:lanes", predictor="cv", **settings)["online"]["fake:lanes"]
    assert cv["ade"] == cv["cv_ade"] and cv["train_steps"] == 0
