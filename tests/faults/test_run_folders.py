"""A run's --out folder through the real command: an earlier run is never overwritten without
--overwrite, --overwrite leaves nothing of it behind, a folder of other files is never touched,
and two processes never write one run folder at once (a killed one leaves no stale lock)."""

import json
import signal
import subprocess
import sys

import pytest

from simloop.outfolder import RUN_MARKER
from tests.command import run_simloop
from tests.faults.test_paths_and_signals import one_error_line
from tests.scenarios.interaction_fixtures import FixtureSpec, read_lines, rewrite_line, write_v10

TRAIN = ["train", "--stream", "highway:merge", "--samples", "30", "--epochs", "1", "--quiet"]
FT = "DR_USA_Roundabout_FT"
HOLD = (
    "import sys, time; from pathlib import Path; from simloop.outfolder import claim_output; "
    "claim_output(Path(sys.argv[1])); print('claimed', flush=True); time.sleep(600)"
)


def holder(out) -> subprocess.Popen:
    """Another process that claims ``out`` as its run folder and keeps it until killed."""
    process = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE, text=True
    )
    assert process.stdout.readline() == "claimed\n"
    return process


@pytest.fixture(scope="module")
def earlier_run(tmp_path_factory):
    """A finished ``train`` run folder, and the cache it generated its data into."""
    root = tmp_path_factory.mktemp("earlier")
    done = run_simloop([*TRAIN, "--out", str(root / "run")], root / "cache")
    assert done.returncode == 0, done.stderr
    return root / "run", root / "cache"


def copied(run, copy):
    """A copy of the run folder ``run`` at ``copy`` (its files, not its lock)."""
    copy.mkdir()
    for name, data in snapshot(run).items():
        (copy / name).write_bytes(data)
    return copy


def snapshot(folder) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.name != RUN_MARKER}


@pytest.mark.parametrize("command", [TRAIN, ["run", "--stream", "highway:merge", "--quiet"]])
def test_an_earlier_run_is_refused_and_left_as_it_was(earlier_run, tmp_path, command):
    run, cache = earlier_run
    before = snapshot(run)
    line = one_error_line(run_simloop([*command, "--out", str(run)], cache))
    assert line.startswith(f"simloop: error: --out {run}: holds an earlier run; pass --overwrite")
    assert ("--resume" in line) == (command[0] == "train")
    assert snapshot(run) == before


def test_overwrite_replaces_the_earlier_run_entirely(earlier_run, tmp_path):
    run, cache = earlier_run
    copy = copied(run, tmp_path / "run")
    (copy / RUN_MARKER).touch()
    (copy / "stale_plot.png").write_bytes(b"from an earlier run")
    done = run_simloop([*TRAIN, "--out", str(copy), "--overwrite"], cache)
    assert done.returncode == 0, done.stderr
    assert sorted(snapshot(copy)) == sorted(snapshot(run))
    metrics = [json.loads((folder / "metrics.json").read_text()) for folder in (copy, run)]
    assert metrics[0]["ade"] == metrics[1]["ade"]  # the same command and seed: the same run


def test_a_folder_of_other_files_is_never_touched(tmp_path):
    out = tmp_path / "papers"
    out.mkdir()
    (out / "thesis.tex").write_text("months of work")
    for extra in ([], ["--overwrite"]):
        line = one_error_line(run_simloop([*TRAIN, "--out", str(out), *extra], tmp_path / "c"))
        assert line == (
            f"simloop: error: --out {out}: is not empty and not a simloop run folder; choose a "
            f"new or empty folder"
        )
    assert sorted(p.name for p in out.iterdir()) == ["thesis.tex"]


def test_a_run_folder_another_process_writes_is_refused_until_it_ends(tmp_path):
    out = tmp_path / "run"
    other = holder(out)
    try:
        for extra in ([], ["--overwrite"]):
            line = one_error_line(run_simloop([*TRAIN, "--out", str(out), *extra], tmp_path / "c"))
            assert line == (
                f"simloop: error: --out {out}: another simloop process (pid {other.pid}) is "
                f"writing to it; wait for it or choose another folder"
            )
    finally:
        other.send_signal(signal.SIGKILL)
        other.wait()
    assert [p.name for p in out.iterdir()] == [RUN_MARKER]
    done = run_simloop([*TRAIN, "--out", str(out)], tmp_path / "c")
    assert done.returncode == 0, done.stderr
    assert (out / RUN_MARKER).read_text() != f"{other.pid}\n"


def bad_interaction_train(tmp_path) -> tuple[list[str], object]:
    """``train`` arguments over an INTERACTION recording whose line 51 has x = oops (an error
    only found once the job has claimed its folder), and that file."""
    root = tmp_path / "interaction"
    write_v10(root, FT, n_recordings=1, spec=FixtureSpec(track_frames=300))
    tracks = root / "recorded_trackfiles" / FT / "vehicle_tracks_000.csv"
    header, row = read_lines(tracks)[0].split(","), read_lines(tracks)[50].split(",")
    row[header.index("x")] = "oops"
    rewrite_line(tracks, 51, ",".join(row))
    return ["train", "--stream", f"interaction:{FT}", "--interaction-root", str(root)], tracks


def test_a_job_that_fails_before_writing_leaves_no_folder(tmp_path):
    args, tracks = bad_interaction_train(tmp_path)
    out = tmp_path / "new" / "run"
    line = one_error_line(run_simloop([*args, "--out", str(out), "--quiet"], tmp_path / "c"))
    assert line == f"simloop: error: {tracks}:51: column 'x' value 'oops' is not a number"
    assert not (tmp_path / "new").exists()


def test_an_overwrite_that_fails_puts_the_earlier_run_back(earlier_run, tmp_path):
    run, cache = earlier_run
    copy = copied(run, tmp_path / "run")
    args, _ = bad_interaction_train(tmp_path)
    done = run_simloop([*args, "--out", str(copy), "--overwrite", "--quiet"], cache)
    assert "column 'x' value 'oops' is not a number" in one_error_line(done)
    assert snapshot(copy) == snapshot(run)
    assert sorted(p.name for p in copy.iterdir()) == sorted([*snapshot(run), RUN_MARKER])
