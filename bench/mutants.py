"""Mutation score of the learner's wiring and the loop: mutmut (3.x) plants small bugs in one
module at a time (``<`` for ``<=``, a dropped argument, a constant changed) and runs the tests
that cover it; a mutant is killed when a test fails.

Each module runs in its own copy of the tracked tree under ``mutants/<module>/`` (ignored by
git), with a ``[tool.mutmut]`` section naming that module and its tests (``MODULES``), so a
mutant of the loop is not tested by the whole suite. Survivors can be inspected afterwards
with ``cd mutants/<module> && ../../.venv/bin/mutmut browse`` (or ``mutmut show NAME``).

score = killed / (killed + survived + no tests): a timeout or a type-check catch counts as
killed, mutants mutmut skipped are left out.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

from simloop.errors import SimloopError

ROOT = Path(__file__).resolve().parent.parent
WORK = ROOT / "mutants"
MODULES: dict[str, tuple[str, ...]] = {
    "dgsm/strategies.py": (
        "tests/dgsm/test_strategies.py",
        "tests/dgsm/test_projected_adam.py",
        "tests/dgsm/test_trainer.py",
    ),
    "dgsm/gem.py": (
        "tests/dgsm/test_gem.py",
        "tests/dgsm/test_projected_adam.py",
        "tests/dgsm/test_strategies.py",
    ),
    "dgsm/memory.py": ("tests/dgsm/test_memory.py", "tests/dgsm/test_strategies.py"),
    "dgsm/online.py": ("tests/dgsm/test_online.py",),
    "dgsm/fused.py": ("tests/dgsm/test_fused.py", "tests/dgsm/test_model.py"),
    # the loop's bookkeeping by value, in-process (seconds); test_loop and test_stress run the
    # whole command per test (minutes for each surviving mutant) and are left out, so the
    # loop's score is a lower bound
    "simloop/loop.py": ("tests/simloop/test_loop_core.py",),
    "simloop/viz.py": ("tests/simloop/test_viz.py", "tests/simloop/test_viz_sink.py"),
    "simloop/agent_columns.py": ("tests/simloop/test_viz.py", "tests/simloop/test_viz_sink.py"),
}
"""Each mutated module and the test files that cover it."""
KILLED = ("killed", "timeout", "caught by type check", "segfault")
"""mutmut statuses that mean a test noticed the mutant."""
NOT_KILLED = ("survived", "no tests")


def _module_list(text: str) -> list[str]:
    """argparse type of ``--modules``: comma-separated keys of MODULES."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in MODULES]
    if not names or unknown:
        raise argparse.ArgumentTypeError(
            f"{text!r}: want comma-separated modules of {', '.join(MODULES)}"
        )
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``python -m bench mutants``."""
    parser.add_argument(
        "--modules",
        type=_module_list,
        default=list(MODULES),
        help=f"modules to mutate (default all: {', '.join(MODULES)})",
    )
    parser.add_argument(
        "--max-children",
        type=int,
        default=os.cpu_count() or 1,
        help="mutants tested in parallel (default: one per core)",
    )
    parser.add_argument(
        "--no-run",
        action="store_true",
        help="only summarise the results already under mutants/",
    )


def workdir(module: str) -> Path:
    """The copy of the tree in which ``module`` is mutated."""
    return WORK / module.replace("/", "_").removesuffix(".py")


def mutmut_config(module: str, tests: Sequence[str]) -> str:
    """The ``[tool.mutmut]`` section for ``module`` and its ``tests``."""
    quoted = ", ".join(json.dumps(t) for t in tests)
    return (
        "\n[tool.mutmut]\n"
        'source_paths = ["dgsm/", "simloop/", "scenarios/"]\n'
        f"only_mutate = [{json.dumps(module)}]\n"
        'also_copy = ["bench/"]\n'
        f"pytest_add_cli_args_test_selection = [{quoted}]\n"
        'pytest_add_cli_args = ["-x", "-q", "-p", "no:cacheprovider"]\n'
        'process_isolation = "forkserver"\n'
    )


def prepare(module: str) -> Path:
    """A fresh copy of the tracked tree (plus untracked, unignored files) with the config."""
    listed = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
        cwd=ROOT,
        capture_output=True,
        check=True,
    ).stdout.decode()
    work = workdir(module)
    shutil.rmtree(work, ignore_errors=True)
    for name in filter(None, listed.split("\0")):
        source = ROOT / name
        if source.is_file():
            target = work / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
    pyproject = work / "pyproject.toml"
    pyproject.write_text(pyproject.read_text() + mutmut_config(module, MODULES[module]))
    return work


def run_mutmut(work: Path, max_children: int) -> None:
    """``mutmut run`` in ``work``; its progress goes to stderr."""
    env = dict(os.environ, SDL_VIDEODRIVER="dummy")
    done = subprocess.run(
        [sys.executable, "-m", "mutmut", "run", "--max-children", str(max_children)],
        cwd=work,
        env=env,
        stdout=sys.stderr,
        check=False,
    )
    if done.returncode != 0:
        raise SimloopError(f"mutmut run in {work} exited with {done.returncode}")


def summarise(meta: Path) -> dict:
    """Counts per status and the score of one module from mutmut's ``.meta`` file."""
    from mutmut.stats import status_by_exit_code

    try:
        codes = json.loads(meta.read_text())["exit_code_by_key"]
    except (OSError, ValueError, KeyError) as error:
        raise SimloopError(f"{meta}: no mutmut results ({error})") from error
    counts: dict[str, int] = {}
    for code in codes.values():
        status = status_by_exit_code[code]
        counts[status] = counts.get(status, 0) + 1
    return figures_of(counts)


def figures_of(counts: Mapping[str, int]) -> dict:
    """killed, survived, no_tests, other and score from counts per mutmut status."""
    killed = sum(counts.get(s, 0) for s in KILLED)
    survived = counts.get("survived", 0)
    no_tests = counts.get("no tests", 0)
    judged = killed + survived + no_tests
    return {
        "mutants": sum(counts.values()),
        "killed": killed,
        "survived": survived,
        "no_tests": no_tests,
        "not_judged": sum(counts.values()) - judged,
        "score": round(killed / judged, 4) if judged else None,
    }


def run(args: argparse.Namespace) -> dict:
    """Mutate each module in its own tree and report its score and the overall one."""
    modules: dict[str, dict] = {}
    for module in args.modules:
        start = time.perf_counter()
        work = workdir(module)
        if not args.no_run:
            print(f"bench mutants: {module} with {', '.join(MODULES[module])}", file=sys.stderr)
            work = prepare(module)
            run_mutmut(work, args.max_children)
        figures = summarise(work / "mutants" / f"{module}.meta")
        if not args.no_run:
            figures["seconds"] = round(time.perf_counter() - start, 1)
        modules[module] = figures
    totals: dict[str, int] = {}
    for figures in modules.values():
        for key in ("killed", "survived", "no_tests"):
            totals[key] = totals.get(key, 0) + figures[key]
    judged = sum(totals.values())
    return {
        "modules": modules,
        "overall": {
            **totals,
            "score": round(totals["killed"] / judged, 4) if judged else None,
        },
        "target": 0.8,
    }


def render(figures: Mapping) -> str:
    """One line per module: score, killed / judged, survivors."""
    lines = [f"{'module':24s} {'score':>6s} {'killed':>7s} {'survived':>9s} {'no tests':>9s}"]
    rows = [*figures["modules"].items(), ("overall", figures["overall"])]
    for name, f in rows:
        score = "n/a" if f["score"] is None else f"{f['score']:.2f}"
        lines.append(
            f"{name:24s} {score:>6s} {f['killed']:>7d} {f['survived']:>9d} {f['no_tests']:>9d}"
        )
    return "\n".join(lines)
