"""Faults a user meets on inputs, outputs and the cache, and Ctrl-C at any moment, through the
real command: each gives one line on stderr naming what, which path and why, exit status 2
(128 + the signal's number for Ctrl-C, SIGTERM and SIGHUP), no traceback, and nothing
half-written.

A full or read-only disk is a small tmpfs mounted for the test: that needs root (chmod does not
stop root); elsewhere those cases are skipped with the reason."""

import contextlib
import fcntl
import json
import os
import pty
import select
import signal
import subprocess
import sys
import termios
import time
from pathlib import Path

import pytest
import torch

from dgsm.trainer import CHECKPOINT
from simloop.errors import INTERRUPTED, SHOWN_CHARACTERS, shown
from simloop.interrupts import stop_line
from simloop.outfolder import PREVIOUS, RUN_MARKER
from tests.command import (
    command_env,
    default_stop_signals,
    run_simloop,
    simloop_command,
    start_simloop,
)

GENERATE = ["generate", "highway:merge", "--samples", "20", "--no-cache", "--quiet"]


def one_error_line(done: subprocess.CompletedProcess) -> str:
    """The single stderr line of a command that failed with exit status 2."""
    assert done.returncode == 2, done.stderr
    lines = done.stderr.splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    return lines[0]


@contextlib.contextmanager
def tmpfs(folder: Path, options: str):
    """``folder`` as a fresh 64 KiB tmpfs mounted with ``options``, unmounted afterwards."""
    folder.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"{options},size=64k", "tmpfs", str(folder)],
        capture_output=True,
        check=False,
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=True)


@pytest.mark.parametrize(
    "options, reason", [("rw", "no space left on device"), ("ro", "read-only file system")]
)
def test_a_full_or_read_only_output_disk_is_one_line_and_leaves_nothing(tmp_path, options, reason):
    with tmpfs(tmp_path / "disk", options) as disk:
        out = disk / "windows.npz"
        line = one_error_line(run_simloop([*GENERATE, "--out", str(out)], tmp_path / "cache"))
        assert line == f"simloop: error: output {shown(out)}: {reason}"
        assert list(disk.iterdir()) == []


def test_an_output_name_too_long_for_the_file_system_is_named_shortened(tmp_path):
    out = tmp_path / ("w" * 300 + ".npz")
    line = one_error_line(run_simloop([*GENERATE, "--out", str(out)], tmp_path / "cache"))
    assert line.startswith("simloop: error: output ") and line.endswith(": name too long")
    shown_path = line.removeprefix("simloop: error: output ").removesuffix(": name too long")
    assert len(shown_path) <= SHOWN_CHARACTERS and "..." in shown_path
    assert list(tmp_path.iterdir()) == []


def test_an_output_folder_below_a_file_is_named(tmp_path):
    (tmp_path / "taken").write_text("not a folder")
    out = tmp_path / "taken" / "run"
    args = ["train", "--stream", "highway:merge", "--out", str(out), "--quiet"]
    line = one_error_line(run_simloop(args, tmp_path / "cache"))
    assert line == f"simloop: error: output {shown(out)}: a parent folder is a file"


def test_a_stream_file_that_is_a_folder_or_not_text_is_named(tmp_path):
    folder = tmp_path / "stream.toml"
    folder.mkdir()
    args = ["divergence", "--stream", str(folder), "--quiet"]
    assert one_error_line(run_simloop(args, tmp_path / "cache")) == (
        f"simloop: error: file {shown(folder)}: is a directory"
    )
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"[[scenario]]\nspec = '\xff\xfe'\n")
    args = ["divergence", "--stream", str(binary), "--quiet"]
    assert one_error_line(run_simloop(args, tmp_path / "cache")) == (
        f"simloop: error: {binary}: not UTF-8 text (byte 21)"
    )


@pytest.mark.parametrize(
    "signum, delay",
    [(signal.SIGINT, 0.3), (signal.SIGINT, 8.0), (signal.SIGTERM, 8.0), (signal.SIGHUP, 0.3)],
)
def test_a_stop_signal_during_start_up_or_work_exits_with_one_line(tmp_path, signum, delay):
    """Ctrl-C, SIGTERM and SIGHUP: 0.3 s is inside ``import torch``; 8 s is inside the
    simulation. The status is 128 + the signal's number and the line names the signal."""
    args = ["generate", "highway:merge", "--samples", "100000", "--no-cache", "--quiet"]
    process = start_simloop([*args, "--out", str(tmp_path / "w.npz")], tmp_path / "cache")
    try:
        time.sleep(delay)
        process.send_signal(signum)
        _, stderr = process.communicate(timeout=120)
    finally:
        process.kill()
    assert process.returncode == 128 + signum, stderr
    assert stderr.splitlines() == [stop_line(signum)]
    assert not (tmp_path / "w.npz").exists()


NOHUP = (
    "import signal; signal.signal(signal.SIGHUP, signal.SIG_IGN); "
    "from simloop.interrupts import stop_on_signals; stop_on_signals(); "
    "print(signal.getsignal(signal.SIGHUP) is signal.SIG_IGN, signal.getsignal(signal.SIGTERM))"
)


def test_a_stop_signal_the_caller_ignores_stays_ignored():
    """Under ``nohup`` (SIGHUP ignored) a command still ignores SIGHUP, and stops on SIGTERM."""
    done = subprocess.run([sys.executable, "-c", NOHUP], capture_output=True, text=True)
    ignored, handler = done.stdout.split(maxsplit=1)
    assert done.returncode == 0 and ignored == "True" and "_stop" in handler, done.stderr


def test_the_stop_line_names_the_signal():
    assert stop_line(signal.SIGINT) == INTERRUPTED == "simloop: interrupted"
    assert stop_line(signal.SIGTERM) == "simloop: interrupted by SIGTERM"
    assert stop_line(signal.SIGHUP) == "simloop: interrupted by SIGHUP"


@pytest.mark.parametrize(
    "args, message",
    [
        (["generate", "highway:merge", "--seed", "-1"], "argument --seed: -1 must be at least 0"),
        (["generate", "STREAM_TOML"], "scenario 1: seed must be an integer >= 0, got -1"),
        (
            ["train", "--stream", "highway:merge", "--device", "tpu9"],
            "option device 'tpu9': not a torch device (cpu, cuda or cuda:N)",
        ),
    ],
)
def test_a_negative_seed_or_an_unknown_device_is_refused_up_front(tmp_path, args, message):
    stream = tmp_path / "stream.toml"
    stream.write_text('[[scenario]]\nspec = "highway:merge"\nseed = -1\n')
    out = tmp_path / ("w.npz" if args[0] == "generate" else "run")
    args = [str(stream) if a == "STREAM_TOML" else a for a in args]
    line = one_error_line(run_simloop([*args, "--out", str(out), "--quiet"], tmp_path / "cache"))
    assert message in line
    assert not out.exists()


@pytest.mark.parametrize(
    "signum, second",
    [
        (signal.SIGINT, None),
        (signal.SIGINT, signal.SIGINT),
        (signal.SIGTERM, None),
        (signal.SIGHUP, signal.SIGTERM),
    ],
)
def test_a_stop_signal_during_a_run_once_or_twice_leaves_complete_results(tmp_path, signum, second):
    """The first signal (Ctrl-C, SIGTERM as ``timeout`` or ``docker stop`` send it, SIGHUP of a
    closed terminal) ends the drive; a second one, while the results are being written, does
    not cut them short: metrics, report and a recording that passes ``rrd verify``. The line
    and the status are the first signal's."""
    out = tmp_path / "run"
    args = ["run", "--stream", "highway:merge", "--seconds-per-scenario", "600", "--quiet"]
    process = start_simloop([*args, "--out", str(out)], tmp_path / "cache")
    stopped(process, lambda: recorded(out / "recording.rrd"), signum, second)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] and 0 < metrics["sim_seconds"] < 600
    assert_whole_online_run(out)


def recorded(recording: Path) -> bool:
    """Whether the run writes ``recording`` and has logged a few seconds of traffic to it."""
    return recording.exists() and recording.stat().st_size > 100_000


def stopped(process: subprocess.Popen, ready, signum: int, second: int | None = None) -> None:
    """Once ``ready()`` holds (while ``process`` runs: its stderr shown if it ends first), send
    ``signum`` (and 0.3 s later ``second``); the command must end with 128 + ``signum`` and the
    one line naming it."""
    try:
        deadline = time.monotonic() + 300
        while not ready():
            assert process.poll() is None and time.monotonic() < deadline, process.stderr.read()
            time.sleep(0.05)
        process.send_signal(signum)
        if second is not None:
            time.sleep(0.3)
            process.send_signal(second)
        _, stderr = process.communicate(timeout=300)
    finally:
        process.kill()
    assert process.returncode == 128 + signum, stderr
    assert stderr.splitlines() == [stop_line(signum)]


def assert_whole_online_run(out: Path) -> None:
    """``out`` holds an interrupted online run, whole: its report and a recording that passes
    ``rrd verify``."""
    assert "interrupted" in (out / "report.md").read_text()
    rerun = Path(sys.executable).with_name("rerun")
    verify = subprocess.run(
        [str(rerun), "rrd", "verify", str(out / "recording.rrd")], capture_output=True, text=True
    )
    assert verify.returncode == 0, verify.stderr


def _on_a_terminal() -> None:
    """In the child: a session of its own with the pseudo-terminal on fd 0 as its terminal, the
    stop signals at their defaults."""
    default_stop_signals()
    os.setsid()
    fcntl.ioctl(0, termios.TIOCSCTTY, 0)


def test_a_run_whose_terminal_goes_away_keeps_its_results_and_exits_129(tmp_path):
    """The window or ssh session closed: the kernel sends SIGHUP and every later write to the
    terminal fails (EIO). The run still writes its results (the progress and the stop line are
    lost with the terminal) and exits 129, not 1 with a traceback no one sees."""
    out = tmp_path / "run"
    argv = ["run", "--stream", "highway:merge", "--seconds-per-scenario", "600", "--out", str(out)]
    master, terminal = pty.openpty()
    process = subprocess.Popen(
        [*simloop_command(), *argv],
        stdin=terminal,
        stdout=terminal,
        stderr=terminal,
        env=command_env(tmp_path / "cache"),
        preexec_fn=_on_a_terminal,
    )
    os.close(terminal)
    try:
        shown = b""
        deadline = time.monotonic() + 300
        while not recorded(out / "recording.rrd"):
            assert process.poll() is None and time.monotonic() < deadline, shown
            if select.select([master], [], [], 0.05)[0]:
                shown += os.read(master, 1 << 16)  # a terminal that is read: not blocked
        assert b"highway:merge" in shown  # the progress went to the terminal
        os.close(master)  # the terminal hangs up
        assert process.wait(timeout=300) == 128 + signal.SIGHUP
    finally:
        process.kill()
    assert json.loads((out / "metrics.json").read_text())["interrupted"]
    assert_whole_online_run(out)


def test_sigterm_during_train_keeps_its_checkpoint_and_resume_finishes_it(tmp_path):
    out, cache = tmp_path / "train", tmp_path / "cache"
    argv = ["train", "--stream", "highway:merge,highway:roundabout", "--samples", "100"]
    argv += ["--epochs", "10", "--strategy", "vanilla", "--quiet", "--out", str(out)]
    process = start_simloop(argv, cache)
    stopped(process, (out / CHECKPOINT).exists, signal.SIGTERM)  # in scenario 2's training
    assert not (out / "metrics.json").exists()
    assert torch.load(out / CHECKPOINT, weights_only=False)["done"] == 1
    again = run_simloop([*argv, "--resume"], cache)
    assert again.returncode == 0, again.stderr
    assert len(json.loads((out / "metrics.json").read_text())["ade"]) == 2


def test_sigterm_during_a_demo_over_an_earlier_run_leaves_the_new_run_whole(tmp_path):
    """``--overwrite`` (as ``make demo`` passes it) and SIGTERM mid-drive: the folder holds the
    new run, complete and marked interrupted, and nothing of the earlier one."""
    out = tmp_path / "demo"
    out.mkdir()
    (out / RUN_MARKER).write_text("1\n")
    (out / "metrics.json").write_text('{"earlier": true}')
    (out / "earlier.png").write_bytes(b"png")
    process = start_simloop(["demo", "--out", str(out), "--overwrite", "--quiet"], tmp_path / "c")
    stopped(process, lambda: recorded(out / "recording.rrd"), signal.SIGTERM)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] and metrics["sim_seconds"] > 0
    assert not (out / "earlier.png").exists() and not (out / PREVIOUS).exists()
    assert_whole_online_run(out)


def test_a_disk_that_fills_up_during_a_run_leaves_no_recording_without_its_footer(tmp_path):
    with tmpfs(tmp_path / "disk", "rw") as disk:
        out = disk / "run"
        args = ["run", "--stream", "highway:merge", "--seconds-per-scenario", "30", "--quiet"]
        done = run_simloop([*args, "--out", str(out)], tmp_path / "cache")
        assert done.returncode == 2 and "Traceback" not in done.stderr, done.stderr
        sink_off, incomplete, error = done.stderr.splitlines()
        assert sink_off.startswith("simloop: warning: rerun sink (save) off after ")
        assert incomplete.startswith("simloop: warning: rerun sink: recording.rrd has no footer")
        assert error.startswith("simloop: error: output ") and "no space left" in error
        assert not (out / "recording.rrd").exists() and not (out / "metrics.json").exists()
