"""Test-wide settings: one torch thread, so timings and results do not depend on how busy the
two cores are (simulator worker processes run beside the tests), and OpenMP threads that sleep
while they wait (``OMP_WAIT_POLICY=PASSIVE``, for this process and every command a test starts,
unless set already): the suite runs two workers and their commands' processes on two cores,
where a waiting thread that spins takes the core another process needs. It changes no result
(the same threads do the same work): measured, the whole suite 10 min 18 s -> 9 min 15 s with
the same order (2-core AMD EPYC, 2026-12-25), and a tour block beside a busy core 50.7 ->
26.7 s. A lone command does not gain (``simloop demo``: loop 85 s spinning, 90 s passive), so
simloop itself leaves the policy to the user."""

import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
from filelock import FileLock

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # read when torch's OpenMP loads
import torch  # noqa: E402

torch.set_num_threads(1)


def pytest_sessionstart(session: pytest.Session) -> None:
    """Print the random order's seed even under ``-q`` (pytest-randomly's header line is not
    shown then): ``--randomly-seed=N`` repeats the order, ``-p no:randomly`` keeps the file's."""
    config = session.config
    seed = getattr(config.option, "randomly_seed", None)
    reporter = config.pluginmanager.get_plugin("terminalreporter")
    if seed is not None and reporter is not None and not hasattr(config, "workerinput"):
        reporter.write_line(f"test order: random, repeat it with --randomly-seed={seed}")


RAY = pytest.mark.xdist_group("ray")
"""Tests that start, join or look for a Ray cluster run one after another on one xdist worker:
``--ray auto`` joins whatever cluster runs on the machine, and a Ray driver dies with its
cluster, so two such tests at once would see, or kill, each other's."""


@pytest.fixture
def local_ray():
    """A local Ray of 2 CPUs without its dashboard for one test, shut down after it."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def built_once(request, tmp_path_factory) -> Callable[[str, Callable[[Path], None]], Path]:
    """``built_once(name, build)``: the folder ``name`` that ``build(folder)`` filled, built by
    the first test of the whole session that asks for it (under a file lock, whichever xdist
    worker it runs on) and reused by every later one. Expensive results that several tests
    compare with (a serial baseline run) are made once; the tests copy what they change."""
    base = tmp_path_factory.getbasetemp()
    root = base.parent if hasattr(request.config, "workerinput") else base
    root = root / "built-once"
    root.mkdir(exist_ok=True)

    def get(name: str, build: Callable[[Path], None]) -> Path:
        folder, done = root / name, root / f"{name}.done"
        with FileLock(str(root / f"{name}.lock")):
            if not done.exists():
                shutil.rmtree(folder, ignore_errors=True)
                folder.mkdir()
                build(folder)
                done.touch()
        return folder

    return get
