"""Shard folders as a user relies on them: ``generate --out DIR`` writes one sample set per
variant and a manifest, the same bytes on one worker, two and Ray; ``--resume`` builds only
what is missing or changed; ``data inspect`` and the learner read the folder like a file."""

import hashlib
import json
import shutil
from pathlib import Path

import pytest

from scenarios import shards
from scenarios.samples import SampleSet
from tests.command import run_simloop
from tests.conftest import RAY

STREAM = ["highway:merge,sumo:roundabout", "--endless", "random", "--scenarios", "3"]
SMALL = ["--samples", "60"]


def generate(tmp_path, out, *extra, cache="c"):
    """``generate`` of STREAM into ``out``, with the cache ``tmp_path / cache``."""
    return run_simloop(["generate", *STREAM, *SMALL, "--out", str(out), *extra], tmp_path / cache)


def _generate_serially(folder: Path) -> None:
    done = generate(folder, folder / "shards", "--workers", "1")
    assert done.returncode == 0, done.stderr
    assert "3 shards (3 built, 0 kept from before)" in done.stdout


@pytest.fixture
def serial_shards(built_once, tmp_path) -> Path:
    """STREAM's shard folder generated on one worker (once a session), copied for this test:
    ``tmp_path / "shards"``, and its cache ``tmp_path / "c"``."""
    shutil.copytree(built_once("serial-shards", _generate_serially), tmp_path, dirs_exist_ok=True)
    return tmp_path / "shards"


def test_a_shard_folder_holds_each_variant_and_its_manifest(serial_shards):
    manifest = json.loads((serial_shards / shards.MANIFEST).read_text())
    assert manifest["complete"] and manifest["variants"] == 3
    files = [entry["file"] for entry in manifest["shards"]]
    assert [name.split("-", 1)[0] for name in files] == ["00000", "00001", "00002"]
    assert sorted(p.name for p in serial_shards.iterdir()) == sorted([*files, shards.MANIFEST])
    for entry in manifest["shards"]:
        data = (serial_shards / entry["file"]).read_bytes()
        assert hashlib.sha256(data).hexdigest() == entry["sha256"]
        samples = SampleSet.from_bytes(data, entry["file"])
        assert len(samples) == entry["samples"] == 60
        assert samples.specs[0].startswith(entry["spec"])
        assert entry["parameters"] and entry["seed"] > 0


def assert_same_shards(tmp_path, serial: Path, how: list[str]) -> None:
    """STREAM generated as ``how`` says, with a cache of its own (the samples are made, not
    read), is the serial shard folder byte for byte."""
    out = tmp_path / how[-1]
    done = generate(tmp_path, out, *how, cache=f"cache-{how[-1]}")
    assert done.returncode == 0, done.stderr
    assert "3 shards (3 built, 0 kept from before)" in done.stdout
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in serial.iterdir())
    for path in serial.iterdir():
        assert (out / path.name).read_bytes() == path.read_bytes(), path.name


def test_a_shard_folder_is_the_same_on_two_workers(tmp_path, serial_shards):
    assert_same_shards(tmp_path, serial_shards, ["--workers", "2"])


@RAY
def test_a_shard_folder_is_the_same_on_ray(tmp_path, serial_shards):
    assert_same_shards(tmp_path, serial_shards, ["--ray", "local"])


def test_resume_builds_only_the_missing_or_changed_shards(tmp_path, serial_shards):
    out = serial_shards
    manifest = json.loads((out / shards.MANIFEST).read_text())
    first, second, third = (out / entry["file"] for entry in manifest["shards"])
    whole = {path.name: path.read_bytes() for path in (first, second, third)}
    again = generate(tmp_path, out)
    assert again.returncode == 2 and "pass --resume to continue them" in again.stderr
    second.unlink()
    third.write_bytes(b"changed")
    resumed = generate(tmp_path, out, "--resume", "--workers", "1")
    assert resumed.returncode == 0, resumed.stderr
    assert "3 shards (2 built, 1 kept from before)" in resumed.stdout
    assert "00000" not in resumed.stderr  # the intact shard was not built again
    assert {path.name: path.read_bytes() for path in (first, second, third)} == whole
    other = run_simloop(
        ["generate", *STREAM, "--samples", "70", "--out", str(out), "--resume"], tmp_path / "c"
    )
    assert other.returncode == 2
    assert other.stderr.strip().endswith(
        "holds shards made with another windows; choose a new folder"
    )


def test_data_inspect_and_train_read_a_shard_folder(tmp_path, serial_shards):
    out = serial_shards
    inspected = run_simloop(["data", "inspect", str(out), "--json"], tmp_path / "c")
    assert inspected.returncode == 0, inspected.stderr
    summary = json.loads(inspected.stdout)
    manifest = json.loads((out / shards.MANIFEST).read_text())
    counts = {}
    for entry in manifest["shards"]:
        counts[entry["spec"]] = counts.get(entry["spec"], 0) + entry["samples"]
    assert summary["samples"] == 180
    assert {s["scenario"]: s["samples"] for s in summary["scenarios"]} == counts
    train = ["train", "--stream", str(out), "--out", str(tmp_path / "run"), "--epochs", "1"]
    trained = run_simloop([*train, "--strategy", "vanilla", "--quiet"], tmp_path / "c")
    assert trained.returncode == 0, trained.stderr
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert len(metrics["scenarios"]) == 3
    (out / json.loads((out / shards.MANIFEST).read_text())["shards"][1]["file"]).unlink()
    broken = run_simloop(["data", "inspect", str(out)], tmp_path / "c")
    assert broken.returncode != 0 and broken.stderr.count("\n") == 1
    assert "00001-" in broken.stderr and "generate it again with --resume" in broken.stderr
