"""The divergence measured in a worker process beside the loop: the same measurement as in the
loop's process, stale answers dropped, a dead worker survived and counted."""

import dataclasses
import os
import signal

import numpy as np
import pytest

from dgsm import divergence as div
from dgsm.memory import DivergenceRequest
from dgsm.online import InlinePlanner
from simloop.divergence_worker import WorkerPlanner

SMALL = div.DivergenceConfig(
    epochs=2, n_mc=16, n_components=2, hidden_sizes=(8,), repeats=2, min_cases=0
)


def request(seed: int, shift: float = 0.0) -> DivergenceRequest:
    """Two scenarios' synthetic cases (the current one shifted by ``shift``)."""
    rng = np.random.default_rng(seed)
    cases = [
        div.DivergenceCases(
            rng.normal(size=(120, SMALL.condition_size)).astype(np.float32) + offset,
            rng.normal(size=(120, SMALL.future_size)).astype(np.float32) + offset,
        )
        for offset in (shift, 0.0)
    ]
    return DivergenceRequest(("current", "past"), tuple(cases), SMALL, seed)


def inline(req: DivergenceRequest):
    planner = InlinePlanner(seed=7)
    planner.submit(req)
    return planner.result()


@pytest.fixture
def worker():
    planner = WorkerPlanner(seed=7)
    yield planner
    planner.close()


def test_the_worker_measures_what_the_loops_process_measures(worker):
    first, second = request(0, shift=2.0), request(1)
    worker.submit(first)
    worker.submit(second)  # the first is no longer wanted: its answer is dropped
    measured = worker.result()
    assert measured == inline(second) and measured != inline(first)
    assert dataclasses.asdict(measured)["weighted_ckld"][0] > 0
    worker.submit(first)  # the same worker, its MDN cache warm, answers a new request
    assert worker.result() == inline(first) and worker.faults == 0


def test_a_worker_that_dies_is_counted_and_its_measurement_made_here(worker):
    worker.submit(request(0, shift=2.0))
    assert worker.result() == inline(request(0, shift=2.0))
    os.kill(worker.worker_pid(), signal.SIGKILL)
    worker.submit(request(1))  # sent to a dead worker (or lost with it)
    assert worker.result() == inline(request(1)) and worker.faults == 1
    worker.submit(request(2))  # a new worker takes the next request
    assert worker.result() == inline(request(2)) and worker.faults == 1


def test_a_warm_fits_warnings_come_with_the_next_measurement_not_on_stderr(worker, capfd):
    strict = dataclasses.replace(SMALL, min_cases=200)  # 120 cases each: unreliable
    req = dataclasses.replace(request(0, shift=2.0), config=strict)
    worker.warm("past", req.case_sets[1], strict)
    worker.submit(req)
    measured = worker.result()
    assert measured.warnings == [
        "divergence of past: 120 cases < min_cases=200; its CKLD is unreliable (paper, Appendix B)",
        "divergence of current: 120 cases < min_cases=200; its CKLD is unreliable (paper, "
        "Appendix B)",
    ]
    assert not measured.reliable and measured.weighted_ckld == inline(req).weighted_ckld
    assert capfd.readouterr().err == ""
