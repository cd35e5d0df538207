"""The learner's commands as a user runs them: train (and resume), divergence, experiments."""

import json

import numpy as np
import pytest
import torch

from dgsm.divergence import DivergenceConfig
from dgsm.trainer import ContinualRunner, OfflineMetrics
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


@pytest.fixture(autouse=True)
def fake(monkeypatch, tmp_path):
    monkeypatch.setitem(spec_module.SOURCES, "fake", "tests.scenarios.fake_source")
    monkeypatch.setenv("SIMLOOP_CACHE", str(tmp_path / "cache"))


def test_train_writes_metrics_and_report_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--stream", STREAM, "--strategy", "dgsm", "--out", str(out), *TINY]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) == OfflineMetrics.__required_keys__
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
    assert "holds an earlier run; pass --overwrite to replace it, --resume to continue it" in (
        capsys.readouterr().err
    )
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


TIMINGS = ("train_seconds", "seconds_per_epoch")
"""Wall-clock keys of the metrics, the only ones two runs of one command may differ in."""


def _without_timings(results: dict) -> dict:
    return {key: value for key, value in results.items() if key not in TIMINGS}


def _assert_same(a, b, where: str = "checkpoint") -> None:
    """Fail unless two checkpoint structures (dicts, lists, tensors, arrays) are equal."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for key in a:
            _assert_same(a[key], b[key], f"{where}/{key}")
    elif isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=where, strict=True)
    else:
        assert a == b, where


def test_train_killed_in_scenario_2_resumes_to_the_uninterrupted_result(
    tmp_path, monkeypatch, capsys
):
    """Ctrl-C at the start of scenario 2, then --resume, ends where one unbroken run ends.

    Why this bites: a resume that retrained scenario 1 with other randomness (or from a model
    not restored from the checkpoint) changes every ADE of both rows; one that skipped
    scenario 2 leaves its row null; both break the metrics and the checkpoint's equality with
    the unbroken run. A resume that ignored the checkpoint and started over with the same
    seed would match them, so the trained scenarios are counted too (only scenario 2 on
    resume), and scenario 1's timing must be the killed run's, read back from its checkpoint.
    """
    stream = "fake:lanes,fake:weave"
    tiny = ["--strategy", "dgsm", *TINY, "--epochs", "1", "--samples", "40"]
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    assert main(["train", "--stream", stream, "--out", str(whole), *tiny]) == 0

    trained: list[int] = []
    kill_at = [1]
    scenario = ContinualRunner._scenario

    def counted(self, c, *args):
        if c in kill_at:
            raise KeyboardInterrupt
        trained.append(c)
        return scenario(self, c, *args)

    monkeypatch.setattr(ContinualRunner, "_scenario", counted)
    assert main(["train", "--stream", stream, "--out", str(killed), *tiny]) == 130
    assert "simloop: interrupted" in capsys.readouterr().err
    assert trained == [0]
    assert not (killed / "metrics.json").exists()
    after_kill = torch.load(killed / "checkpoint.pt", weights_only=False)
    assert after_kill["done"] == 1 and after_kill["results"]["ade"][1] == [None, None]

    kill_at.clear()
    trained.clear()
    assert main(["train", "--stream", stream, "--out", str(killed), "--resume", *tiny]) == 0
    assert trained == [1]
    resumed = json.loads((killed / "metrics.json").read_text())
    unbroken = json.loads((whole / "metrics.json").read_text())
    assert _without_timings(resumed) == _without_timings(unbroken)
    assert all(None not in row for row in resumed["ade"][1:])
    assert resumed["train_seconds"][0] == after_kill["results"]["train_seconds"][0]
    final = torch.load(killed / "checkpoint.pt", weights_only=False)
    reference = torch.load(whole / "checkpoint.pt", weights_only=False)
    final["results"], reference["results"] = (
        _without_timings(final["results"]),
        _without_timings(reference["results"]),
    )
    _assert_same(final, reference)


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
    assert result["repeats"] == 3 and result["interval"] == 0.9
    for key in ("ckld", "weighted_ckld"):
        (low, high), mean = result[f"{key}_interval"][0][1], result[key][0][1]
        assert low < mean < high
    assert result["converged"] == [False, False]  # 3 epochs: stopped by --mdn-epochs
    assert len(result["heldout_nll"]) == 2 and 0 <= result["mc_change"] < 1


def test_divergence_prints_each_ckld_with_its_interval_and_the_fits(tmp_path, capsys):
    args = ["divergence", "--stream", "fake:lanes,fake:weave", "--samples", "120"]
    assert main([*args, "--min-cases", "0", "--divergence-repeats", "2", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "weighted CKLD (row current), nats: mean (90% interval) over 2 MDN repeats" in printed
    rows = [line.split("|")[1:-1] for line in printed.splitlines() if "| fake:lanes |" in line]
    cells = [cell.strip() for cell in rows[1]]  # the weighted CKLD table: CKLD, weighted, fits
    assert cells[1] == "-"
    mean, span = cells[2].split(" (")
    low, high = span.rstrip(")").split("-")
    assert float(low) < float(mean) < float(high)
    draws = DivergenceConfig().n_mc
    assert "MDN held-out NLL (nats)" in printed and f"Monte-Carlo: {draws} draws" in printed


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


def test_a_user_s_strategy_class_trains_through_the_command(tmp_path, capsys):
    from tests.dgsm.user_strategy import CountingStrategy

    CountingStrategy.batches.clear()
    name = "tests.dgsm.user_strategy:CountingStrategy"
    out = tmp_path / "run"
    assert main(["train", "--stream", STREAM, "--strategy", name, "--out", str(out), *TINY]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["config"]["strategy"] == name and metrics["ade"][2][0] is not None
    assert len(CountingStrategy.batches) > 0 and max(CountingStrategy.batches) <= 16


@pytest.mark.parametrize(
    "name, message",
    [
        ("tests.nosuch:Thing", "cannot import tests.nosuch"),
        ("tests.dgsm.user_strategy:NotAStrategy", "NotAStrategy is not a dgsm.strategies.Strategy"),
        ("tests.dgsm.user_strategy:Missing", "has no class named 'Missing'"),
    ],
)
def test_a_bad_strategy_class_is_one_line(tmp_path, capsys, name, message):
    argv = ["train", "--stream", STREAM, "--strategy", name, "--out", str(tmp_path / "r"), *TINY]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and not (tmp_path / "r").exists()
