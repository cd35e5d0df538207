"""The data commands as a user runs them: generate, data inspect, scenarios."""

import json

import numpy as np
import pytest

from scenarios import spec as spec_module
from scenarios.samples import SampleSet
from simloop.cli import main

KEYS = {
    "recordings",
    "tracks",
    "frames",
    "samples",
    "obs_frames",
    "fut_frames",
    "agents_per_sample_mean",
    "agents_per_sample_max",
    "seconds",
    "splits",
    "track_breaks",
}


@pytest.fixture(autouse=True)
def fake(monkeypatch, tmp_path):
    monkeypatch.setitem(spec_module.SOURCES, "fake", "tests.scenarios.fake_source")
    monkeypatch.setenv("SIMLOOP_CACHE", str(tmp_path / "cache"))


def test_generate_writes_a_file_and_prints_json(tmp_path, capsys):
    out = tmp_path / "a.npz"
    assert (
        main(
            [
                "generate",
                "fake:lanes,fake:lanes?speed=20",
                "--samples",
                "150",
                "--seed",
                "2",
                "--out",
                str(out),
                "--json",
                "--quiet",
            ]
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out)
    assert KEYS <= set(summary)
    assert summary["samples"] == 300 and summary["obs_frames"] == 20
    assert sum(summary["splits"].values()) == 300
    assert main(["data", "inspect", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["samples"] == 300


@pytest.mark.parametrize("cache", [["--no-cache"], []], ids=["no-cache", "cache"])
@pytest.mark.determinism
def test_same_seed_same_bytes_other_seed_differs(tmp_path, cache):
    """--seed 0 twice gives one file byte for byte, --seed 1 another; through the cache too,
    where the second seed-0 run reads the first's cached set and seed 1 must not."""
    paths = [tmp_path / f"{name}.npz" for name in ("a", "b", "c")]
    for path, seed in zip(paths, (0, 0, 1), strict=True):
        assert (
            main(
                [
                    "generate",
                    "fake:lanes",
                    "--samples",
                    "100",
                    "--seed",
                    str(seed),
                    "--out",
                    str(path),
                    *cache,
                    "--quiet",
                ]
            )
            == 0
        )
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert paths[0].read_bytes() != paths[2].read_bytes()
    seed0, seed1 = SampleSet.load(paths[0]), SampleSet.load(paths[2])
    assert seed0.config["seed"] == 0 and seed1.config["seed"] == 1
    # the traffic itself differs, not only the seed the file records in its metadata
    assert not np.array_equal(seed0.row_xy, seed1.row_xy)
    assert bool(cache) != any((tmp_path / "cache").rglob("*.npz"))


def test_bad_spec_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "x.npz"
    assert main(["generate", "fake:lanes?speed=500", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "speed=500.0 out of range" in err
    assert "Traceback" not in err
    assert not out.exists() and not list(tmp_path.glob(".x.npz*"))


def test_inspect_of_a_missing_or_broken_file(tmp_path, capsys):
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"not a zip")
    assert main(["data", "inspect", str(broken)]) == 2
    assert "broken.npz: not a readable sample set" in capsys.readouterr().err
    assert main(["data", "inspect", str(tmp_path / "none.npz")]) == 2
    assert "none.npz: cannot read" in capsys.readouterr().err


def test_endless_generates_n_variants(tmp_path, capsys):
    out = tmp_path / "e.npz"
    assert (
        main(
            [
                "generate",
                "fake:lanes",
                "--endless",
                "cycle",
                "--scenarios",
                "3",
                "--samples",
                "50",
                "--out",
                str(out),
                "--json",
                "--quiet",
            ]
        )
        == 0
    )
    assert json.loads(capsys.readouterr().out)["samples"] == 150


def test_scenarios_lists_parameters_with_defaults_and_ranges(capsys):
    assert main(["scenarios", "--json"]) == 0
    listing = json.loads(capsys.readouterr().out)
    rate = listing["sources"]["fake"]["lanes"]["params"]["rate"]
    assert rate["default"] == 0.08 and rate["low"] == 0.0 and rate["high"] == 1.0
    every = [defs for by_name in listing["sources"].values() for defs in by_name.values()]
    assert len(every) >= 10  # fake, highway and sumo scenarios (INTERACTION needs its root)
    for defs in every:  # the stream's own parameter, on every scenario of every source
        mirror = defs["params"]["mirror"]
        assert (mirror["default"], mirror["low"], mirror["high"]) == (0, 0, 1)


def test_a_stream_longer_than_a_file_name_is_read_as_specs(tmp_path, capsys):
    """A stream is a path only when it names one: a spec list longer than the 255 characters
    a file name may have is parsed as specs, by data inspect and by train."""
    stream = ",".join(f"fake:lanes?speed={20 + i}.000&rate=0.100" for i in range(8))
    assert len(stream) > 255
    assert main(["data", "inspect", stream, "--samples", "10", "--json", "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out)["recordings"] == 8
    argv = ["train", "--stream", stream, "--samples", "80", "--epochs", "1", "--quiet"]
    assert main([*argv, "--batch-size", "16", "--out", str(tmp_path / "run")]) == 0
    assert len(json.loads((tmp_path / "run" / "metrics.json").read_text())["ade"]) == 8
    assert main(["divergence", "--stream", stream + ",nosuch:merge", "--quiet"]) == 2
    assert "unknown source 'nosuch'" in capsys.readouterr().err
