"""The scripts of docs/examples run as a user runs them, and print what the tour says."""

import re
from pathlib import Path

import pytest

from tests.command import run_script

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "examples"
EXPECTED = {
    "my_source.py": r"^400 samples of circle$",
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
