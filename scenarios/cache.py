"""On-disk cache of generated data: SampleSets and built SUMO networks, written atomically."""

from __future__ import annotations

import atexit
import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path

from scenarios.errors import os_reason, shown


def cache_folder() -> Path:
    """Where the cache lives: ``$SIMLOOP_CACHE`` or ``~/.cache/simloop`` (maybe not there yet)."""
    return Path(os.environ.get("SIMLOOP_CACHE") or Path.home() / ".cache" / "simloop")


class CacheWarning(UserWarning):
    """The cache cannot be written; the job goes on without keeping what it builds."""


_scratch: list[Path] = []
"""This process's stand-in cache folder, once one was needed."""


def cache_root() -> Path:
    """The cache folder (``cache_folder``), created on demand; where it cannot be created, a
    CacheWarning and this process's scratch folder (``scratch_root``) instead."""
    root = cache_folder()
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return uncached(exc)
    return root


def scratch_root() -> Path:
    """A temporary folder of this process that stands in for an unwritable cache: what is built
    there is used by this process and removed when it exits."""
    if not _scratch:
        _scratch.append(Path(tempfile.mkdtemp(prefix="simloop-uncached-")))
        atexit.register(shutil.rmtree, _scratch[0], ignore_errors=True)
    return _scratch[0]


def uncached(exc: OSError) -> Path:
    """``scratch_root()``, for what the job builds instead of caching it: the cache could not be
    written because of ``exc``. The first call of a process warns (CacheWarning), naming the
    path in the cache that failed and why."""
    if not _scratch:
        warnings.warn(
            f"cache {shown(os.fsdecode(exc.filename or cache_folder()))}: {os_reason(exc)}; "
            f"going on without caching",
            CacheWarning,
            stacklevel=2,
        )
    return scratch_root()


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename: never half-written. An
    OSError on the temporary file, or naming none (a full disk on write), is raised naming
    ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    # Cleanup touches the temporary only once it exists: on a read-only file system, or with a
    # name too long, even asking whether it exists raises.
    opened = False
    try:
        with open(tmp, "wb") as fh:
            opened = True
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        if exc.filename is None or os.fspath(exc.filename) == os.fspath(tmp):
            exc.filename = os.fspath(path)
        raise
    finally:
        if opened:
            tmp.unlink(missing_ok=True)


def write_json(path: Path, payload: dict) -> None:
    """Write ``payload`` as indented JSON, atomically."""
    write_atomic(Path(path), (json.dumps(payload, indent=2) + "\n").encode())
