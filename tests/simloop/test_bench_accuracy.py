"""``python -m bench accuracy``: its figures and targets, and one tiny run of the real commands
on the test-only fake source."""

import json

import pytest

from bench import accuracy
from bench.__main__ import main
from scenarios import spec as spec_module
from simloop import report

FAKE = "fake:lanes,fake:weave,fake:lanes?speed=25"


def test_spearman_ranks_ties_and_refuses_constants():
    assert report.spearman([1, 2, 3], [10, 20, 30]) == 1.0
    assert report.spearman([3, 2, 1], [10, 20, 30]) == -1.0
    assert report.spearman([1, 1, 2], [5, 6, 7]) == pytest.approx(0.866, abs=1e-3)
    assert report.spearman([4, 4], [1, 2]) is None
    assert report.spearman([1], [1]) is None


def train_metrics(fallback: bool = False) -> dict:
    """metrics.json of a three-scenario ``simloop train`` run, the fields the bench reads."""
    return {
        "scenarios": ["a:merge", "b:roundabout", "c:intersection"],
        "ade": [[1.0, None, None], [1.1, 2.0, None], [1.2, 2.1, 0.7]],
        "min_ade": [[0.5, None, None], [0.5, 1.0, None], [0.6, 1.1, 0.3]],
        "cv_ade": [2.0, 2.5, 1.0],
        "weighted_ckld": [[], [3.0], [1.0, 4.0]],
        "allocation": [[], [3500], [875, 3500]],
        "divergence_fallback": [False, fallback, fallback],
        "train_seconds": [1.0, 2.0, 3.0],
        "config": {"seed": 0, "epochs": 10},
    }


def test_offline_figures_and_targets():
    figures = accuracy.offline_figures(train_metrics())
    first = figures["scenarios"]["a:merge"]
    assert first["ade_after_learning"] == 1.0 and first["ade_final"] == 1.2
    assert first["ade_over_cv"] == 0.6 and first["min_ade_over_cv"] == 0.3
    last = figures["rows"][-1]
    assert last["past"] == ["a:merge", "b:roundabout"] and last["spearman"] == 1.0
    assert last["largest_weighted_ckld_gets_most_memory"] is True
    assert figures["rows"][1]["spearman"] is None
    targets = accuracy.offline_targets("cv-residual", figures)
    assert targets["offline cv-residual a:merge ADE/CV"]["met"] is True
    assert targets["offline cv-residual b:roundabout ADE/CV"] == {
        "value": 0.84,
        "target": "<= 0.8",
        "met": False,
    }
    assert targets["offline cv-residual c:intersection minADE/CV"]["met"] is True
    assert targets["offline cv-residual allocation follows weighted CKLD"]["met"] is True
    assert set(accuracy.offline_targets("paper", figures)) == {
        "offline paper allocation follows weighted CKLD"
    }
    fallback = accuracy.offline_targets(
        "cv-residual", accuracy.offline_figures(train_metrics(True))
    )
    assert fallback["offline cv-residual divergence_fallback"]["met"] is False
    assert fallback["offline cv-residual allocation follows weighted CKLD"]["met"] is False


def test_online_figures_and_targets():
    metrics = {
        "online": {
            "a:merge": {"ade": 0.9, "cv_ade": 1.0},
            "b:roundabout": {"ade": 2.2, "cv_ade": 2.0},
        },
        "forgetting_curve": [
            {"ade": {"a:merge": 5.0}, "cv_ade": {"a:merge": 1.0}},
            {
                "ade": {"a:merge": 0.8, "b:roundabout": 1.7},
                "cv_ade": {"a:merge": 1.0, "b:roundabout": 2.0},
            },
        ],
        "segments": [
            {"scenario": name, "memory": {}, "weighted_ckld": {}, "divergence_fallback": flag}
            for name, flag in (("a:merge", True), ("b:roundabout", True), ("a:merge", False))
        ],
        "seconds": 10.0,
        "realtime_factor": 4.0,
        "config": {"stream": "a:merge,b:roundabout,a:merge", "train": {"seed": 0}},
    }
    figures = accuracy.online_figures(metrics)
    assert figures["scenarios"]["a:merge"]["online_ade_over_cv"] == 0.9
    assert figures["scenarios"]["b:roundabout"]["holdout_ade_over_cv"] == 0.85
    targets = accuracy.online_targets(figures)
    assert targets["online a:merge ADE/CV"]["met"] is True
    assert targets["online b:roundabout ADE/CV"]["met"] is False
    assert targets["online b:roundabout held-out ADE/CV at the end"]["met"] is True
    assert "online a:merge held-out ADE/CV at the end" not in targets
    assert targets["online divergence_fallback from segment 3"] == {
        "value": [False],
        "target": "all false",
        "met": True,
    }


def test_bad_options_give_one_error_line(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["accuracy", "--variants", "paper,nope"])
    assert exc.value.code == 2
    assert "argument --variants: 'paper,nope'" in capsys.readouterr().err
    assert main(["accuracy", "--skip-online", "--skip-offline"]) == 2
    err = capsys.readouterr().err
    assert err == "bench accuracy: error: --skip-online with --skip-offline: nothing to measure\n"


def test_tiny_run_prints_one_json_object(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(spec_module.SOURCES, "fake", "tests.scenarios.fake_source")
    monkeypatch.setenv("SIMLOOP_CACHE", str(tmp_path / "cache"))
    online = ("run", "--stream", FAKE, "--seconds-per-scenario", "13", "--strategy", "dgsm")
    monkeypatch.setattr(accuracy, "DEMO_COMMAND", online)
    monkeypatch.setattr(accuracy, "STREAM", FAKE)
    argv = ["accuracy", "--json", "--quiet", "--epochs", "1", "--samples", "60"]
    out = tmp_path / "runs"
    assert main([*argv, "--variants", "cv-residual", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    figures = json.loads(captured.out)
    assert captured.err == ""
    assert figures["online"]["stream"] == FAKE
    assert set(figures["online"]["scenarios"]) == {"fake:lanes", "fake:weave"}
    assert len(figures["online"]["segments"]) == 3
    offline = figures["offline"]["cv-residual"]
    assert "--clip-norm 1" in offline["options"] and len(offline["rows"]) == 3
    assert set(figures["offline"]) == {"stream", "cv-residual"}
    assert figures["all_met"] == all(t["met"] for t in figures["targets"].values())
    assert (out / "demo" / "metrics.json").exists()
    assert main([*argv, "--skip-online", "--out", str(out)]) == 2
    assert "cv-residual/ holds an earlier run" in capsys.readouterr().err
