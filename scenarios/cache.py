"""On-disk cache of generated data: SampleSets and built SUMO networks, written atomically."""

from __future__ import annotations

import json
import os
from pathlib import Path


def cache_root() -> Path:
    """The cache folder: ``$SIMLOOP_CACHE`` or ``~/.cache/simloop`` (created on demand)."""
    root = Path(os.environ.get("SIMLOOP_CACHE") or Path.home() / ".cache" / "simloop")
    root.mkdir(parents=True, exist_ok=True)
    return root


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename: never half-written."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_json(path: Path, payload: dict) -> None:
    """Write ``payload`` as indented JSON, atomically."""
    write_atomic(Path(path), (json.dumps(payload, indent=2) + "\n").encode())
