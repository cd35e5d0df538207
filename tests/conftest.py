"""Test-wide settings: one torch thread, so timings and results do not depend on how busy the
two cores are (simulator worker processes run beside the tests)."""

import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from filelock import FileLock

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
