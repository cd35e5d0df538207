"""The weighted CKLD between simulators' scenarios, as a user measures it: a highway-env merge
is further from a SUMO roundabout than from another highway-env merge (small and seeded; the
full-size figure is ``python -m bench divergence``)."""

import json
import os
import subprocess
import sys
from pathlib import Path


def test_a_merge_is_further_from_a_roundabout_than_from_another_merge(tmp_path):
    script = Path(sys.executable).with_name("simloop")
    command = [str(script), "divergence", "--json", "--quiet"]
    stream = "highway:merge,highway:merge,sumo:roundabout"
    options = ["--stream", stream, "--samples", "200", "--stride", "5", "--min-cases", "0"]
    env = os.environ | {"SIMLOOP_CACHE": str(tmp_path / "cache"), "SDL_VIDEODRIVER": "dummy"}
    done = subprocess.run(
        [*command, *options], capture_output=True, text=True, env=env, timeout=900, check=False
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    weighted, interval = result["weighted_ckld"][0], result["weighted_ckld_interval"][0]
    assert interval[2][0] > interval[1][1]  # merge -> roundabout above merge -> merge, apart
    assert weighted[2] > 2 * weighted[1]
    assert all(result["converged"]) and result["mc_converged"]
