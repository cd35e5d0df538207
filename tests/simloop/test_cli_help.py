"""The command line takes its defaults from the config dataclasses, shows them in ``--help``,
prints its version, and ends quietly when its reader closes stdout."""

import argparse
import functools
import importlib.metadata
import subprocess
import tomllib
from pathlib import Path

import pytest

from dgsm.divergence import DivergenceConfig
from dgsm.online import ONLINE_TRAINING, OnlineConfig
from dgsm.trainer import TrainConfig
from scenarios.sumo.source import SumoConfig
from scenarios.windows import WindowConfig
from simloop import demo
from simloop.cli import build_parser, main
from simloop.executor import ExecutorConfig
from simloop.loop import LoopConfig
from simloop.viz import VizConfig
from tests.command import simloop_command

COMMANDS = {
    "scenarios": ["scenarios"],
    "generate": ["generate", "x:y", "--out", "o.npz"],
    "data": ["data", "inspect", "x:y"],
    "train": ["train", "--stream", "x:y", "--out", "o"],
    "divergence": ["divergence", "--stream", "x:y"],
    "experiment": ["experiment", "forgetting", "--stream", "x:y", "--out", "o"],
    "run": ["run", "--stream", "x:y", "--out", "o"],
    "demo": ["demo"],
    "stress": ["stress", "--stream", "x:y", "--out", "o"],
}
"""Each command with the least it needs to parse: its path, positionals and required options."""

DATA = {
    "seed": (TrainConfig, "seed"),
    "obs_frames": (WindowConfig, "obs_frames"),
    "fut_frames": (WindowConfig, "fut_frames"),
    "stride": (WindowConfig, "stride"),
    "max_agents": (WindowConfig, "max_agents"),
    "samples": (WindowConfig, "samples_per_scenario"),
    "sim_timeout": (SumoConfig, "worker_timeout_s"),
    "workers": (ExecutorConfig, "workers"),
    "retries": (ExecutorConfig, "retries"),
    "ray": (ExecutorConfig, "ray"),
}


def _learner(config) -> dict:
    """The learner's options (offline TrainConfig, online ONLINE_TRAINING) and their fields."""
    fields = {
        "predictor": "predictor",
        "model": "model",
        "init_from": "init_from",
        "lr": "learning_rate",
        "clip_norm": "clip_norm",
        "optimizer": "optimizer",
        "memory": "memory",
        "memory_cl": "memory_cl",
        "solver": "solver",
        "device": "device",
        "precision": "precision",
        "compile": "compile",
    }
    divergence = config.divergence if isinstance(config, TrainConfig) else DivergenceConfig
    return (
        {dest: (config, name) for dest, name in fields.items()}
        | {
            "min_cases": (divergence, "min_cases"),
        }
        | DIVERGENCE
    )


DIVERGENCE = {
    "mdn_epochs": (DivergenceConfig, "epochs"),
    "divergence_repeats": (DivergenceConfig, "repeats"),
    "mc_draws": (DivergenceConfig, "n_mc"),
}
"""The divergence measure's options, defaults in DivergenceConfig wherever they appear."""


OFFLINE = (
    DATA
    | _learner(TrainConfig)
    | {"epochs": (TrainConfig, "epochs"), "batch_size": (TrainConfig, "batch_size")}
)
ONLINE = _learner(ONLINE_TRAINING) | {
    "strategy": (ONLINE_TRAINING, "strategy"),
    "seed": (ONLINE_TRAINING, "seed"),
    "duration": (LoopConfig, "duration"),
    "seconds_per_scenario": (LoopConfig, "seconds_per_scenario"),
    "train_every": (LoopConfig, "train_every"),
    "updates_per_tick": (LoopConfig, "updates_per_tick"),
    "train_agents": (LoopConfig, "train_agents"),
    "perception_radius": (LoopConfig, "perception_radius"),
    "eval_every": (LoopConfig, "eval_every"),
    "batch_size": (OnlineConfig, "batch_size"),
    "warmup_windows": (OnlineConfig, "warmup_windows"),
    "reallocate_every": (OnlineConfig, "reallocate_every"),
    "divergence_delay": (OnlineConfig, "divergence_delay"),
    "cv_gate": (LoopConfig, "cv_gate"),
    "gate_agents": (LoopConfig, "gate_agents"),
    "connect_url": (VizConfig, "connect_url"),
    "rerun_port": (VizConfig, "grpc_port"),
    "rerun_web_port": (VizConfig, "web_port"),
    "rerun_bind": (VizConfig, "bind"),
    "sim_timeout": (SumoConfig, "worker_timeout_s"),
}
HOMES = {
    "scenarios": {},
    "generate": DATA,
    "data": DATA,
    "train": OFFLINE | {"strategy": (TrainConfig, "strategy")},
    "divergence": DATA | {"min_cases": (DivergenceConfig, "min_cases")} | DIVERGENCE,
    "experiment": OFFLINE,
    "run": ONLINE,
    "demo": ONLINE
    | {
        "seconds_per_scenario": (demo, "SECONDS_PER_SCENARIO"),
        "init_from": (demo, "PRETRAINED"),
        "train_every": (demo, "TRAIN_EVERY"),
        "lr": (demo, "LEARNING_RATE"),
        "optimizer": (demo, "OPTIMIZER"),
        "memory_cl": (demo, "MEMORY_CL"),
    },
    "stress": {k: v for k, v in ONLINE.items() if k != "seconds_per_scenario"}
    | {"rerun": (VizConfig, "mode")}
    | {k: DATA[k] for k in ("workers", "retries", "ray")},
}
"""Per command: option dest -> (the config, or demo module, holding its default; the field)."""

NO_HOME = {
    "help",
    "interaction_root",
    "endless",
    "n_scenarios",
    "no_cache",
    "rebuild",
    "json",
    "quiet",
    "stream",
    "target",
    "which",
    "out",
    "overwrite",
    "config",
    "dump_config",
    "resume",
    "threads",
    "rerun",
    "keep_serving",
    "seconds_per_scenario",
    "strategies",
    "memory_sizes",
    "perturbations",
}
"""Options with no config field behind them (stress's 30 s scenarios, run's ``--rerun save``)."""

CASES = [(command, dest) for command, homes in HOMES.items() for dest in homes]


@functools.cache
def _subparser(command: str) -> argparse.ArgumentParser:
    """The parser of one command (``data`` is ``data inspect``)."""
    parser = build_parser()
    for name in COMMANDS[command][:2] if command == "data" else COMMANDS[command][:1]:
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[name]
    return parser


@functools.cache
def _parsed(command: str) -> argparse.Namespace:
    return build_parser().parse_args(COMMANDS[command])


def _expected(command: str, dest: str):
    owner, name = HOMES[command][dest]
    return getattr(owner, name)


@pytest.mark.parametrize(("command", "dest"), CASES, ids=[f"{c}-{d}" for c, d in CASES])
def test_an_option_left_out_takes_its_configs_default(command, dest):
    assert getattr(_parsed(command), dest) == _expected(command, dest)


@pytest.mark.parametrize("command", COMMANDS)
def test_every_option_has_a_config_home_or_is_known_to_have_none(command):
    dests = {action.dest for action in _subparser(command)._actions}
    assert dests - set(HOMES[command]) - NO_HOME == set()


def _help_entries(text: str) -> dict[str, str]:
    """Option string -> its whole entry (option strings, help, default) in a help text."""
    entries: dict[str, list[str]] = {}
    current: list[str] | None = None
    for line in text.splitlines():
        if line.startswith("  -"):
            current = [line.strip()]
            for part in line.strip().split("  ")[0].split(", "):
                entries[part.split(" ")[0]] = current
        elif current is not None and line.startswith("   "):
            current.append(line.strip())
        else:
            current = None
    return {option: " ".join(lines) for option, lines in entries.items()}


def _help(command: str, capsys, monkeypatch) -> str:
    """The ``--help`` text of one command, one entry a line."""
    monkeypatch.setenv("COLUMNS", "1000")
    path = COMMANDS[command][:2] if command == "data" else COMMANDS[command][:1]
    with pytest.raises(SystemExit) as exit_:
        main([*path, "--help"])
    assert exit_.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("command", COMMANDS)
def test_help_shows_each_options_default_from_its_config(command, capsys, monkeypatch):
    text = _help(command, capsys, monkeypatch)
    entries = _help_entries(text)
    options = {
        a.dest: a.option_strings[0] for a in _subparser(command)._actions if a.option_strings
    }
    for dest in HOMES[command]:
        value = _expected(command, dest)
        if value is not None and value is not False:  # a flag that is off shows no default
            assert f"(default: {value})" in entries[options[dest]], entries[options[dest]]
    assert "(default: None)" not in text and "(default: False)" not in text


def test_help_of_train_and_run_shows_the_paper_and_the_online_defaults(capsys, monkeypatch):
    train = _help_entries(_help("train", capsys, monkeypatch))
    assert f"(default: {TrainConfig.epochs})" in train["--epochs"]
    assert f"(default: {TrainConfig.memory_cl})" in train["--memory-cl"]
    assert f"(default: {WindowConfig.samples_per_scenario})" in train["--samples"]
    assert "(default:" not in train["--clip-norm"] and "(default:" not in train["--resume"]
    run = _help_entries(_help("run", capsys, monkeypatch))
    assert f"(default: {LoopConfig.perception_radius})" in run["--perception-radius"]
    assert f"(default: {OnlineConfig.batch_size})" in run["--batch-size"]
    assert f"(default: {ONLINE_TRAINING.optimizer})" in run["--optimizer"]
    demo_help = _help_entries(_help("demo", capsys, monkeypatch))
    assert f"(default: {demo.LEARNING_RATE})" in demo_help["--lr"]


def test_version_prints_the_package_version_and_exits_0(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out == f"simloop {importlib.metadata.version('simloop')}\n"


def test_version_falls_back_to_pyproject_without_package_metadata(capsys, monkeypatch):
    def missing(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "version", missing)
    pyproject = Path(__file__).resolve().parents[2] / "pyproject.toml"
    version = tomllib.loads(pyproject.read_text())["project"]["version"]
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out == f"simloop {version}\n"


@pytest.mark.parametrize("argv", [["scenarios", "--json"], ["train", "--help"]])
def test_a_reader_that_closed_stdout_ends_the_command_quietly(argv):
    process = subprocess.Popen(
        [*simloop_command(), *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    process.stdout.close()  # before the command (busy importing torch) writes a byte
    stderr = process.stderr.read().decode()
    process.stderr.close()
    assert process.wait(timeout=120) in (0, 141), stderr
    assert "Traceback" not in stderr and "BrokenPipeError" not in stderr, stderr


def test_piping_scenarios_into_head_shows_no_traceback():
    command = " ".join(simloop_command()) + " scenarios --json | head -c 10"
    done = subprocess.run(command, shell=True, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and len(done.stdout) == 10
    assert "Traceback" not in done.stderr, done.stderr
