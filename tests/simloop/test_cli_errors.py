"""Bad input through the whole command line: one line on stderr naming what and where, exit
status 2, no traceback and nothing half-written (the README's promise).

Not covered: a bad metrics.json. No `simloop` command reads one (``report.load_metrics`` is
used by bench/accuracy.py only; tests/simloop/test_report.py checks its ``path:line``
message); a broken ``--init-from`` checkpoint stands in as the bad file a command reads.
"""

from __future__ import annotations

import errno
import json
from collections.abc import Callable
from pathlib import Path

import pytest

from scenarios import spec as spec_module
from simloop.cli import main
from simloop.errors import os_error_line
from tests.scenarios import fake_source
from tests.scenarios.interaction_fixtures import read_lines, rewrite_line, write_v10

FT = "DR_USA_Roundabout_FT"

Case = Callable[[Path, Path], tuple[list[str], list[str]]]
"""(tmp_path, out folder) -> (argv, fragments stderr must hold)."""


@pytest.fixture(autouse=True)
def fake(monkeypatch, tmp_path):
    monkeypatch.setitem(spec_module.SOURCES, "fake", "tests.scenarios.fake_source")
    monkeypatch.setenv("SIMLOOP_CACHE", str(tmp_path / "cache"))


def bad_csv_cell(tmp_path: Path, out: Path) -> tuple[list[str], list[str]]:
    """An INTERACTION v1.0 vehicle file whose line 5 has x = abc."""
    write_v10(tmp_path / "interaction", FT, n_recordings=1)
    path = tmp_path / "interaction" / "recorded_trackfiles" / FT / "vehicle_tracks_000.csv"
    header = read_lines(path)[0].split(",")
    fields = read_lines(path)[4].split(",")
    fields[header.index("x")] = "abc"
    rewrite_line(path, 5, ",".join(fields))
    argv = [
        "generate",
        f"interaction:{FT}",
        "--interaction-root",
        str(tmp_path / "interaction"),
        "--out",
        str(out / "x.npz"),
        "--quiet",
    ]
    return argv, [f"{path}:5: column 'x' value 'abc' is not a number"]


def bad_toml(tmp_path: Path, out: Path) -> tuple[list[str], list[str]]:
    """A stream file (the only TOML the CLI reads) with an unterminated string on line 2.

    scenarios/stream.py words the place as tomllib does, ``path: ... (at line 2, column 19)``,
    not ``path:2:``; the test asks for the file and the line, not the form.
    """
    path = tmp_path / "stream.toml"
    path.write_text('[[scenario]]\nspec = "fake:lanes\n')
    argv = ["generate", str(path), "--out", str(out / "x.npz"), "--quiet"]
    return argv, [f"{path}: ", "line 2"]


def bad_init_from(tmp_path: Path, out: Path) -> tuple[list[str], list[str]]:
    """``train --init-from`` a file that is no checkpoint."""
    path = tmp_path / "garbage.pt"
    path.write_bytes(b"not a checkpoint")
    argv = [
        "train",
        "--stream",
        "fake:lanes",
        "--init-from",
        str(path),
        "--out",
        str(out / "run"),
        "--quiet",
    ]
    return argv, [f"--init-from {path}: not a checkpoint"]


def bad_option_type(tmp_path: Path, out: Path) -> tuple[list[str], list[str]]:
    """An argparse type error: --samples abc."""
    argv = ["generate", "fake:lanes", "--samples", "abc", "--out", str(out / "x.npz")]
    return argv, ["simloop generate: error: ", "--samples", "'abc' is not an integer"]


def bad_option_value(tmp_path: Path, out: Path) -> tuple[list[str], list[str]]:
    """A value the command refuses after parsing: --lr -1."""
    argv = ["train", "--stream", "fake:lanes", "--lr", "-1", "--out", str(out / "run")]
    return argv, ["--lr -1.0: must be positive"]


def unknown_option(tmp_path: Path, out: Path) -> tuple[list[str], list[str]]:
    """An option no command has."""
    argv = ["generate", "fake:lanes", "--out", str(out / "x.npz"), "--bogus"]
    return argv, ["unrecognized arguments: --bogus"]


def samples_beyond_the_bound(tmp_path: Path, out: Path) -> tuple[list[str], list[str]]:
    """--samples above WindowConfig.MAX_SAMPLES_PER_SCENARIO: refused before any work."""
    argv = ["generate", "fake:lanes", "--samples", str(10**12), "--out", str(out / "x.npz")]
    return argv, ["--samples", "1000000000000 is above the bound of 1,000,000 per scenario"]


def variants_beyond_the_bound(tmp_path: Path, out: Path) -> tuple[list[str], list[str]]:
    """--scenarios above scenarios.stream.MAX_ENDLESS_VARIANTS."""
    argv = ["generate", "fake:lanes", "--endless", "random", "--scenarios", "10001"]
    return [*argv, "--out", str(out / "x.npz")], ["--scenarios", "10001 is above the bound"]


def bad_sim_timeout(tmp_path: Path, out: Path) -> tuple[list[str], list[str]]:
    """--sim-timeout that is no positive number of seconds."""
    argv = ["run", "--stream", "fake:lanes", "--sim-timeout", "-3", "--out", str(out / "run")]
    return argv, ["--sim-timeout", "-3 must be a positive number of seconds"]


def train_into_a_folder_of_other_files(tmp_path: Path, out: Path) -> tuple[list[str], list[str]]:
    """``train --out`` a folder that holds a user's files (left as they are)."""
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    argv = ["train", "--stream", "fake:lanes", "--out", str(tmp_path / "mine"), "--overwrite"]
    return argv, ["is not empty and not a simloop run folder"]


def missing_option(tmp_path: Path, out: Path) -> tuple[list[str], list[str]]:
    """A required option left out, on a nested subcommand's parser too."""
    return ["data", "inspect"], ["simloop data inspect: error: ", "SPEC|FILE"]


@pytest.mark.parametrize(
    "case",
    [
        bad_csv_cell,
        bad_toml,
        bad_init_from,
        bad_option_type,
        bad_option_value,
        unknown_option,
        samples_beyond_the_bound,
        variants_beyond_the_bound,
        bad_sim_timeout,
        train_into_a_folder_of_other_files,
        missing_option,
    ],
    ids=lambda case: case.__name__,
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, case: Case):
    out = tmp_path / "out"
    out.mkdir()
    argv, fragments = case(tmp_path, out)
    try:
        status = main(argv)
    except SystemExit as exc:  # argparse exits; `simloop` then exits with this status
        status = exc.code
    captured = capsys.readouterr()
    assert status == 2, captured.err
    err = captured.err
    assert err.endswith("\n") and err.count("\n") == 1 and err.strip(), repr(err)
    assert err.startswith("simloop"), err
    assert "Traceback" not in err and "usage:" not in err, err
    for fragment in fragments:
        assert fragment in err, (fragment, err)
    assert captured.out == ""
    assert list(out.iterdir()) == []
    cache = tmp_path / "cache"
    assert not cache.exists() or [p for p in cache.rglob("*") if p.is_file()] == []


def test_a_simulator_that_never_runs_fails_the_command_with_status_1(tmp_path, capsys, monkeypatch):
    def crash(run):
        raise RuntimeError("the simulator's own failure")

    monkeypatch.setattr(fake_source._Run, "__next__", crash)
    out = tmp_path / "run"
    status = main(["run", "--stream", "fake:lanes", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert status == 1, err
    assert err.splitlines() == [
        "simloop: error: fake:lanes: the simulator failed 6 times in a row and simulated "
        "nothing, last: RuntimeError: the simulator's own failure"
    ]
    assert json.loads((out / "metrics.json").read_text())["faults"]["simulator_restarts"] == 6


def test_an_os_error_line_says_why_even_without_an_errno():
    """A disk error is named in words; one raised with a message only (a library's
    ``OSError("...")``) keeps its message, where the line said just "OSError"."""
    read_only = OSError(errno.EROFS, "Read-only file system", "/c/x")
    line = os_error_line(read_only, {"cache": Path("/c")})
    assert line == "simloop: error: cache /c/x: read-only file system"
    line = os_error_line(OSError("handle is\nclosed"), {})
    assert line == "simloop: error: OSError: handle is closed"
    assert os_error_line(TimeoutError(), {}) == "simloop: error: TimeoutError"
