"""On-disk cache of generated data: SampleSets and built SUMO networks, written atomically."""

from __future__ import annotations

import json
import os
from pathlib import Path


def cache_folder() -> Path:
    """Where the cache lives: ``$SIMLOOP_CACHE`` or ``~/.cache/simloop`` (maybe not there yet)."""
    return Path(os.environ.get("SIMLOOP_CACHE") or Path.home() / ".cache" / "simloop")


def cache_root() -> Path:
    """The cache folder (``cache_folder``), created on demand."""
    root = cache_folder()
    root.mkdir(parents=True, exist_ok=True)
    return root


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
