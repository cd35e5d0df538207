"""Sweeps as a user relies on them: the runs of ``stress`` and ``experiment`` give the serial
run's results on two workers and on Ray, a sweep run again takes its finished runs from the
cache, and Ctrl-C keeps the runs that finished."""

import json
import os
import shutil
import signal
import time
from pathlib import Path

import psutil
import pytest

from scenarios.spec import SOURCES
from simloop.cli import main
from simloop.interrupts import stop_line
from simloop.metrics import reproducible
from simloop.sweep import SWEEP_FILE
from tests.command import run_simloop, start_simloop
from tests.conftest import RAY
from tests.simloop.test_cli_learn import STREAM, TINY
from tests.simloop.test_loop import FAST, fake  # noqa: F401 (fake: the autouse fixture)

STRESS = ["stress", "--stream", "fake:lanes,fake:weave", "--perturbations", "abrupt,recurring"]
LOUD = [option for option in FAST if option != "--quiet"]
STRESS += ["--strategies", "vanilla,dgsm", *LOUD]
RUNS = ["abrupt/vanilla", "abrupt/dgsm", "recurring/vanilla", "recurring/dgsm"]


def run_metrics(out, runs) -> dict:
    return {run: reproducible(json.loads((out / run / "metrics.json").read_text())) for run in runs}


def _stress_serially(folder: Path) -> None:
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(SOURCES, "fake", "tests.scenarios.fake_source")
        patch.setenv("SIMLOOP_CACHE", str(folder / "cache"))
        assert main([*STRESS, "--out", str(folder / "stress"), "--workers", "1"]) == 0


@pytest.fixture
def serial_stress(built_once) -> Path:
    """STRESS run once a session on one worker (``stress``: its output folder, ``cache``: the
    cache that holds its finished runs), for the tests that compare with it or run it again."""
    return built_once("serial-stress", _stress_serially)


def assert_serial_results(serial: Path, out: Path) -> None:
    """The runs and the summary of the sweep in ``out`` are those of the serial one."""
    assert run_metrics(out, RUNS) == run_metrics(serial / "stress", RUNS)
    assert (out / "stress.json").read_bytes() == (serial / "stress" / "stress.json").read_bytes()


def test_stress_on_two_workers_gives_the_serial_runs_results(tmp_path, serial_stress):
    assert run_metrics(serial_stress / "stress", RUNS)["abrupt/dgsm"]["train_steps"] > 0
    out = tmp_path / "stress"  # the fake fixture's own, empty cache: the runs run, not read
    assert main([*STRESS, "--out", str(out), "--workers", "2"]) == 0
    assert_serial_results(serial_stress, out)


@RAY
def test_stress_on_ray_gives_the_serial_runs_results(tmp_path, serial_stress, local_ray):
    out = tmp_path / "stress"
    assert main([*STRESS, "--out", str(out), "--ray", "local"]) == 0
    assert_serial_results(serial_stress, out)


def test_experiments_on_two_workers_give_the_serial_runs_results(tmp_path, monkeypatch):
    strategies = ["vanilla", "gsm", "dgsm"]
    outs = {}
    for workers in ("1", "2"):
        outs[workers] = out = tmp_path / workers
        monkeypatch.setenv("SIMLOOP_CACHE", str(tmp_path / f"cache-{workers}"))  # runs each
        argv = ["experiment", "compare", "--stream", STREAM, "--out", str(out), *TINY]
        assert main([*argv, "--strategies", ",".join(strategies), "--workers", workers]) == 0
    serial = run_metrics(outs["1"], strategies)
    assert run_metrics(outs["2"], strategies) == serial


def test_a_sweep_run_again_takes_its_finished_runs_from_the_cache(
    tmp_path, monkeypatch, serial_stress, capsys
):
    shutil.copytree(serial_stress, tmp_path, dirs_exist_ok=True)
    out = tmp_path / "stress"
    monkeypatch.setenv("SIMLOOP_CACHE", str(tmp_path / "cache"))
    first = (out / "stress.json").read_bytes()
    capsys.readouterr()
    assert main([*STRESS, "--out", str(out)]) == 0  # the same sweep: no --overwrite needed
    err = capsys.readouterr().err
    assert sorted(line.split(":")[0].strip() for line in err.splitlines() if "cache" in line) == (
        sorted(RUNS)
    )
    assert "finished before, from the cache" in err and "done (" not in err
    assert (out / "stress.json").read_bytes() == first
    other = [*STRESS[: -len(LOUD)], "--strategies", "vanilla", *LOUD]
    assert main([*other, "--out", str(out)]) == 2  # another sweep: refused
    assert "holds an earlier run of other options; pass --overwrite" in capsys.readouterr().err


SWEEP = ["stress", "--stream", "highway:merge,highway:roundabout", "--seconds-per-scenario", "15"]
SWEEP += ["--perturbations", "abrupt,recurring", "--strategies", "vanilla,dgsm"]
SWEEP_RUNS = 4


def stopped_sweep(tmp_path, signum, where=("--workers", "2")) -> tuple[list[str], list]:
    """SWEEP on ``where`` (2 workers, or a Ray) into ``tmp_path / "stress"``, stopped by
    ``signum`` sent to its whole process group (as a terminal's Ctrl-C, ``docker stop`` or
    systemd send it) once a run has finished: the driver cancels the jobs (its workers leave
    the signal to it), no traceback follows the one line, only whole finished runs are kept
    and no process of the sweep (nor of its Ray) is left. Its argv and the finished runs."""
    out, cache = tmp_path / "stress", tmp_path / "cache"
    argv = [*SWEEP, *where, "--out", str(out)]
    process = start_simloop(argv, cache, start_new_session=True)
    deadline = time.monotonic() + 300
    while not list(out.glob("*/*/metrics.json")) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert process.poll() is None, process.stderr.read()
    jobs = [p for p in psutil.Process(process.pid).children(recursive=True)]
    os.killpg(process.pid, signum)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 128 + signum, err
    assert err.splitlines()[-1] == stop_line(signum) and "Traceback" not in err
    finished = sorted(p.parent.relative_to(out) for p in out.glob("*/*/metrics.json"))
    assert 1 <= len(finished) < SWEEP_RUNS
    assert sorted(p.relative_to(out) for p in out.glob("*/*")) == finished  # no partial run
    assert json.loads((out / SWEEP_FILE).read_text())["runs"][0] == "abrupt/vanilla"
    assert (out / "report.md").exists()
    _, alive = psutil.wait_procs(jobs, timeout=15)  # the forkserver ends once its driver has
    assert not [p for p in alive if p.status() != psutil.STATUS_ZOMBIE]
    return argv, finished


def test_ctrl_c_stops_a_sweep_keeps_its_finished_runs_and_a_rerun_continues(tmp_path):
    argv, finished = stopped_sweep(tmp_path, signal.SIGINT)
    again = run_simloop(argv, tmp_path / "cache")
    assert again.returncode == 0, again.stderr
    from_cache = [line for line in again.stderr.splitlines() if "from the cache" in line]
    assert len(from_cache) == len(finished)
    assert len(list((tmp_path / "stress").glob("*/*/metrics.json"))) == SWEEP_RUNS


def test_sigterm_to_the_process_group_stops_a_sweep_as_ctrl_c_does(tmp_path):
    stopped_sweep(tmp_path, signal.SIGTERM)


@RAY
def test_sigterm_stops_a_sweep_on_ray_as_ctrl_c_does(tmp_path):
    """``ray.init`` puts in a SIGTERM handler of its own (and its core worker one that prints
    a C stack and aborts, exit -6): the driver keeps its own."""
    stopped_sweep(tmp_path, signal.SIGTERM, ("--ray", "local"))
