"""The output folder of a command that writes a run (``train``, ``run``, ``demo``, ``stress``,
``experiment``): claimed by one process at a time, never overwritten by accident.

A run folder holds ``RUN_MARKER``, a lock file: the process writing the folder holds an
exclusive ``flock`` on it for as long as it lives (the kernel drops the lock when the process
ends, however it ends, so a killed run leaves no stale lock) and keeps its pid in it.
"""

import contextlib
import errno
import fcntl
import os
import shutil
from pathlib import Path

from dgsm.trainer import CHECKPOINT
from simloop.errors import SimloopError, shown
from simloop.report.common import METRICS_FILE

RUN_MARKER = ".simloop-run"
"""The lock file that makes a folder a simloop run folder."""
PREVIOUS = ".simloop-previous"
"""Where ``--overwrite`` keeps the earlier run until the new one is complete."""
EARLIER_RUN_FILES = (METRICS_FILE, CHECKPOINT)
"""Files that mark a run folder written before ``RUN_MARKER`` existed."""


class Claim:
    """A run folder this process holds: ``release`` (or the end of a ``with`` block, or of the
    process) lets another process claim it.

    With ``--overwrite`` the earlier run waits in ``PREVIOUS`` until the job ends: a job that
    finishes removes it, one that fails or is interrupted puts it back in place of what it wrote,
    so the folder holds the old complete run or the new one (a killed job leaves both; the next
    claim sorts them out). A release that finds nothing written beside the marker removes the
    marker and the folders the claim created: a job that failed before writing anything leaves
    the disk as it found it."""

    def __init__(self, out: Path, descriptor: int, created: Path | None, kept: bool) -> None:
        self.out, self._created, self._kept = out, created, kept
        self._descriptor: int | None = descriptor

    def release(self, finished: bool = True) -> None:
        """Let the folder go; ``finished``: the job ended normally (see the class)."""
        if self._descriptor is None:
            return
        previous = self.out / PREVIOUS
        with contextlib.suppress(OSError):  # best effort: never hides the job's own error
            if finished:
                _remove(previous)
            elif self._kept:
                for entry in _entries(self.out):
                    _remove(entry)
                for entry in list(previous.iterdir()):
                    os.rename(entry, self.out / entry.name)
                previous.rmdir()
        os.close(self._descriptor)
        self._descriptor = None
        with contextlib.suppress(OSError):
            if [entry.name for entry in self.out.iterdir()] != [RUN_MARKER]:
                return
            (self.out / RUN_MARKER).unlink()
            folder = self.out
            while self._created is not None:
                folder.rmdir()
                if folder == self._created:
                    break
                folder = folder.parent

    def __enter__(self) -> "Claim":
        return self

    def __exit__(self, exc_type: type | None, *exc_info: object) -> None:
        self.release(finished=exc_type is None)


def _entries(out: Path) -> list[Path]:
    """What a run wrote into ``out``: everything but the marker and the kept earlier run."""
    return [entry for entry in out.iterdir() if entry.name not in (RUN_MARKER, PREVIOUS)]


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def claim_output(out: Path, *, overwrite: bool = False, resume: bool | None = None) -> Claim:
    """Make ``out`` this process's run folder, or raise a one-line SimloopError.

    A new or empty folder is claimed as it is. A run folder (``RUN_MARKER`` or an earlier run's
    files) is replaced with ``overwrite`` (see Claim), continued with ``resume`` (None: the command
    cannot resume) and refused otherwise; a folder with other files in it is always refused, and
    so is a run folder that another live process holds.
    """
    if out.exists() and not out.is_dir():
        raise SimloopError(f"--out {shown(out)}: exists and is not a folder")
    created = next((p for p in reversed((out, *out.parents)) if not p.exists()), None)
    out.mkdir(parents=True, exist_ok=True)
    entries = _entries(out) + [out / PREVIOUS] * (out / PREVIOUS).exists()
    is_run = (out / RUN_MARKER).exists() or any((out / n).exists() for n in EARLIER_RUN_FILES)
    if entries and not is_run:
        raise SimloopError(
            f"--out {shown(out)}: is not empty and not a simloop run folder; choose a new or "
            f"empty folder"
        )
    descriptor = os.open(out / RUN_MARKER, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        holder = os.read(descriptor, 32).decode("ascii", "replace").strip() or "?"
        os.close(descriptor)
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
            raise SimloopError(
                f"--out {shown(out)}: another simloop process (pid {holder}) is writing to it; "
                f"wait for it or choose another folder"
            ) from None
        raise
    if entries and not resume:
        if not overwrite:
            os.close(descriptor)
            raise SimloopError(
                f"--out {shown(out)}: holds an earlier run; pass --overwrite to replace it"
                + (", --resume to continue it," if resume is not None else "")
                + " or choose another folder"
            )
        previous = out / PREVIOUS
        if previous.exists():  # a killed overwrite: the earlier complete run is still kept
            for entry in _entries(out):
                _remove(entry)
        else:
            previous.mkdir()
            for entry in entries:
                os.rename(entry, previous / entry.name)
    os.ftruncate(descriptor, 0)
    os.pwrite(descriptor, f"{os.getpid()}\n".encode("ascii"), 0)
    return Claim(out, descriptor, created, kept=bool(entries) and overwrite and not resume)
