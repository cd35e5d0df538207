"""Shard folders: a stream's variants generated one ``.npz`` sample set each, with a manifest.

``generate STREAM --out DIR/`` writes ``DIR/00000-highway-merge.npz``, ... (variant order) and
``DIR/manifest.json``: how the shards were made (stream, seed, windowing, source options) and
per shard its file, spec, seed, resolved parameters, sample counts and sha256. The manifest
lists only shards that are complete on disk and is rewritten (atomically) after each, so a
generation stopped at any point can be continued (``--resume``): a shard whose file is there
with its hash is not built again. Readers take the shards in manifest order and check each
hash.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

from scenarios.cache import write_atomic
from scenarios.errors import ScenarioError, shown
from scenarios.samples import SPLITS, SampleSet
from scenarios.spec import Spec
from scenarios.windows import WindowConfig

MANIFEST = "manifest.json"
SHARDS_FORMAT = 1
"""Version of the manifest's layout."""


def is_shard_folder(path: Path) -> bool:
    """``path`` is a folder with a shard manifest (a text no path can have, such as a stream of
    specs longer than a file name may be, names none)."""
    try:
        return (Path(path) / MANIFEST).is_file()
    except OSError:
        return False


def shard_file(index: int, spec: Spec) -> str:
    """The file name of variant ``index`` of a stream."""
    return f"{index:05d}-{spec.source}-{spec.name}.npz"


def header(
    stream: str, seed: int, endless: str | None, cfg: WindowConfig, options: Mapping[str, str]
) -> dict:
    """What makes a shard folder's shards, as its manifest holds it: continuing one needs the
    same (``differences``)."""
    made = {
        "format": SHARDS_FORMAT,
        "stream": stream,
        "seed": seed,
        "endless": endless,
        "windows": asdict(cfg),
        "options": dict(sorted(options.items())),
    }
    return json.loads(json.dumps(made))


def differences(manifest: Mapping[str, Any], made: Mapping[str, Any]) -> list[str]:
    """The keys of ``header`` in which ``manifest`` differs from ``made``."""
    return [key for key, value in made.items() if manifest.get(key) != value]


def shard_entry(index: int, spec: Spec, seed: int, options, data: bytes) -> dict:
    """The manifest entry of a shard: variant ``index`` (``spec`` for ``seed``), file bytes
    ``data``."""
    samples = SampleSet.from_bytes(data, shard_file(index, spec))
    return {
        "index": index,
        "file": shard_file(index, spec),
        "spec": str(spec),
        "seed": seed,
        "parameters": spec.resolve(seed, options),
        "samples": len(samples),
        "splits": {name: int((samples.sample_split == i).sum()) for i, name in enumerate(SPLITS)},
        "sha256": hashlib.sha256(data).hexdigest(),
    }


def write_manifest(folder: Path, made: dict, shards: Mapping[int, dict], total: int) -> None:
    """The manifest of ``shards`` (index -> entry) of ``total``, atomically."""
    entries = [shards[i] for i in sorted(shards)]
    manifest = made | {
        "variants": total,
        "complete": len(entries) == total,
        "samples": sum(e["samples"] for e in entries),
        "shards": entries,
    }
    write_atomic(folder / MANIFEST, (json.dumps(manifest, indent=1) + "\n").encode())


def read_manifest(folder: Path) -> dict[str, Any]:
    """The manifest of a shard folder; ScenarioError naming it if it is not one."""
    path = Path(folder) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except OSError as exc:
        raise ScenarioError(f"{shown(path)}: cannot read ({exc.strerror})") from None
    except ValueError as exc:
        raise ScenarioError(f"{shown(path)}: not JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != SHARDS_FORMAT:
        raise ScenarioError(
            f"{shown(path)}: not a shard manifest of format {SHARDS_FORMAT}; generate it again"
        )
    return manifest


def intact(folder: Path, entry: Mapping[str, Any]) -> bytes | None:
    """The bytes of a manifest entry's shard if its file is there with its hash, else None."""
    try:
        data = (Path(folder) / entry["file"]).read_bytes()
    except OSError:
        return None
    return data if hashlib.sha256(data).hexdigest() == entry["sha256"] else None


def load_shards(folder: Path) -> list[SampleSet]:
    """Every shard the manifest of ``folder`` lists, in its order, each checked against its
    hash; ScenarioError naming the shard that is missing or changed."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    if not manifest["shards"]:
        raise ScenarioError(f"{shown(folder)}: its manifest lists no finished shard")
    parts = []
    for entry in manifest["shards"]:
        data = intact(folder, entry)
        if data is None:
            raise ScenarioError(
                f"{shown(folder / entry['file'])}: missing or not the shard its manifest "
                f"hashed; generate it again with --resume"
            )
        parts.append(SampleSet.from_bytes(data, str(folder / entry["file"])))
    return parts
