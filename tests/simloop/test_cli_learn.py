"""The learner's commands as a user runs them: train (and resume), divergence, experiments."""

import json

import pytest

from scenarios import spec as spec_module
from simloop.cli import main

STREAM = "fake:lanes,fake:weave,fake:lanes?speed=25"
TINY = [
    "--epochs",
    "2",
    "--samples",
    "80",
    "--batch-size",
    "16",
    "--memory-cl",
    "20",
    "--min-cases",
    "0",
    "--mdn-epochs",
    "2",
    "--quiet",
]
METRIC_KEYS = {
    "strategy",
    "scenarios",
    "ade",
    "fde",
    "min_ade",
    "min_fde",
    "avg_ade",
    "avg_fde",
    "avg_min_ade",
    "avg_min_fde",
    "forgetting",
    "bwt",
    "ckld",
    "weighted_ckld",
    "allocation",
    "memory_samples_used",
    "train_seconds",
    "seconds_per_epoch",
    "projections",
    "qp_failures",
    "config",
}


@pytest.fixture(autouse=True)
def fake(monkeypatch, tmp_path):
    monkeypatch.setitem(spec_module.SOURCES, "fake", "tests.scenarios.fake_source")
    monkeypatch.setenv("SIMLOOP_CACHE", str(tmp_path / "cache"))


def test_train_writes_metrics_and_report_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--stream", STREAM, "--strategy", "dgsm", "--out", str(out), *TINY]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert METRIC_KEYS <= set(metrics)
    assert metrics["scenarios"] == ["fake:lanes", "fake:weave", "fake:lanes"]
    assert metrics["ade"][0][1] is None and metrics["ade"][2][0] is not None
    assert len(metrics["weighted_ckld"][1]) == 1
    for key in ("cv_ade", "cv_fde"):
        assert len(metrics[key]) == 3 and all(v > 0 for v in metrics[key])
    printed = capsys.readouterr().out
    header = printed.splitlines()[1].split()
    assert header[:7] == ["scenario", "ADE", "m", "CV", "ADE", "m", "ADE/CV"]
    assert f"{metrics['cv_ade'][1]:.3f}" in printed.splitlines()[4]
    report = (out / "report.md").read_text()
    assert "error_matrix.png" in report and (out / "error_matrix.png").exists()
    assert main(["train", "--stream", STREAM, "--strategy", "dgsm", "--out", str(out), *TINY]) == 2
    assert "holds an earlier run; pass --resume" in capsys.readouterr().err
    assert (
        main(
            [
                "train",
                "--stream",
                STREAM,
                "--strategy",
                "dgsm",
                "--out",
                str(out),
                "--resume",
                *TINY,
            ]
        )
        == 0
    )
    assert json.loads((out / "metrics.json").read_text())["ade"] == metrics["ade"]


def test_train_errors_before_any_training(tmp_path, capsys):
    out = tmp_path / "bad"
    assert main(["train", "--stream", STREAM, "--strategy", "gem", "--out", str(out), *TINY]) == 2
    assert "unknown strategy 'gem'; valid strategies:" in capsys.readouterr().err
    assert (
        main(
            [
                "train",
                "--stream",
                STREAM,
                "--strategy",
                "gsm",
                "--out",
                str(out),
                "--device",
                "cuda:7",
                *TINY,
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "device" in err and "Traceback" not in err
    assert not (out / "checkpoint.pt").exists()


def test_divergence_prints_both_matrices(tmp_path, capsys):
    assert (
        main(
            [
                "divergence",
                "--stream",
                "fake:lanes,fake:weave",
                "--samples",
                "120",
                "--mdn-epochs",
                "3",
                "--min-cases",
                "1000",
                "--json",
                "--quiet",
            ]
        )
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    assert result["scenarios"] == ["fake:lanes", "fake:weave"]
    assert result["ckld"][0][0] == 0.0 and result["ckld"][0][1] != 0.0
    assert result["weights"]["current"] > result["weights"]["past"]
    assert result["reliable"] is False and result["warnings"]


@pytest.mark.parametrize(
    "which, extra",
    [
        ("compare", ["--strategies", "vanilla,gsm"]),
        ("memory", ["--memory-sizes", "0,10"]),
        ("forgetting", []),
    ],
)
def test_experiments_write_their_reports(tmp_path, which, extra):
    out = tmp_path / which
    assert main(["experiment", which, "--stream", STREAM, "--out", str(out), *TINY, *extra]) == 0
    report = (out / "report.md").read_text()
    assert "|" in report
    assert list(out.glob("*.png"))
