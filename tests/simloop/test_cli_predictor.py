"""``simloop run --predictor``: the constant-velocity baseline run, a user's predictor class,
and a class that is no predictor (one line, nothing written)."""

import json

import pytest
import torch

from scenarios import spec as spec_module
from simloop.cli import main
from tests.command import run_simloop
from tests.dgsm.user_predictor import DriftPredictor

FAST = [
    "--seconds-per-scenario",
    "15",
    "--rerun",
    "off",
    "--eval-every",
    "50",
    "--warmup-windows",
    "8",
]


def test_run_with_the_cv_predictor_is_the_constant_velocity_baseline(tmp_path, capsys):
    out = tmp_path / "cv"
    argv = ["run", "--stream", "highway:merge,highway:roundabout", "--predictor", "cv"]
    assert main([*argv, "--out", str(out), *FAST]) == 0
    assert "dgsm, predictor cv online" in capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["config"]["train"]["predictor"] == "cv"
    assert set(metrics["online"]) == {"highway:merge", "highway:roundabout"}
    for score in metrics["online"].values():
        assert score["predictions"] > 0 and score["train_steps"] == 0
        assert (score["ade"], score["fde"]) == (score["cv_ade"], score["cv_fde"])
    assert metrics["forgetting_curve"] and all(
        point["ade"] == point["cv_ade"] for point in metrics["forgetting_curve"]
    )
    assert metrics["train_steps"] == 0 and "model" not in torch.load(
        out / "checkpoint.pt", weights_only=False
    )


def test_a_users_predictor_class_is_driven_and_checkpointed(tmp_path):
    out = tmp_path / "mine"
    name = "tests.dgsm.user_predictor:DriftPredictor"
    argv = ["run", "--stream", "highway:merge", "--predictor", name, "--strategy", "vanilla"]
    assert main([*argv, "--out", str(out), *FAST]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["config"]["train"]["predictor"] == name
    score = metrics["online"]["highway:merge"]
    assert score["train_steps"] > 0 and score["ade"] != score["cv_ade"]
    checkpoint = torch.load(out / "checkpoint.pt", weights_only=False)
    assert checkpoint["predictor"] == name and "variant" not in checkpoint
    drift = checkpoint["model"]["drift"]
    assert drift.shape == (2,) and drift.abs().sum() > 0  # it learnt a drift


def test_a_class_that_is_no_predictor_is_one_line_and_writes_nothing(tmp_path):
    out = tmp_path / "bad"
    name = "tests.dgsm.user_predictor:PredictOnly"
    argv = ["run", "--stream", "highway:merge", "--predictor", name, "--out", str(out)]
    done = run_simloop(argv, tmp_path / "cache")  # from the repository: the module is found
    assert done.returncode == 2
    assert done.stderr == (
        f"simloop: error: predictor {name}: PredictOnly has no update method (a predictor needs "
        f"predict(scenes) and update(batch, constraints))\n"
    )
    assert not out.exists()


OFFLINE = ["--stream", "fake:weave,fake:lanes?speed=25", "--samples", "80", "--epochs", "2"]
OFFLINE += ["--batch-size", "16", "--memory-cl", "20", "--min-cases", "0", "--mdn-epochs", "2"]


@pytest.fixture
def fake(monkeypatch, tmp_path):
    monkeypatch.setitem(spec_module.SOURCES, "fake", "tests.scenarios.fake_source")
    monkeypatch.setenv("SIMLOOP_CACHE", str(tmp_path / "cache"))


def test_train_with_the_cv_predictor_scores_constant_velocity_and_cannot_resume(
    fake, tmp_path, capsys
):
    out = tmp_path / "cv"
    assert main(["train", *OFFLINE, "--predictor", "cv", "--quiet", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["config"]["predictor"] == "cv"
    for c in range(2):
        assert metrics["ade"][c][c] == metrics["cv_ade"][c] == metrics["min_ade"][c][c]
    assert metrics["forgetting"] == [0.0]  # nothing learnt, nothing forgotten
    capsys.readouterr()
    argv = ["train", *OFFLINE, "--predictor", "cv", "--quiet", "--out", str(out), "--resume"]
    assert main(argv) == 2
    assert capsys.readouterr().err == (
        "simloop: error: --resume: predictor cv has no state_dict and load_state_dict, so its "
        "run cannot be resumed\n"
    )


def test_train_drives_a_users_predictor_under_gsm_and_keeps_its_best_epoch(fake, tmp_path):
    DriftPredictor.steps.clear()
    out = tmp_path / "mine"
    name = "tests.dgsm.user_predictor:DriftPredictor"
    argv = ["train", *OFFLINE, "--predictor", name, "--strategy", "gsm", "--lr", "0.05"]
    assert main([*argv, "--quiet", "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["config"]["predictor"] == name and metrics["ade"][1][0] is not None
    assert any(past for _, _, past in DriftPredictor.steps)  # the second scenario's memory
    checkpoint = torch.load(out / "checkpoint.pt", weights_only=False)
    assert set(checkpoint["model"]) == {"drift"}
    assert main([*argv, "--quiet", "--out", str(out), "--resume"]) == 0  # it has a state
