"""The real ``simloop`` command, for tests that run it as a user does (a subprocess)."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import psutil

from simloop.interrupts import STOP_SIGNALS


def simloop_command() -> list[str]:
    """The installed ``simloop`` script beside this interpreter, else ``python -m``."""
    script = Path(sys.executable).with_name("simloop")
    return [str(script)] if script.exists() else [sys.executable, "-m", "simloop.entry"]


def command_env(cache: Path) -> dict[str, str]:
    """This process's environment with the cache at ``cache`` and no display."""
    return os.environ | {"SIMLOOP_CACHE": str(cache), "SDL_VIDEODRIVER": "dummy"}


def run_simloop(
    args: list[str], cache: Path, timeout: float = 600, env: dict[str, object] | None = None
) -> subprocess.CompletedProcess:
    """``simloop ARGS`` to completion, text output captured; ``env``: variables to set."""
    extra = {name: str(value) for name, value in (env or {}).items()}
    return subprocess.run(
        [*simloop_command(), *args],
        capture_output=True,
        text=True,
        env=command_env(cache) | extra,
        timeout=timeout,
        check=False,
    )


def start_simloop(args: list[str], cache: Path, **popen: object) -> subprocess.Popen:
    """``simloop ARGS`` started, not awaited (stdout and stderr as ``popen`` says, default
    discarded and captured), with the stop signals at their defaults as at a terminal: a
    background job (CI) ignores SIGINT, one under ``nohup`` SIGHUP, and children inherit that."""
    options = {"stdout": subprocess.DEVNULL, "stderr": subprocess.PIPE, "text": True} | popen
    return subprocess.Popen(
        [*simloop_command(), *args],
        env=command_env(cache),
        preexec_fn=default_stop_signals,
        **options,
    )


def default_stop_signals() -> None:
    for signum in STOP_SIGNALS:
        signal.signal(signum, signal.SIG_DFL)


def sumo_workers(pid: int) -> list[psutil.Process]:
    """The SUMO worker processes below process ``pid``: the forkserver's children."""
    workers = []
    for process in psutil.Process(pid).children(recursive=True):
        try:
            if "forkserver" in " ".join(process.parent().cmdline()):
                workers.append(process)
        except (psutil.NoSuchProcess, AttributeError):
            continue
    return workers


def run_script(script: Path, cache: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python SCRIPT`` to completion in the script's folder, as a user runs one (the cache at
    ``cache``, no display), text output captured."""
    return subprocess.run(
        [sys.executable, str(script)],
        capture_output=True,
        text=True,
        cwd=script.parent,
        env=command_env(cache),
        timeout=timeout,
        check=False,
    )
