"""Run config files: --config holds a command's options (typed options override it) and
--dump-config prints the options in force as a file that reads back the same."""

import json

import pytest

from scenarios import spec as spec_module
from simloop.cli import main
from simloop.errors import shown

TINY = ["--epochs", "1", "--samples", "60", "--batch-size", "16", "--memory-cl", "20"]
TINY += ["--min-cases", "0", "--mdn-epochs", "2", "--quiet"]


@pytest.fixture(autouse=True)
def fake(monkeypatch, tmp_path):
    monkeypatch.setitem(spec_module.SOURCES, "fake", "tests.scenarios.fake_source")
    monkeypatch.setenv("SIMLOOP_CACHE", str(tmp_path / "cache"))


def dumped(capsys, argv: list[str]) -> str:
    capsys.readouterr()
    assert main([*argv, "--dump-config"]) == 0
    return capsys.readouterr().out


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--stream", "fake:lanes", "--out", "o", "--lr", "0.002", "--model", "paper"],
        ["run", "--stream", "fake:lanes", "--out", "o", "--seconds-per-scenario", "20"],
        ["stress", "--stream", "fake:lanes", "--out", "o", "--strategies", "vanilla"],
        ["experiment", "forgetting", "--stream", "fake:lanes", "--out", "o", "--quiet"],
    ],
)
def test_a_dumped_config_reads_back_the_same(tmp_path, capsys, argv):
    text = dumped(capsys, argv)
    assert 'stream = "fake:lanes"' in text and 'out = "o"' in text
    path = tmp_path / "run.toml"
    path.write_text(text)
    again = [argv[0], *argv[1:2] * (argv[0] == "experiment"), "--config", str(path)]
    assert dumped(capsys, again) == text


def test_the_command_line_overrides_the_file(tmp_path, capsys):
    path = tmp_path / "run.toml"
    path.write_text('stream = "fake:lanes"\nout = "o"\nlr = 0.5\nquiet = true\n')
    text = dumped(capsys, ["train", "--config", str(path), "--lr", "0.25"])
    assert "lr = 0.25" in text.splitlines() and "quiet = true" in text.splitlines()


def test_a_run_from_a_file_is_the_run_from_the_command_line(tmp_path, capsys):
    argv = ["train", "--stream", "fake:lanes,fake:weave", "--strategy", "gsm", *TINY]
    assert main([*argv, "--out", str(tmp_path / "typed")]) == 0
    path = tmp_path / "run.toml"
    path.write_text(dumped(capsys, [*argv, "--out", str(tmp_path / "filed")]))
    assert main(["train", "--config", str(path)]) == 0
    typed, filed = (
        json.loads((tmp_path / name / "metrics.json").read_text()) for name in ("typed", "filed")
    )
    assert typed["ade"] == filed["ade"] and filed["config"]["strategy"] == "gsm"


def test_a_key_that_is_no_option_is_one_line_naming_file_and_key(tmp_path, capsys):
    path = tmp_path / "run.toml"
    path.write_text('stream = "fake:lanes"\nlrr = 1\n')
    assert main(["train", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    # the path as every error line echoes one: cut in the middle past 80 characters, as a long
    # base temp folder (pytest-of-root/pytest-102/popen-gw0/...) makes it
    expected = f"simloop: error: {shown(path)}: 'lrr' is no option of simloop train; valid: "
    assert err.startswith(expected)
    assert err.count("\n") == 1


def test_an_on_off_option_reads_from_a_file_and_a_non_boolean_is_one_line(tmp_path, capsys):
    run_file = tmp_path / "run.toml"
    run_file.write_text("cv_gate = false\n", encoding="utf-8")
    argv = ["run", "--stream", "fake:lanes", "--out", "o", "--config", str(run_file)]
    assert "cv_gate = false" in dumped(capsys, argv).splitlines()
    assert "cv_gate = true" in dumped(capsys, [*argv, "--cv-gate"]).splitlines()
    run_file.write_text('cv_gate = "off"\n', encoding="utf-8")
    assert main(argv) == 2
    assert (
        capsys.readouterr().err
        == f"simloop: error: {shown(run_file)}: cv_gate = 'off': want true or false\n"
    )
