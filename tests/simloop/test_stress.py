"""Stress tests as a user relies on them: the segment sequence of each perturbation, and the
forgetting and BWT ``simloop stress`` reports for a known held-out ADE curve."""

import json

import simloop.stress as stress_module
from dgsm.online import OnlineLearner
from dgsm.trainer import TrainConfig
from scenarios.stream import parse_stream
from simloop.cli import main
from simloop.stress import perturbed_variants
from tests.simloop.test_loop import FAST, fake  # noqa: F401 (fake: the autouse fixture)
from tests.simloop.test_report import section, table_rows

# Stream seed 0 gives item i the seed derive_seed(0, i):
SEEDS = [2968811710, 3964924996, 3141116543, 2613022947, 1874364848]


def sequence(perturbation: str, stream: str) -> list[tuple[str, int]]:
    """The (spec, seed) segments of ``perturbation`` of ``stream`` at stream seed 0."""
    variants = perturbed_variants(perturbation, parse_stream(stream), 0, TrainConfig(), {})
    return [(str(spec), seed) for spec, seed in variants]


def test_abrupt_is_the_stream_as_given():
    assert sequence("abrupt", "fake:lanes,fake:weave") == [
        ("fake:lanes", SEEDS[0]),
        ("fake:weave", SEEDS[1]),
    ]


def test_recurring_revisits_the_first_scenario_in_the_same_variant():
    assert sequence("recurring", "fake:lanes,fake:weave") == [
        ("fake:lanes", SEEDS[0]),
        ("fake:weave", SEEDS[1]),
        ("fake:lanes", SEEDS[0]),
    ]


def test_most_divergent_next_always_goes_to_the_most_divergent_remaining_scenario(monkeypatch):
    measured = []
    # weighted[i][j]: weighted CKLD (nats) from scenario i to j. Greedy from d1 (0): the
    # largest of row 0 over {1, 2, 3} is 5 -> 2; from 2, the largest over {1, 3} is 7 -> 3;
    # then 1. Sorting by row 0 alone would give 0, 2, 1, 3; reading columns (weighted[j][i])
    # would go to 1 first (9).
    weighted = [[0, 3, 5, 1], [9, 0, 1, 1], [0.5, 1, 0, 7], [0.2, 1, 1, 0]]

    def divergence_between(scenarios, cfg, seed, log):
        measured.append([s.name for s in scenarios])
        return {"weighted_ckld": weighted}

    monkeypatch.setattr(stress_module, "divergence_between", divergence_between)
    stream = "fake:lanes,fake:weave,fake:lanes?speed=25,fake:weave?speed=25"
    assert sequence("most_divergent_next", stream) == [
        ("fake:lanes", SEEDS[0]),
        ("fake:lanes?speed=25.0", SEEDS[2]),
        ("fake:weave?speed=25.0", SEEDS[3]),
        ("fake:weave", SEEDS[1]),
    ]
    # measured once, on the stream's scenarios in stream order (the indices above)
    assert measured == [["fake:lanes", "fake:weave", "fake:lanes", "fake:weave"]]


def test_drift_moves_d1_in_even_steps_to_its_next_seeds_variant():
    # d1 = fake:lanes at seed SEEDS[0] draws rate 0.0925438; its variant for the next seed
    # (derive_seed(SEEDS[0], 1)) draws 0.0982018; the other parameters do not vary.
    # max(2 scenarios, DRIFT_STEPS 4) = 4 steps of (0.0982018 - 0.0925438) / 4 = 0.0014145:
    # 0.0925, 0.0940 (0.0939583), 0.0954 (0.0953728), 0.0968 (0.0967873), 0.0982, rounded to
    # 4 places; segment k has seed derive_seed(0, k).
    rest = "&speed=10.0&mode=a&fail_after=0"
    rates = ["0.0925", "0.094", "0.0954", "0.0968", "0.0982"]
    assert sequence("drift", "fake:lanes,fake:weave") == [
        (f"fake:lanes?rate={rate}{rest}", seed) for rate, seed in zip(rates, SEEDS, strict=True)
    ]
    # a longer stream drifts in one step per scenario: 5 scenarios, 5 steps, 6 segments
    five = sequence("drift", "fake:lanes,fake:weave,fake:lanes,fake:weave,fake:lanes")
    assert len(five) == 6 and five[0] == (f"fake:lanes?rate=0.0925{rest}", SEEDS[0])
    assert five[-1][0] == f"fake:lanes?rate=0.0982{rest}"


# Held-out ADE (m) scripted per evaluation of a scenario holding held-out windows. With 15 s
# scenarios (150 ticks, blocks of 75) and --eval-every 70 the loop evaluates at ticks 70, 140,
# 149 (lanes' last), 210, 280 and 299 (weave's last); a held-out block is ticks 75-149 of its
# scenario and its first window ends 134 ticks in, so lanes is measured at 140, 149, 210, 280,
# 299 and weave (from tick 150) only at 299.
SCRIPT = {"fake:lanes": [1.0, 0.625, 0.25, 1.25, 1.5], "fake:weave": [0.75]}
CV = {"fake:lanes": 0.125, "fake:weave": 0.5}
# Earlier scenarios: lanes (weave runs at the end).
# forgetting(lanes) = last 1.5 - lowest before the last 0.25 (tick 210) = +1.25
# BWT(lanes) = at the end of its first segment 0.625 (tick 149) - last 1.5 = -0.875, GEM's sign
# (the first value, 1.0, would give -0.5; the opposite sign +0.875)


def test_stress_reports_forgetting_and_bwt_of_the_held_out_curve(tmp_path, monkeypatch):
    left = {name: list(values) for name, values in SCRIPT.items()}

    def scripted(self):
        ade = {name: left[name].pop(0) for name, buffer in self.holdout.items() if len(buffer)}
        return {"ade": ade, "cv_ade": {name: CV[name] for name in ade}}

    monkeypatch.setattr(OnlineLearner, "evaluate_holdout", scripted)
    out = tmp_path / "stress"
    argv = ["stress", "--stream", "fake:lanes,fake:weave", "--out", str(out), *FAST]
    extra = ["--perturbations", "abrupt", "--strategies", "vanilla", "--eval-every", "70"]
    assert main([*argv, *extra]) == 0
    assert left == {"fake:lanes": [], "fake:weave": []}
    metrics = json.loads((out / "abrupt" / "vanilla" / "metrics.json").read_text())
    assert [p["tick"] for p in metrics["forgetting_curve"]] == [70, 140, 149, 210, 280, 299]
    figure = json.loads((out / "stress.json").read_text())["runs"]["abrupt"]["vanilla"]
    assert figure["earlier_scenarios"] == ["fake:lanes"]
    assert figure["forgetting"] == {"fake:lanes": 1.25} and figure["mean_forgetting"] == 1.25
    assert figure["bwt_per_scenario"] == {"fake:lanes": -0.875} and figure["bwt"] == -0.875
    # last held-out ADE per scenario and their mean: (1.5 + 0.75) / 2
    assert figure["final_holdout_ade"] == {"fake:lanes": 1.5, "fake:weave": 0.75}
    assert figure["mean_final_holdout_ade"] == 1.125
    assert figure["final_holdout_cv_ade"] == CV
    (row,) = table_rows(
        section((out / "report.md").read_text(), "Figures per perturbation and strategy")
    )
    assert row[:4] == ["abrupt", "vanilla", "+1.250", "-0.875"]


def test_conflict_follows_each_scenario_with_the_same_traffic_mirrored():
    assert sequence("conflict", "fake:lanes,fake:weave?mirror=1") == [
        ("fake:lanes", SEEDS[0]),
        ("fake:lanes?mirror=1", SEEDS[0]),
        ("fake:weave?mirror=1", SEEDS[1]),
        ("fake:weave?mirror=0", SEEDS[1]),
    ]


def test_a_mirrored_scenario_is_learnt_and_scored_as_another_scenario(tmp_path):
    out = tmp_path / "conflict"
    stream = "fake:weave,fake:weave?mirror=1"
    assert main(["run", "--stream", stream, "--strategy", "vanilla", "--out", str(out), *FAST]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert sorted(metrics["online"]) == ["fake:weave", "fake:weave-mirrored"]
    assert [s["scenario"] for s in metrics["segments"]] == ["fake:weave", "fake:weave-mirrored"]
    last = metrics["forgetting_curve"][-1]["ade"]
    assert sorted(last) == ["fake:weave", "fake:weave-mirrored"]  # each has its held-out block
