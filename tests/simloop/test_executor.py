"""Jobs on worker processes: results in job order and the same bytes as a serial run, a job
whose process dies retried and then named, a job's own error raised as a serial run raises it."""

import os
import signal
import socket
import subprocess
import sys
import warnings
from multiprocessing.connection import Connection
from pathlib import Path

import psutil
import pytest
import torch

from dgsm import online
from scenarios.errors import ScenarioError
from simloop.cli import main
from simloop.errors import SimloopError
from simloop.executor import JOB_THREADS, ExecutorConfig, run_jobs
from tests.command import run_simloop
from tests.conftest import RAY


def pid_and_value(value: int) -> tuple[int, int]:
    return os.getpid(), value * value


def dies_once(marker: str) -> str:
    """Kills its own process the first time (no marker yet), answers the second time."""
    path = Path(marker)
    if not path.exists():
        path.write_text("died")
        os.kill(os.getpid(), signal.SIGKILL)
    return path.name


def dies_or_not(dies: bool) -> bool:
    if dies:
        os.kill(os.getpid(), signal.SIGKILL)
    return dies


def warns(text: str) -> str:
    warnings.warn(text, UserWarning, stacklevel=1)
    return text


def bad_input(name: str) -> str:
    if "nosuch" in name:
        raise ScenarioError(f"{name}: no such scenario")
    return name


def fit_threads() -> int:
    """torch's threads while an online run would fit its MDNs (``dgsm.online``)."""
    with online._all_cpu_threads():
        return torch.get_num_threads()


def big_result(size: int) -> bytes:
    """More bytes than a pipe buffers: the worker is still sending when the driver receives."""
    return bytes(size)


def test_a_stop_while_an_outcome_arrives_cancels_every_worker(monkeypatch, capfd):
    """Ctrl-C (or SIGTERM) inside the receive of a job's outcome: the worker that was sending
    it is killed with the others, not left behind to fail on a broken pipe once the driver has
    gone (a traceback after ``simloop: interrupted``)."""
    receive = Connection.recv

    def interrupted(self):
        if monkeypatch_calls:
            raise KeyboardInterrupt
        monkeypatch_calls.append(1)
        return receive(self)

    monkeypatch_calls = []
    monkeypatch.setattr(Connection, "recv", interrupted)
    before = set(psutil.Process().children(recursive=True))
    with pytest.raises(KeyboardInterrupt):
        run_jobs(big_result, [(1 << 22,)] * 3, "abc", ExecutorConfig(2))
    started = [p for p in psutil.Process().children(recursive=True) if p not in before]
    workers = [p for p in started if "multiprocessing" not in " ".join(p.cmdline())]
    _, alive = psutil.wait_procs(workers, 5)
    assert [p.cmdline() for p in alive if p.status() != psutil.STATUS_ZOMBIE] == []
    assert "Traceback" not in capfd.readouterr().err


POOL_AFTER_JOBS = """
import multiprocessing, os
from simloop.executor import JOB_THREADS, ExecutorConfig, run_jobs
from tests.simloop.test_executor import pid_and_value
run_jobs(pid_and_value, [(1,), (2,)], "ab", ExecutorConfig(2))
with multiprocessing.get_context("forkserver").Pool(2) as pool:  # exit: SIGTERM to each worker
    print(pool.map(abs, [-1, -2]))
"""


def test_other_forkserver_processes_of_the_driver_still_stop_on_sigterm(tmp_path):
    """The job workers' forkserver serves every forkserver process of the driver: a Pool's
    workers (stopped with SIGTERM when the pool closes) and the SUMO workers must not inherit
    the job workers' ignored SIGTERM, or closing them waits forever."""
    done = subprocess.run(
        [sys.executable, "-c", POOL_AFTER_JOBS],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
        timeout=120,
        check=False,
    )
    assert done.returncode == 0 and done.stdout == "[1, 2]\n", done.stderr


def test_jobs_run_in_worker_processes_and_come_back_in_job_order():
    results = run_jobs(pid_and_value, [(i,) for i in range(5)], list("abcde"), ExecutorConfig(2))
    assert [value for _, value in results] == [0, 1, 4, 9, 16]
    assert os.getpid() not in {pid for pid, _ in results}
    assert len({pid for pid, _ in results}) <= 2  # two workers, each kept from job to job
    serial = run_jobs(pid_and_value, [(3,)], ["a"], ExecutorConfig(1))
    assert serial == [(os.getpid(), 9)]


def test_a_job_whose_process_dies_is_retried_and_logged(tmp_path):
    logged = []
    jobs = [(str(tmp_path / "one"),), (str(tmp_path / "two"),)]
    results = run_jobs(dies_once, jobs, ["one", "two"], ExecutorConfig(2, retries=1), logged.append)
    assert results == ["one", "two"]
    assert sum("its process died (exit code -9); retry 1" in line for line in logged) == 2
    assert logged[-1] == "    2 of 2 jobs ran again after their process died"


def test_a_job_that_keeps_dying_is_named_after_its_retries_and_the_others_finish():
    with pytest.raises(SimloopError) as error:
        run_jobs(dies_or_not, [(True,), (False,)], ["sumo:merge (seed 3)", "b"], ExecutorConfig(2))
    assert str(error.value) == (
        "1 of 2 jobs failed after 2 retries: sumo:merge (seed 3) (its process died (exit code -9))"
    )


def test_a_jobs_warnings_are_warned_in_the_driver_each_once():
    with pytest.warns(UserWarning) as caught:
        assert run_jobs(warns, [("same",), ("same",), ("other",)], "abc", ExecutorConfig(2))
    assert sorted(str(w.message) for w in caught) == ["other", "same"]


def test_a_jobs_own_error_is_raised_in_the_driver():
    with pytest.raises(ScenarioError, match="highway:nosuch: no such scenario"):
        run_jobs(bad_input, [("ok",), ("highway:nosuch",)], ["a", "b"], ExecutorConfig(2))


GENERATE = ["generate", "highway:merge,highway:roundabout,sumo:roundabout", "--samples", "40"]


def _generated(folder: Path, how: list[str]) -> bytes:
    """GENERATE run as ``how`` says, with a cache of its own: the sample set's bytes."""
    out = folder / "samples.npz"
    done = run_simloop([*GENERATE, *how, "--out", str(out)], folder / "cache")
    assert done.returncode == 0, done.stderr
    assert "done (3 of 3, 0 running)" in done.stderr or how[-1] == "1"  # the pool's log
    return out.read_bytes()


@pytest.fixture
def serial_samples(built_once) -> bytes:
    """GENERATE's sample set on one worker, made once a session."""
    folder = built_once("serial-generate", lambda folder: _generated(folder, ["--workers", "1"]))
    return (folder / "samples.npz").read_bytes()


def test_generate_on_two_workers_writes_the_same_bytes_as_serially(tmp_path, serial_samples):
    assert _generated(tmp_path, ["--workers", "2"]) == serial_samples


@RAY
def test_generate_on_ray_writes_the_same_bytes_as_serially(tmp_path, serial_samples):
    assert _generated(tmp_path, ["--ray", "local"]) == serial_samples


def test_a_jobs_mdn_fits_keep_the_jobs_one_thread_serially_and_on_workers(monkeypatch):
    """A sweep fills the cores with jobs: a job that fitted on every core would run N x the
    cores' threads at once; serially the same count keeps the same bytes."""
    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    assert fit_threads() == max(torch.get_num_threads(), 4)  # a lone online run: every core
    for workers in (1, 2):
        results = run_jobs(fit_threads, [(), ()], ["a", "b"], ExecutorConfig(workers))
        assert results == [JOB_THREADS, JOB_THREADS], workers


def test_workers_and_retries_are_checked():
    with pytest.raises(SimloopError, match="--workers 0: must be at least 1"):
        ExecutorConfig(0)
    with pytest.raises(SimloopError, match="--retries -1: must be at least 0"):
        ExecutorConfig(2, retries=-1)
    assert ExecutorConfig().processes == (os.cpu_count() or 1)


@RAY
def test_ray_tasks_come_back_in_job_order_and_a_killed_worker_is_retried(tmp_path, local_ray):
    cfg = ExecutorConfig(2, retries=1, ray="local")
    results = run_jobs(pid_and_value, [(i,) for i in range(5)], list("abcde"), cfg)
    assert [value for _, value in results] == [0, 1, 4, 9, 16]
    assert os.getpid() not in {pid for pid, _ in results}
    logged = []
    jobs = [(str(tmp_path / "one"),), (str(tmp_path / "two"),)]
    assert run_jobs(dies_once, jobs, ["one", "two"], cfg, logged.append) == ["one", "two"]
    assert sum("its Ray worker died (WorkerCrashedError); retry 1" in line for line in logged) == 2
    with pytest.raises(SimloopError, match=r"^1 of 2 jobs failed after 1 retries: x \(its Ray"):
        run_jobs(dies_or_not, [(True,), (False,)], ["x", "y"], cfg)
    with pytest.raises(ScenarioError, match="highway:nosuch: no such scenario"):
        run_jobs(bad_input, [("ok",), ("highway:nosuch",)], ["a", "b"], cfg)


def test_ray_without_the_package_is_one_line_naming_the_extra(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    out = tmp_path / "g.npz"
    assert main(["generate", "highway:merge", "--ray", "local", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err == (
        "simloop: error: --ray: Ray is not installed; install it with pip install -e '.[ray]'\n"
    )
    assert not out.exists()


@RAY
def test_ray_auto_without_a_cluster_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    out = tmp_path / "stress"
    argv = ["stress", "--stream", "highway:merge", "--ray", "auto", "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("simloop: error: --ray auto: cannot reach")
    assert not out.exists()


@RAY
def test_generate_joins_a_running_ray_cluster_with_ray_auto_and_by_address(tmp_path):
    """``--ray auto`` and ``--ray ADDRESS`` join the cluster that ``ray start`` runs, and
    ``--ray local`` beside it starts a Ray of its own (not refused as joining with CPUs)."""
    ray_cli = Path(sys.executable).with_name("ray")
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    head = [str(ray_cli), "start", "--head", "--port", str(port), "--num-cpus", "2"]
    started = subprocess.run(
        [*head, "--include-dashboard=false"], capture_output=True, text=True, timeout=120
    )
    assert started.returncode == 0, started.stderr
    try:
        outputs = []
        ways = (["--ray", "auto"], ["--ray", f"127.0.0.1:{port}"], ["--ray", "local"])
        for how in (["--workers", "1"], *ways):
            out = tmp_path / f"{len(outputs)}.npz"
            argv = ["generate", "highway:merge,highway:roundabout", "--samples", "20", *how]
            done = run_simloop([*argv, "--out", str(out)], tmp_path / f"cache{len(outputs)}")
            assert done.returncode == 0, done.stderr
            outputs.append(out.read_bytes())
        assert outputs[1:] == [outputs[0]] * 3
    finally:
        subprocess.run([str(ray_cli), "stop", "--force"], capture_output=True, timeout=120)
