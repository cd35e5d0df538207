"""``python -m bench scale``: generation and a stress sweep serially, on 2 workers and on a
local Ray, with the same results, and projections that follow from the measured figures."""

import argparse

import pytest

from bench import scale
from tests.conftest import RAY


@RAY
def test_scale_measures_every_mode_with_the_same_results_and_projects_from_them(local_ray):
    options = {"samples": 30, "variants": 2, "stress_seconds": 13.0, "stress_strategies": "vanilla"}
    figures = scale.run(argparse.Namespace(**options))
    assert figures["stress_runs"] == 2 and figures["stress_strategies"] == ["vanilla"]
    assert figures["generation_identical_bytes"] is True
    assert figures["stress_runs_identical"] is True
    for what in ("generation", "stress"):
        seconds = figures[f"{what}_seconds"]
        assert set(seconds) == {"serial", "workers2", "ray2"} and min(seconds.values()) > 0
        for mode in ("workers2", "ray2"):
            speedup = seconds["serial"] / seconds[mode]
            assert figures[f"speedup_{mode}_{what}"] == pytest.approx(speedup, rel=0.02)
    for costs in (figures["ray_overhead_per_task_s"], figures["process_overhead_per_task_s"]):
        assert costs["empty"] > 0 and costs["payload"] > 0
    generation = figures["projected_seconds"]["generation_500_variants"]
    per_slot = figures["generation_seconds"]["ray2"] * scale.CORES / 2  # 2 variants
    assert generation["1"] == pytest.approx(250 * per_slot, rel=0.01)  # 500 jobs, 2 slots
    assert generation["1"] > generation["8"] > generation["64"]
