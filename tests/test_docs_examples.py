"""The scripts of docs/examples run as a user runs them, and print what the tour says."""

import re
from pathlib import Path

import pytest

from tests.command import run_script

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "examples"
EXPECTED = {
    "gym_loop.py": r"^now in sumo:roundabout\nmean reward -\d+\.\d\d \(minus ADE, m\), "
    r"constant velocity -\d+\.\d\d$",
    "my_predictor.py": r"^predictor __main__:CorrectedVelocity projections [1-9]\d*\n"
    r"  highway:merge: online ADE \d+\.\d\d m, constant velocity \d+\.\d\d m, [1-9]\d* steps$",
    "my_source.py": r"^400 samples of ring:circle$",
    "my_strategy.py": r"highway:roundabout: test ADE \d+\.\d\d m after the last scenario, "
    r"constant velocity \d+\.\d\d m",
    "torch_loader.py": r"^epoch 3: last batch ADE \d+\.\d\d m, constant velocity \d+\.\d\d m$",
}


def test_every_example_is_checked():
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == sorted(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_an_example_runs_and_prints_what_the_tour_says(tmp_path, name):
    done = run_script(EXAMPLES / name, tmp_path / "cache", timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert re.search(EXPECTED[name], done.stdout, re.M), done.stdout


def test_the_tour_s_first_block_runs_as_written(tmp_path):
    """The API block of docs/tour.md, pasted into a script without a __main__ guard."""
    tour = (EXAMPLES.parent / "tour.md").read_text()
    block = tour.split("```python\n", 1)[1].split("```", 1)[0]
    script = tmp_path / "tour.py"
    script.write_text(block)
    done = run_script(script, tmp_path / "cache", timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split("[[", 1)[0].strip() == "400"
    assert done.stdout.rstrip().endswith("['highway:merge', 'sumo:roundabout']")
    assert (tmp_path / "runs" / "tour" / "recording.rrd").exists()


def test_the_readme_s_api_block_runs_as_written(tmp_path):
    """The Python API block of README.md, pasted into a script."""
    readme = (EXAMPLES.parents[1] / "README.md").read_text()
    block = readme.split("## Python API", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    script = tmp_path / "readme.py"
    script.write_text(block)
    done = run_script(script, tmp_path / "cache", timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    first, *scenarios = done.stdout.splitlines()
    assert re.fullmatch(r"\[[\d., ]+\] \[[\d., ]+\] torch\.Size\(\[64, \d+, 20, 2\]\)", first)
    assert [line.split()[0] for line in scenarios] == ["highway:merge", "highway:roundabout"]
    for line in scenarios:
        ade, cv_ade, baseline = map(float, line.split()[1:])
        assert cv_ade == baseline and ade != cv_ade  # CV's run scores CV; the model learnt
