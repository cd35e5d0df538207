"""The weighted CKLD between simulators' scenarios, as a user measures it: a highway-env merge
is further from a SUMO roundabout than from another highway-env merge (small and seeded; the
full-size figure is ``python -m bench divergence``)."""

import json

from tests.command import run_simloop


def test_a_merge_is_further_from_a_roundabout_than_from_another_merge(tmp_path):
    stream = "highway:merge,highway:merge,sumo:roundabout"
    options = ["--stream", stream, "--samples", "100", "--stride", "5", "--min-cases", "0"]
    done = run_simloop(["divergence", "--json", "--quiet", *options], tmp_path / "cache", 900)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    weighted, interval = result["weighted_ckld"][0], result["weighted_ckld_interval"][0]
    assert interval[2][0] > interval[1][1]  # merge -> roundabout above merge -> merge, apart
    assert weighted[2] > 2 * weighted[1]
    assert all(result["converged"]) and result["mc_converged"]
