"""Sweeps: many independent runs (``stress``, ``experiment``), each a job on the executor whose
result is its run folder's files, written by the driver and cached by the run's key.

A run job is a module-level function ``fn(folder, *args)`` that writes one run into ``folder``;
``folder_job`` runs it in a scratch folder of the worker and returns the files as
``{relative path: bytes}``, so a worker on another machine needs no shared disk. The driver
writes each run's files into its place under ``--out`` as it comes back (a sweep stopped by
Ctrl-C keeps the runs that finished) and into the cache under the run's key: a sweep run again
with the same arguments takes finished runs from there. The key covers the run's arguments and
the code of simloop, dgsm and scenarios, so a changed program runs everything again.
"""

from __future__ import annotations

import functools
import hashlib
import json
import pickle
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any

import torch

from scenarios.cache import cache_root, uncached, write_atomic, write_json
from simloop.executor import ExecutorConfig, Log, run_jobs
from simloop.interrupts import held_interrupts
from simloop.progress import ProgressBar
from simloop.report.common import METRICS_FILE

Files = dict[str, bytes]
SWEEP_FILE = "sweep.json"
"""What a sweep's ``--out`` holds besides its runs: the sweep's key and its runs' folders."""
PACKAGES = ("scenarios", "dgsm", "simloop")


def folder_job(fn: Callable[..., Any], *args: Any) -> Files:
    """Run ``fn(folder, *args)`` in a scratch folder; the files it wrote."""
    scratch = Path(tempfile.mkdtemp(prefix="simloop-run-"))
    try:
        fn(scratch, *args)
        return {
            path.relative_to(scratch).as_posix(): path.read_bytes()
            for path in sorted(scratch.rglob("*"))
            if path.is_file()
        }
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def write_files(folder: Path, files: Mapping[str, bytes]) -> None:
    """Write a run's ``files`` under ``folder``, each atomically and all of them whatever
    Ctrl-C does meanwhile (it is raised after them), so a run is on disk whole or not at all."""
    with held_interrupts() as pressed:
        for name, data in files.items():
            write_atomic(folder / name, data)
    if pressed:
        raise KeyboardInterrupt


@functools.cache
def code_fingerprint() -> str:
    """sha256 over the source files of simloop, dgsm and scenarios."""
    digest = hashlib.sha256()
    root = Path(__file__).resolve().parent.parent
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            digest.update(path.relative_to(root).as_posix().encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def _plain(value: Any) -> Any:
    """``value`` as JSON-able data: dataclasses as dicts, tensors as their digest, paths and
    specs as text."""
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, torch.Tensor):
        data = value.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy()
        return f"{value.dtype}{list(value.shape)}:{hashlib.sha256(data).hexdigest()}"
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    return str(value)


def run_key(description: Any) -> str:
    """The cache key of a run described by ``description`` (configs, specs, seeds, names)."""
    payload = json.dumps([_plain(description), code_fingerprint()], sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:32]


def sweep_key(folder: Path) -> str | None:
    """The key of the sweep ``folder`` holds, or None."""
    try:
        return json.loads((folder / SWEEP_FILE).read_text())["key"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


@dataclass(frozen=True)
class Sweep:
    """Runs ``fn(out / folder, *job)``, one per job; ``descriptions`` say what makes each run
    (its key: module docstring), ``names`` what the log and errors call it."""

    fn: Callable[..., Any]
    jobs: Sequence[tuple]
    names: Sequence[str]
    folders: Sequence[Path]
    descriptions: Sequence[Any]

    @property
    def keys(self) -> list[str]:
        """Each run's cache key."""
        return [run_key([self.fn.__module__, self.fn.__qualname__, d]) for d in self.descriptions]

    @property
    def key(self) -> str:
        """The whole sweep's key: a folder holding it may be continued (``held_by``)."""
        return run_key(self.keys)

    def held_by(self, out: Path) -> bool:
        """``out`` holds this sweep, finished or not: running it again continues it."""
        return sweep_key(out) == self.key

    def finished(self, out: Path) -> dict[Path, dict]:
        """The metrics of each of the sweep's runs on disk under ``out``, in job order."""
        return {
            folder: json.loads((out / folder / METRICS_FILE).read_text())
            for folder in self.folders
            if (out / folder / METRICS_FILE).exists()
        }

    def run(
        self,
        out: Path,
        executor: ExecutorConfig,
        use_cache: bool = True,
        log: Log | None = None,
        progress: ProgressBar | None = None,
    ) -> list[Files]:
        """Every run's files in job order, each written under ``out`` as it comes back; a run
        whose key is cached is not run again."""
        log = log or (lambda message: None)
        keys = self.keys
        folders = [str(folder) for folder in self.folders]
        results: list[Files | None] = [_cached(key) if use_cache else None for key in keys]

        def write(index: int, files: Files) -> None:  # the sweep file with the first run
            if not (out / SWEEP_FILE).exists():
                write_json(out / SWEEP_FILE, {"key": self.key, "runs": folders})
            write_files(out / self.folders[index], files)

        for index, files in enumerate(results):
            if files is not None:
                write(index, files)
                log(f"    {self.names[index]}: finished before, from the cache")
        todo = [i for i, files in enumerate(results) if files is None]

        def arrived(position: int, files: Files) -> None:
            index = todo[position]
            results[index] = files
            if use_cache:  # first: a run on disk is in the cache too
                _store(keys[index], files)
            write(index, files)

        run_jobs(
            folder_job,
            [(self.fn, *self.jobs[i]) for i in todo],
            [self.names[i] for i in todo],
            executor,
            log,
            arrived,
            progress,
        )
        return results  # type: ignore[return-value]


def _cache_path(key: str) -> Path:
    return cache_root() / "runs" / f"{key}.pkl"


def _cached(key: str) -> Files | None:
    try:
        return pickle.loads(_cache_path(key).read_bytes())
    except (OSError, pickle.UnpicklingError, EOFError, ValueError):
        return None


def _store(key: str, files: Files) -> None:
    """Keep a finished run in the cache; an unwritable cache is one warning."""
    try:
        write_atomic(_cache_path(key), pickle.dumps(files))
    except OSError as exc:
        uncached(exc)
