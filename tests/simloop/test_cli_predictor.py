"""``simloop run --predictor``: the constant-velocity baseline run, a user's predictor class,
and a class that is no predictor (one line, nothing written)."""

import json

import torch

from simloop.cli import main
from tests.command import run_simloop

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
    assert metrics["config"]["online"]["predictor"] == "cv"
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
    assert metrics["config"]["online"]["predictor"] == name
    score = metrics["online"]["highway:merge"]
    assert score["train_steps"] > 0 and score["ade"] != score["cv_ade"]
    drift = torch.load(out / "checkpoint.pt", weights_only=False)["drift"]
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
