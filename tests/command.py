"""The real ``simloop`` command, for tests that run it as a user does (a subprocess)."""

import os
import subprocess
import sys
from pathlib import Path


def simloop_command() -> list[str]:
    """The installed ``simloop`` script beside this interpreter, else ``python -m``."""
    script = Path(sys.executable).with_name("simloop")
    return [str(script)] if script.exists() else [sys.executable, "-m", "simloop.entry"]


def command_env(cache: Path) -> dict[str, str]:
    """This process's environment with the cache at ``cache`` and no display."""
    return os.environ | {"SIMLOOP_CACHE": str(cache), "SDL_VIDEODRIVER": "dummy"}


def run_simloop(args: list[str], cache: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    """``simloop ARGS`` to completion, text output captured."""
    return subprocess.run(
        [*simloop_command(), *args],
        capture_output=True,
        text=True,
        env=command_env(cache),
        timeout=timeout,
        check=False,
    )
