"""Fault sweep: bad input, hostile paths, broken files and caches, signals and a hung simulator,
each through the real ``simloop`` command in a subprocess (``python -m bench faults``).

Every case says what a user is promised: the exit status (2 bad input, 1 a simulator that keeps
failing, 128 + the signal's number for Ctrl-C, SIGTERM and SIGHUP, 0 a fault survived), what
stderr holds (one ``simloop: error:`` line, one ``simloop: warning:`` line, or the one line
``simloop: interrupted`` naming the signal), the files that must not exist afterwards and the
files that must be left as they were. A case counts as

- ``hang``: it ran past its time limit (then it was killed);
- ``traceback``: stderr shows a Python traceback;
- ``wrong_exit``: another exit status;
- ``lost``: a file it must leave alone changed or went away;
- ``half_written``: a file it must not leave exists, or a temporary (``.NAME.PID.tmp``) remains;
- ``unclear``: none of the above, but stderr is not the promised line;
- ``clean``: none of these.

Cases that need a tmpfs mount (a full or read-only disk) are skipped, and listed, where the
machine does not allow one.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dgsm.trainer import CHECKPOINT
from scenarios.windows import WindowConfig, make_samples
from simloop.interrupts import stop_line
from simloop.outfolder import PREVIOUS, RUN_MARKER
from simloop.report.common import METRICS_FILE
from simloop.sweep import SWEEP_FILE
from tests.command import command_env, simloop_command, start_simloop, sumo_workers
from tests.scenarios.interaction_fixtures import FixtureSpec, read_lines, rewrite_line, write_v10
from tests.scenarios.synthetic import lane_traffic

OUTCOMES = ("clean", "traceback", "wrong_exit", "half_written", "lost", "hang", "unclear")
TIME_LIMIT = 120.0
"""Seconds a case may run before it counts as a hang."""
FT = "DR_USA_Roundabout_FT"
LONGEST_LINE = 1000
"""Most characters a promised stderr line may have: room for a scenario's whole parameter list,
none for an echo of a 100 KB spec."""


@dataclass
class Trial:
    """One prepared run of the command: its arguments and what it must leave on disk."""

    argv: list[str]
    cache: Path
    status: int = 2
    stderr: str = "error"
    """"error", "warning" or "interrupted": the one line stderr must hold."""
    absent: list[Path] = field(default_factory=list)
    keep: dict[Path, bytes] = field(default_factory=dict)
    complete: list[Path] = field(default_factory=list)
    """Files that must exist (non-empty) afterwards."""
    interrupt: tuple[float, ...] = ()
    """Seconds after the start, or after ``ready`` holds, at which ``signum`` is sent."""
    signum: int = signal.SIGINT
    group: bool = False
    """Send the signal to the command's whole process group (its workers too), as a terminal's
    Ctrl-C, ``docker stop`` or systemd do."""
    ready: Callable[[], bool] | None = None
    stop_worker: bool = False
    """SIGSTOP the first SUMO worker once one runs."""


Setup = Callable[[Path], Trial]


@dataclass(frozen=True)
class Case:
    name: str
    setup: Setup
    needs_mount: bool = False


def _mounted(folder: Path, options: str) -> bool:
    folder.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"{options},size=64k", "tmpfs", str(folder)],
        capture_output=True,
        check=False,
    )
    return done.returncode == 0


def _base(command: str, folder: Path) -> tuple[list[str], Path]:
    """A valid command line of ``command`` and its output path."""
    out = folder / ("w.npz" if command == "generate" else "run")
    argv = {
        "generate": ["generate", "highway:merge", "--out", str(out)],
        "train": ["train", "--stream", "highway:merge", "--out", str(out)],
        "run": ["run", "--stream", "highway:merge", "--out", str(out)],
        "divergence": ["divergence", "--stream", "highway:merge"],
        "experiment": ["experiment", "forgetting", "--stream", "highway:merge", "--out", str(out)],
        "stress": ["stress", "--stream", "highway:merge", "--out", str(out)],
    }[command]
    return [*argv, "--quiet"], out


def _option_case(command: str, extra: list[str]) -> Setup:
    def setup(folder: Path) -> Trial:
        argv, out = _base(command, folder)
        return Trial([*argv, *extra], folder / "cache", absent=[out])

    return setup


def _generate_case(spec: str) -> Setup:
    def setup(folder: Path) -> Trial:
        out = folder / "w.npz"
        return Trial(
            ["generate", spec, "--out", str(out), "--quiet"], folder / "cache", absent=[out]
        )

    return setup


def _toml_case(write: Callable[[Path], None]) -> Setup:
    def setup(folder: Path) -> Trial:
        path = folder / "stream.toml"
        write(path)
        out = folder / "w.npz"
        return Trial(
            ["generate", str(path), "--out", str(out), "--quiet"], folder / "cache", absent=[out]
        )

    return setup


def _sample_file_case(name: str, change: Callable[[np.ndarray], np.ndarray]) -> Setup:
    def setup(folder: Path) -> Trial:
        samples = make_samples(
            [lane_traffic(n_frames=400, seed=1)], WindowConfig(samples_per_scenario=50), 0, "x"
        )
        if name:
            object.__setattr__(samples, name, change(getattr(samples, name).copy()))
        path = folder / "s.npz"
        data = samples.to_bytes()
        if not name:  # a flipped byte
            middle = len(data) // 2
            data = data[:middle] + bytes([data[middle] ^ 0xFF]) + data[middle + 1 :]
        path.write_bytes(data)
        return Trial(["data", "inspect", str(path)], folder / "cache", keep={path: data})

    return setup


def _set(index, value) -> Callable[[np.ndarray], np.ndarray]:
    def change(array: np.ndarray) -> np.ndarray:
        array[index] = value
        return array

    return change


def _interaction_case(column: str, text: str | None, root_kind: str = "data") -> Setup:
    def setup(folder: Path) -> Trial:
        root = folder / "interaction"
        if root_kind == "missing":
            pass
        elif root_kind == "file":
            root.write_text("not a folder")
        else:
            write_v10(root, FT, n_recordings=1, spec=FixtureSpec(track_frames=300))
            tracks = root / "recorded_trackfiles" / FT / "vehicle_tracks_000.csv"
            header, row = read_lines(tracks)[0].split(","), read_lines(tracks)[30].split(",")
            row[header.index(column)] = text
            rewrite_line(tracks, 31, ",".join(row))
        out = folder / "run"
        argv = ["train", "--stream", f"interaction:{FT}", "--interaction-root", str(root)]
        return Trial([*argv, "--out", str(out), "--quiet"], folder / "cache", absent=[out])

    return setup


def _earlier_run(folder: Path) -> Path:
    """A finished ``train`` run folder (small), made with the real command."""
    out = folder / "earlier"
    argv = ["train", "--stream", "highway:merge", "--samples", "30", "--epochs", "1", "--quiet"]
    done = subprocess.run(
        [*simloop_command(), *argv, "--out", str(out)],
        env=command_env(folder / "cache"),
        capture_output=True,
        check=False,
    )
    if done.returncode != 0:
        raise RuntimeError(f"the earlier run failed: {done.stderr.decode()[-300:]}")
    return out


def _files(folder: Path) -> dict[Path, bytes]:
    return {p: p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _earlier_run_refused(command: str) -> Setup:
    def setup(folder: Path) -> Trial:
        out = _earlier_run(folder)
        argv = {
            "train": ["train", "--stream", "highway:merge"],
            "run": ["run", "--stream", "highway:merge"],
        }[command]
        return Trial([*argv, "--out", str(out), "--quiet"], folder / "cache", keep=_files(out))

    return setup


def _user_folder(folder: Path) -> Trial:
    out = folder / "papers"
    out.mkdir()
    (out / "thesis.tex").write_text("months of work")
    argv = ["train", "--stream", "highway:merge", "--out", str(out), "--overwrite", "--quiet"]
    return Trial(argv, folder / "cache", keep=_files(out))


def _out_is_a_file(command: str) -> Setup:
    def setup(folder: Path) -> Trial:
        argv, out = _base(command, folder)
        out.write_text("a file of the user's")
        return Trial(argv, folder / "cache", keep={out: out.read_bytes()})

    return setup


def _out_below_a_file(folder: Path) -> Trial:
    (folder / "taken").write_text("a file")
    out = folder / "taken" / "w.npz"
    argv = ["generate", "highway:merge", "--samples", "20", "--out", str(out), "--quiet"]
    return Trial(argv, folder / "cache", keep={folder / "taken": b"a file"})


def _name_too_long(folder: Path) -> Trial:
    out = folder / ("w" * 300 + ".npz")
    argv = ["generate", "highway:merge", "--samples", "20", "--out", str(out), "--quiet"]
    return Trial(argv, folder / "cache")


def _disk(options: str) -> Setup:
    def setup(folder: Path) -> Trial:
        disk = folder / "disk"
        if not _mounted(disk, options):
            raise _Skip("cannot mount a tmpfs")
        out = disk / "w.npz"
        argv = ["generate", "highway:merge", "--samples", "2000", "--no-cache", "--quiet"]
        return Trial([*argv, "--out", str(out)], folder / "cache", absent=[out])

    return setup


def _cache(kind: str) -> Setup:
    def setup(folder: Path) -> Trial:
        cache = folder / "cache"
        if kind == "file":
            cache.write_text("not a folder")
        elif not _mounted(cache, "ro"):
            raise _Skip("cannot mount a tmpfs")
        out = folder / "w.npz"
        argv = ["generate", "sumo:merge", "--samples", "20", "--out", str(out), "--quiet"]
        return Trial(argv, cache, status=0, stderr="warning", complete=[out])

    return setup


def _signal_generate(delay: float, signum: int = signal.SIGINT) -> Setup:
    def setup(folder: Path) -> Trial:
        out = folder / "w.npz"
        argv = ["generate", "highway:merge", "--samples", "100000", "--no-cache", "--quiet"]
        return Trial(
            [*argv, "--out", str(out)],
            folder / "cache",
            status=128 + signum,
            stderr="interrupted",
            absent=[out],
            interrupt=(delay,),
            signum=signum,
        )

    return setup


def _signal_run(presses: tuple[float, ...], signum: int = signal.SIGINT, command="run") -> Setup:
    """``run`` (or ``demo`` over an earlier run, with --overwrite) stopped mid-drive."""

    def setup(folder: Path) -> Trial:
        out = folder / "run"
        recording = out / "recording.rrd"
        argv = ["run", "--stream", "highway:merge", "--seconds-per-scenario", "600"]
        if command == "demo":
            out.mkdir()
            (out / RUN_MARKER).write_text("1\n")
            (out / "earlier.png").write_bytes(b"an earlier run's plot")
            argv = ["demo", "--overwrite"]
        return Trial(
            [*argv, "--quiet", "--out", str(out)],
            folder / "cache",
            status=128 + signum,
            stderr="interrupted",
            absent=[out / "earlier.png", out / PREVIOUS],
            complete=[out / "metrics.json", out / "report.md", recording],
            interrupt=presses,
            ready=lambda: recording.exists() and recording.stat().st_size > 100_000,
            signum=signum,
        )

    return setup


def _sigterm_train(folder: Path) -> Trial:
    """``train`` stopped in its second scenario: the first one's checkpoint is kept."""
    out = folder / "run"
    checkpoint = out / CHECKPOINT
    argv = ["train", "--stream", "highway:merge,highway:roundabout", "--samples", "100"]
    return Trial(
        [*argv, "--epochs", "10", "--strategy", "vanilla", "--quiet", "--out", str(out)],
        folder / "cache",
        status=143,
        stderr="interrupted",
        absent=[out / METRICS_FILE],
        complete=[checkpoint],
        interrupt=(0.0,),
        ready=checkpoint.exists,
        signum=signal.SIGTERM,
    )


def _sigterm_stress_group(where: tuple[str, ...]) -> Callable[[Path], Trial]:
    """``stress`` on ``where`` (two workers, a local Ray), SIGTERM to the process group once a
    run has finished."""

    def setup(folder: Path) -> Trial:
        if "--ray" in where and importlib.util.find_spec("ray") is None:
            raise _Skip("Ray is not installed")
        out = folder / "stress"
        argv = ["stress", "--stream", "highway:merge,highway:roundabout", *where]
        argv += ["--perturbations", "abrupt,recurring", "--strategies", "vanilla,gsm"]
        return Trial(
            [*argv, "--seconds-per-scenario", "15", "--quiet", "--out", str(out)],
            folder / "cache",
            status=143,
            stderr="interrupted",
            complete=[out / SWEEP_FILE],
            interrupt=(0.0,),
            ready=lambda: any(out.glob("*/*/metrics.json")),
            signum=signal.SIGTERM,
            group=True,
        )

    return setup


def _long_stream(folder: Path) -> Trial:
    """Six specs, 389 characters: more than a file name may have, read as specs."""
    out = folder / "w.npz"
    stream = ",".join(["highway:merge?vehicles_count=20&lanes_count=2&idm_time_gap_s=1.2"] * 6)
    argv = ["generate", stream, "--samples", "20", "--workers", "1", "--quiet"]
    return Trial([*argv, "--out", str(out)], folder / "cache", status=0, stderr="", complete=[out])


def _stopped_worker(folder: Path) -> Trial:
    out = folder / "run"
    argv = ["run", "--stream", "sumo:merge", "--seconds-per-scenario", "60", "--quiet"]
    return Trial(
        [*argv, "--sim-timeout", "3", "--out", str(out)],
        folder / "cache",
        status=0,
        stderr="",
        complete=[out / "metrics.json", out / "report.md"],
        stop_worker=True,
    )


class _Skip(Exception):
    """The case cannot run on this machine."""


def cases() -> list[Case]:
    """Every case of the sweep."""
    found = []
    commands = ("generate", "train", "run", "divergence", "experiment", "stress")
    options = {
        "negative-seed": ["--seed", "-1"],
        "seed-not-a-number": ["--seed", "x"],
        "no-samples": ["--samples", "0"],
        "samples-beyond-bound": ["--samples", str(10**12)],
        "sim-timeout-zero": ["--sim-timeout", "0"],
        "unknown-option": ["--bogus"],
        "stride-zero": ["--stride", "0"],
    }
    for command in commands:
        for name, extra in options.items():
            found.append(Case(f"{command}/{name}", _option_case(command, extra)))
    for command in ("train", "run", "experiment", "stress"):
        found.append(Case(f"{command}/unknown-device", _option_case(command, ["--device", "x9"])))
    specs = {
        "unknown-source": "nosuch:merge",
        "unknown-scenario": "highway:nosuch",
        "unknown-parameter": "highway:merge?lanes=2",
        "duplicate-key": "highway:merge?lanes_count=2&lanes_count=3",
        "out-of-range": "highway:merge?lanes_count=99",
        "not-a-number": "highway:merge?lanes_count=two",
        "huge-spec": "highway:merge?" + "x" * 100_000 + "=1",
        "control-bytes": "highway:merge?lanes_count=\x1b[2J",
    }
    for name, spec in specs.items():
        found.append(Case(f"spec/{name}", _generate_case(spec)))
    tomls = {
        "binary": lambda p: p.write_bytes(b"\x00\xff\xfe binary"),
        "folder": lambda p: p.mkdir(),
        "syntax": lambda p: p.write_text('[[scenario]]\nspec = "highway:merge\n'),
        "negative-seed": lambda p: p.write_text(
            '[[scenario]]\nspec = "highway:merge"\nseed = -1\n'
        ),
    }
    for name, write in tomls.items():
        found.append(Case(f"toml/{name}", _toml_case(write)))
    samples = {
        "flipped-byte": ("", None),
        "nan-position": ("row_xy", _set((3, 0), np.nan)),
        "split-code": ("sample_split", _set(0, 3)),
        "offsets-reversed": ("sample_offset", lambda a: a[::-1].copy()),
        "row-out-of-range": ("agent_row", _set(-1, 10**9)),
    }
    for name, (array, change) in samples.items():
        found.append(Case(f"npz/{name}", _sample_file_case(array, change)))
    found += [
        Case("out/earlier-train-run", _earlier_run_refused("train")),
        Case("out/earlier-run-run", _earlier_run_refused("run")),
        Case("out/user-folder", _user_folder),
        Case("out/train-into-a-file", _out_is_a_file("train")),
        Case("out/run-into-a-file", _out_is_a_file("run")),
        Case("out/below-a-file", _out_below_a_file),
        Case("out/name-too-long", _name_too_long),
        Case("out/disk-full", _disk("rw"), needs_mount=True),
        Case("out/read-only", _disk("ro"), needs_mount=True),
        Case("cache/a-file", _cache("file")),
        Case("cache/read-only", _cache("ro"), needs_mount=True),
        Case("interaction/bad-cell", _interaction_case("x", "oops")),
        Case("interaction/negative-frame", _interaction_case("frame_id", "-5")),
        Case("interaction/absurd-x", _interaction_case("x", "1e300")),
        Case("interaction/root-missing", _interaction_case("x", None, "missing")),
        Case("interaction/root-a-file", _interaction_case("x", None, "file")),
        Case("spec/stream-longer-than-a-file-name", _long_stream),
        Case("signal/ctrl-c-start-up", _signal_generate(0.3)),
        Case("signal/ctrl-c-generating", _signal_generate(6.0)),
        Case("signal/ctrl-c-run", _signal_run((0.0,))),
        Case("signal/ctrl-c-run-twice", _signal_run((0.0, 0.3))),
        Case("signal/sighup-start-up", _signal_generate(0.3, signal.SIGHUP)),
        Case("signal/sigterm-generating", _signal_generate(6.0, signal.SIGTERM)),
        Case("signal/sigterm-run", _signal_run((0.0,), signal.SIGTERM)),
        Case("signal/sigterm-run-twice", _signal_run((0.0, 0.3), signal.SIGTERM)),
        Case("signal/sighup-run", _signal_run((0.0,), signal.SIGHUP)),
        Case("signal/sigterm-demo-overwrite", _signal_run((0.0,), signal.SIGTERM, "demo")),
        Case("signal/sigterm-train", _sigterm_train),
        Case("signal/sigterm-stress-workers", _sigterm_stress_group(("--workers", "2"))),
        Case("signal/sigterm-stress-ray", _sigterm_stress_group(("--ray", "local"))),
        Case("simulator/stopped-sumo-worker", _stopped_worker),
    ]
    return found


def run_case(case: Case, folder: Path) -> dict:
    """Run one case in ``folder``; its outcome and what the command printed."""
    trial = case.setup(folder)
    started = time.monotonic()
    process = start_simloop(trial.argv, trial.cache, start_new_session=trial.group)
    hung = False
    try:
        if trial.interrupt or trial.stop_worker:
            while trial.ready is not None and not trial.ready():
                if process.poll() is not None or time.monotonic() - started > TIME_LIMIT:
                    break
                time.sleep(0.05)
            since = time.monotonic()
            for delay in trial.interrupt:
                time.sleep(max(0.0, since + delay - time.monotonic()))
                if trial.group:
                    os.killpg(process.pid, trial.signum)
                else:
                    process.send_signal(trial.signum)
            while trial.stop_worker and process.poll() is None:
                workers = sumo_workers(process.pid)
                if workers:
                    workers[0].send_signal(signal.SIGSTOP)
                    break
                time.sleep(0.05)
        _, stderr = process.communicate(timeout=max(1.0, TIME_LIMIT - (time.monotonic() - started)))
    except subprocess.TimeoutExpired:
        hung = True
        process.kill()
        _, stderr = process.communicate()
    lines = stderr.splitlines()
    if hung:
        outcome = "hang"
    elif "Traceback" in stderr:
        outcome = "traceback"
    elif process.returncode != trial.status:
        outcome = "wrong_exit"
    elif any(not path.exists() or path.read_bytes() != data for path, data in trial.keep.items()):
        outcome = "lost"
    elif (
        any(p.exists() for p in trial.absent)
        or any(folder.rglob(".*.tmp"))
        or any(not p.exists() or p.stat().st_size == 0 for p in trial.complete)
    ):
        outcome = "half_written"
    elif not _promised(lines, trial.stderr, trial.signum):
        outcome = "unclear"
    else:
        outcome = "clean"
    return {
        "case": case.name,
        "outcome": outcome,
        "status": process.returncode,
        "seconds": round(time.monotonic() - started, 1),
        "stderr": "\n".join(lines if outcome != "clean" else lines[-1:])[-2000:],
    }


def _promised(lines: list[str], kind: str, signum: int) -> bool:
    """Whether stderr's lines are the one line a case of ``kind`` (stopped by ``signum``)
    promises."""
    if kind == "":
        return True
    if kind == "interrupted":
        return lines == [stop_line(signum)]
    prefix = {"error": "simloop", "warning": "simloop: warning: "}[kind]
    return len(lines) == 1 and lines[0].startswith(prefix) and len(lines[0]) <= LONGEST_LINE


def _unmount_all(folder: Path) -> None:
    for mount in sorted(
        (p for p in folder.rglob("*") if p.is_dir() and os.path.ismount(p)), reverse=True
    ):
        subprocess.run(["umount", str(mount)], check=False, capture_output=True)


def measure(only: str | None = None) -> dict:
    """Run every case (or those whose name starts with ``only``); totals per outcome, and the
    cases that were not clean or were skipped."""
    results, skipped = [], []
    for case in cases():
        if only and not case.name.startswith(only):
            continue
        with tempfile.TemporaryDirectory(prefix="simloop-fault-") as scratch:
            folder = Path(scratch)
            try:
                results.append(run_case(case, folder))
            except _Skip as reason:
                skipped.append(f"{case.name}: {reason}")
            finally:
                _unmount_all(folder)
    totals = {outcome: sum(r["outcome"] == outcome for r in results) for outcome in OUTCOMES}
    return {
        "tried": len(results),
        **totals,
        "not_clean": [r for r in results if r["outcome"] != "clean"],
        "skipped": skipped,
        "seconds": round(sum(r["seconds"] for r in results), 1),
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--only", help="run the cases whose name starts with this")


def run(args: argparse.Namespace) -> dict:
    """``python -m bench faults``: the sweep's totals."""
    return measure(args.only)


def render(figures: dict) -> str:
    """The totals as one line and each case that was not clean."""
    head = ", ".join(f"{key} {figures[key]}" for key in ("tried", *OUTCOMES))
    rest = [
        f"  {r['case']}: {r['outcome']} (exit {r['status']}) {r['stderr']}"
        for r in figures["not_clean"]
    ]
    return "\n".join([head, *rest, *(f"  skipped {s}" for s in figures["skipped"])])
