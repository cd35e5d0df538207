"""Simulator faults through the real command: a SUMO worker that stops answering (SIGSTOP) is
killed after --sim-timeout, restarted and counted; the run goes on and ends normally."""

import json
import signal
import time

import psutil

from tests.command import start_simloop, sumo_workers


def test_a_stopped_sumo_worker_is_killed_after_the_timeout_restarted_and_counted(tmp_path):
    out = tmp_path / "run"
    args = ["run", "--stream", "sumo:merge", "--seconds-per-scenario", "120"]
    args += ["--predictor", "cv"]  # the simulator's fault, not the learner, is under test
    log = tmp_path / "stderr.txt"
    process = start_simloop(
        [*args, "--sim-timeout", "3", "--out", str(out)], tmp_path / "cache", stderr=log.open("w")
    )
    try:
        deadline = time.monotonic() + 300
        while not (workers := sumo_workers(process.pid)):
            assert process.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.05)
        stopped = workers[0]
        stopped.send_signal(signal.SIGSTOP)
        assert process.wait(timeout=600) == 0, log.read_text()
    finally:
        process.kill()
        process.wait()
    assert not psutil.pid_exists(stopped.pid) or stopped.status() == psutil.STATUS_ZOMBIE
    assert "SUMO worker gave no answer within 3.0 s" in log.read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["faults"]["simulator_restarts"] >= 1
    assert metrics["sim_seconds"] == 120
