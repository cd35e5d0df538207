"""Benchmark: is the weighted CKLD calibrated, and how fast is it? (``python -m bench divergence``)

Each figure is measured in the same run, on scenarios the real sources generate (through the
sample cache, so a second run skips the simulators), at the default DivergenceConfig (3 repeats,
early stopping) unless it says otherwise; every CKLD is the mean over the repeats:

- ``noise_floor``: the shift family's first variant from two stream seeds: their weighted CKLD
  and interval, whether that interval overlaps the one of the last variant's two seeds (another
  pair without a shift), and whether it lies below every pair with a real shift;
- ``shift_spearman``: ``sumo:merge`` at 5 speed limits (``SHIFT_VALUES``, every other parameter
  pinned by ``pinned_spec``): Spearman's rank correlation of each variant's weighted CKLD to
  the first (as the current scenario) with the speed shift (target >= 0.9);
- ``source_vs_source_ok``: highway-env's merge against SUMO's roundabout is more divergent than
  two highway-env merges of different seeds (their intervals apart);
- ``mc_convergence``: the largest relative change of a weighted CKLD of the 4-scenario matrix
  when the Monte-Carlo draws are doubled (target <= 5 %);
- ``forgetting_spearman``: the paper's Experiment I on ``sumo:roundabout`` at 5 ring radii
  (``FORGETTING_VALUES``, pinned likewise), per base model (``FORGETTING_MODELS``): vanilla
  training on the first variant then variant j; Spearman's correlation of the first variant's
  ADE increase with the weighted CKLD of the pair, over the 4 pairs (target >= 0.8);
  ``forgetting`` gives each model's ADE on the first variant after training on it beside
  constant velocity's, and the increases;
- ``matrix4_seconds``: the CKLD matrix of 4 scenarios (highway-env merge and roundabout, SUMO
  roundabout and intersection) at 7,000 cases each, all repeats (target <= 120 s), and
  ``pair6k_seconds``: one weighted CKLD of two synthetic kinematic scenarios of 6,000 windows
  at 6,000 cases each, MDNs included (66 s before the batched fit; target <= 30 s).

``measure()`` returns the figures as a dict; ``--part`` runs one of them.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from bench.machine import gemm_gflops
from dgsm import divergence as div
from dgsm.trainer import ScenarioData, TrainConfig
from scenarios.spec import scenario_def
from simloop import cli, report
from simloop.learn import divergence_between, learner_stream, train_stream

SAMPLES = 2000
"""Windows per generated scenario: about 1,400 for training, well over 7,000 cases."""
STRIDE = 5
"""Frames between windows (0.5 s): 2,000 windows span 17 simulated minutes, not 3.5."""
MATRIX_SPECS = ("highway:merge", "highway:roundabout", "sumo:roundabout", "sumo:intersection")
MATRIX_CASES = 7000
PAIR_CASES = 6000
SHIFT_SPEC = "sumo:merge"
SHIFT_PARAMETER = "speed"
SHIFT_VALUES = (22.0, 25.0, 28.0, 31.0, 34.0)
"""Speed limits (m/s) of the calibration family, the first one the reference; every other
parameter a seed would vary is pinned at its default (``pinned_spec``), so the variants differ
in the speed limit alone and two stream seeds of one variant only in the simulation's
randomness."""
FORGETTING_SPEC = "sumo:roundabout"
FORGETTING_PARAMETER = "radius"
FORGETTING_VALUES = (15.0, 20.0, 28.0, 40.0, 60.0)
"""Ring radii (m) of Experiment I's family, pinned like the calibration family. A ring's
curvature is what constant velocity gets wrong and a learned predictor can learn, so training on
another radius has something to overwrite; on the merge family constant velocity errs 0.37 m and
cv-residual's forgetting was noise (Spearman 0.20). Its CKLDs are not the calibration family:
two seeds of the 15 m ring differ by about as much as the 15 and 20 m rings."""
FORGETTING_MODELS = ("cv-residual", "paper")
FORGETTING_EPOCHS = 4
"""Epochs per scenario of Experiment I's vanilla runs (the paper's 250 would take hours here)."""
FORGETTING_OPTIMIZER = "adam"
"""Experiment I's optimiser (at the trainer's learning rate): with its default, SGD, 4 epochs
left the paper model so under-trained that every later scenario lowered d1's error."""
TARGETS = {
    "shift_spearman": 0.9,
    "mc_convergence": 0.05,
    "forgetting_spearman": 0.8,
    "matrix4_seconds": 120.0,
    "pair6k_seconds": 30.0,
}
PARTS = ("pair", "matrix", "shift", "forgetting", "sources")


@dataclass(frozen=True)
class SyntheticTraffic:
    """One synthetic scenario: speed (m/s) and yaw-rate (rad/s) ranges, lanes, agents per scene."""

    speed: tuple[float, float]
    yaw_rate: tuple[float, float]
    headings: tuple[float, ...]
    """Travel directions (rad) of the lanes; each scene picks one, plus a little noise."""
    lane_width: float = 3.5
    n_agents: int = 8
    gap: float = 30.0
    """Longitudinal half-range of neighbour offsets, metres."""
    dt: float = 0.1


HIGHWAY = SyntheticTraffic(speed=(20.0, 30.0), yaw_rate=(-0.01, 0.01), headings=(0.0, np.pi))
ROUNDABOUT = SyntheticTraffic(
    speed=(5.0, 10.0), yaw_rate=(-0.3, 0.3), headings=(0.0, np.pi / 2, np.pi, -np.pi / 2)
)


def synthetic_windows(
    traffic: SyntheticTraffic, n_scenes: int, frames: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Positions [S, A, frames, 2] float32 (metres) and agent mask [S, A], agent 0 in the middle:
    each vehicle at constant acceleration and yaw rate with a little noise, neighbours in
    adjacent lanes."""
    rng = np.random.default_rng(seed)
    shape = (n_scenes, traffic.n_agents)
    lane = rng.choice(np.asarray(traffic.headings), (n_scenes, 1))
    heading0 = (lane + rng.normal(0.0, 0.05, (n_scenes, 1))).repeat(traffic.n_agents, 1)
    speed0 = rng.uniform(*traffic.speed, shape)
    accel = rng.normal(0.0, 0.5, shape)
    yaw_rate = rng.uniform(*traffic.yaw_rate, (n_scenes, 1)) + rng.normal(0.0, 0.01, shape)
    along = rng.uniform(-traffic.gap, traffic.gap, shape)
    across = traffic.lane_width * rng.integers(-1, 2, shape)
    along[:, 0] = 0.0
    across[:, 0] = 0.0
    t = np.arange(frames) * traffic.dt
    heading = heading0[..., None] + yaw_rate[..., None] * t
    speed = np.maximum(speed0[..., None] + accel[..., None] * t, 0.0)
    step = speed[..., None] * np.stack([np.cos(heading), np.sin(heading)], -1) * traffic.dt
    path = np.cumsum(step, axis=2) + rng.normal(0.0, 0.05, (*shape, frames, 2))
    forward = np.stack([np.cos(heading0), np.sin(heading0)], -1)
    left = np.stack([-np.sin(heading0), np.cos(heading0)], -1)
    start = along[..., None] * forward + across[..., None] * left
    positions = path + start[:, :, None] + rng.uniform(-500, 500, (n_scenes, 1, 1, 2))
    n_present = rng.integers(1, traffic.n_agents + 1, n_scenes)
    mask = np.arange(traffic.n_agents) < n_present[:, None]
    return positions.astype(np.float32), mask


def scenarios(specs: list[str], seed: int, samples: int = SAMPLES) -> list[ScenarioData]:
    """The learner's scenarios of a stream of ``specs`` at stream seed ``seed`` (cached)."""
    args = cli.build_parser().parse_args(
        ["divergence", "--stream", ",".join(specs), "--seed", str(seed)]
        + ["--samples", str(samples), "--stride", str(STRIDE), "--quiet"]
    )
    return learner_stream(cli._stream_parts(args))


def pinned_spec(base: str, **values: float) -> str:
    """``base`` (``source:name``) with ``values`` set and every other parameter that a seed would
    vary at its default: one variant, whatever the seed."""
    source, name = base.split(":")
    params = scenario_def(source, name, {}).params
    pinned = {p.name: p.default for p in params if p.vary} | values
    return f"{base}?" + "&".join(f"{key}={value}" for key, value in pinned.items())


def _named(data: ScenarioData, name: str) -> ScenarioData:
    return replace(data, name=name)


def pair_seconds(config: div.DivergenceConfig, n_windows: int = 6000, seed: int = 0) -> dict:
    """One weighted CKLD of two synthetic scenarios of ``n_windows`` windows at 6,000 cases each
    (the figure was 66 s before the batched fit), MDNs included."""
    config = replace(config, max_cases=PAIR_CASES)
    frames = config.obs_frames + config.fut_frames
    cases = [
        div.build_cases(*synthetic_windows(traffic, n_windows, frames, seed + i), config, seed + i)
        for i, traffic in enumerate((HIGHWAY, ROUNDABOUT))
    ]
    started = time.perf_counter()
    estimates = div.fit_scenarios(cases, config, [seed, seed + 1], ["highway", "roundabout"])
    fitted = time.perf_counter()
    measured = div.measure_divergence(estimates[0], estimates[1:], config, seed)
    finished = time.perf_counter()
    return {
        "pair6k_best_epoch": [list(e.best_epoch) for e in estimates],
        "pair6k_seconds": round(finished - started, 2),
        "pair6k_fit_seconds": round(fitted - started, 2),
        "pair6k_monte_carlo_seconds": round(finished - fitted, 2),
        "pair6k_weighted_ckld": _spread(measured.weighted, 0),
        "pair6k_cases": [len(c) for c in cases],
    }


def _spread(spread: div.Spread, *index: int) -> dict:
    """``{"mean", "low", "high"}`` of one entry of a Spread, nats."""
    return {key: round(float(getattr(spread, key)[index]), 3) for key in ("mean", "low", "high")}


def matrix_figures(config: div.DivergenceConfig, seed: int = 0) -> dict:
    """The 4-scenario matrix at 7,000 cases each, timed from the cases to the matrix (every
    repeat's MDN and Monte-Carlo pass), and its Monte-Carlo convergence: the same MDNs with
    twice the draws."""
    data = scenarios(list(MATRIX_SPECS), seed)
    capped = replace(config, max_cases=MATRIX_CASES)
    cases = [
        div.build_cases(
            np.concatenate([d.train.obs.numpy(), d.train.fut.numpy()], axis=2),
            d.train.mask.numpy(),
            capped,
            seed + i,
        )
        for i, d in enumerate(data)
    ]
    started = time.perf_counter()
    estimates = div.fit_scenarios(
        cases, capped, [seed + i for i in range(len(data))], [d.name for d in data]
    )
    matrix = div.ckld_matrix(estimates, capped, seed)
    seconds = time.perf_counter() - started
    twice = div.ckld_matrix(estimates, replace(capped, n_mc=2 * capped.n_mc), seed)
    off = ~np.eye(len(data), dtype=bool)
    once, doubled = matrix.weighted.mean[off], twice.weighted.mean[off]
    return {
        "matrix4_seconds": round(seconds, 2),
        "matrix4_scenarios": [d.name for d in data],
        "matrix4_cases": [len(c) for c in cases],
        "matrix4_weighted_ckld": matrix.weighted.mean.round(3).tolist(),
        "matrix4_weighted_ckld_interval": matrix.weighted.intervals(3),
        "matrix4_heldout_nll": [round(float(np.mean(e.heldout_nll)), 3) for e in estimates],
        "matrix4_converged": [all(e.converged) for e in estimates],
        "matrix4_best_epoch": [list(e.best_epoch) for e in estimates],
        "mc_convergence": round(float((np.abs(once - doubled) / np.abs(doubled)).max()), 5),
    }


def shift_figures(config: div.DivergenceConfig, seed: int = 0) -> dict:
    """The calibration family's weighted CKLDs to its first variant and the noise floor between
    two seeds of one variant."""
    specs = [pinned_spec(SHIFT_SPEC, **{SHIFT_PARAMETER: value}) for value in SHIFT_VALUES]
    family = scenarios(specs, seed)
    twins = [
        _named(data, f"{spec} (seed {seed + 1})")
        for spec, data in zip(
            (specs[0], specs[-1]), scenarios([specs[0], specs[-1]], seed + 1), strict=True
        )
    ]
    n = len(family)
    measured = divergence_between([*family, *twins], config, seed)
    weighted = np.asarray(measured["weighted_ckld"])
    interval = np.asarray(measured["weighted_ckld_interval"])
    to_first = weighted[1:n, 0]
    floor, other_floor = interval[n, 0], interval[n + 1, n - 1]
    shifted_lows = interval[1:n, 0, 0]
    return {
        "shift_family": specs,
        "shift_weighted_ckld_to_first": to_first.round(3).tolist(),
        "shift_weighted_ckld_interval": interval[1:n, 0].round(3).tolist(),
        "shift_spearman": report.spearman(_shifts(SHIFT_VALUES), to_first.tolist()),
        "noise_floor": {
            "weighted_ckld": round(float(weighted[n, 0]), 3),
            "interval": floor.round(3).tolist(),
            "zero_shift_pair": specs[-1],
            "zero_shift_pair_weighted_ckld": round(float(weighted[n + 1, n - 1]), 3),
            "zero_shift_pair_interval": other_floor.round(3).tolist(),
            "overlaps_zero_shift_pair": bool(
                floor[0] <= other_floor[1] and other_floor[0] <= floor[1]
            ),
            "below_every_shift": bool(floor[1] < shifted_lows.min()),
        },
        "shift_converged": measured["converged"],
    }


def _shifts(values: tuple[float, ...]) -> list[float]:
    """Each later variant's distance from the first along the family's parameter."""
    return [abs(value - values[0]) for value in values[1:]]


def forgetting_figures(config: div.DivergenceConfig, seed: int = 0) -> dict:
    """Experiment I on its family: the weighted CKLD of each later variant to the first, and per
    base model the first variant's forgetting after training on each of them."""
    specs = [
        pinned_spec(FORGETTING_SPEC, **{FORGETTING_PARAMETER: value}) for value in FORGETTING_VALUES
    ]
    family = scenarios(specs, seed)
    measured = divergence_between(family, config, seed)
    to_first = np.asarray(measured["weighted_ckld"])[1:, 0]
    forgetting = {model: _forgetting(family, model, seed) for model in FORGETTING_MODELS}
    return {
        "forgetting_family": specs,
        "forgetting_weighted_ckld_to_first": to_first.round(3).tolist(),
        "forgetting_weighted_ckld_interval": np.asarray(measured["weighted_ckld_interval"])[1:, 0]
        .round(3)
        .tolist(),
        "forgetting_shift_spearman": report.spearman(_shifts(FORGETTING_VALUES), to_first.tolist()),
        "forgetting": forgetting,
        "forgetting_spearman": {
            model: report.spearman(to_first.tolist(), runs["ade_increase"])
            for model, runs in forgetting.items()
        },
    }


def _forgetting(family: list[ScenarioData], model: str, seed: int) -> dict:
    """Experiment I with base model ``model``: the first variant's test ADE (m) after vanilla
    training on it, constant velocity's beside it, and its increase after then training on each
    other variant."""
    cfg = TrainConfig(
        strategy="vanilla",
        model=model,
        optimizer=FORGETTING_OPTIMIZER,
        epochs=FORGETTING_EPOCHS,
        seed=seed,
    )
    increases = []
    with tempfile.TemporaryDirectory() as scratch:
        for j, other in enumerate(family[1:], start=2):
            metrics = train_stream([family[0], other], cfg, Path(scratch) / f"d1_d{j}")
            increases.append(round(metrics["ade"][1][0] - metrics["ade"][0][0], 5))
    return {
        "first_ade": round(metrics["ade"][0][0], 4),
        "first_cv_ade": round(metrics["cv_ade"][0], 4),
        "ade_increase": increases,
    }


def source_figures(config: div.DivergenceConfig, seed: int = 0) -> dict:
    """highway-env merge vs SUMO roundabout against two highway-env merges."""
    merge, roundabout = scenarios(["highway:merge", "sumo:roundabout"], seed)
    other_merge = _named(scenarios(["highway:merge"], seed + 1)[0], "highway:merge (seed 1)")
    measured = divergence_between([merge, other_merge, roundabout], config, seed)
    merges, across = measured["weighted_ckld_interval"][0][1:]
    return {
        "merge_vs_merge": {"weighted_ckld": measured["weighted_ckld"][0][1], "interval": merges},
        "merge_vs_roundabout": {
            "weighted_ckld": measured["weighted_ckld"][0][2],
            "interval": across,
        },
        "source_vs_source_ok": bool(across[0] > merges[1]),
    }


def measure(parts: tuple[str, ...] = PARTS, seed: int = 0) -> dict:
    """The figures of ``parts``, each target beside its figure; ``load_average`` (1 min, at the
    start), ``torch_threads`` and ``gemm_fp32_gflops`` (the machine's fp32 GEMM throughput at
    the start and at the end) say under what conditions the seconds were measured."""
    config = div.DivergenceConfig()
    figures: dict = {
        "load_average": os.getloadavg()[0],
        "torch_threads": torch.get_num_threads(),
        "gemm_fp32_gflops": [round(gemm_gflops(), 1)],
        "repeats": config.repeats,
        "n_mc": config.n_mc,
    }
    if "pair" in parts:
        figures |= pair_seconds(config, seed=seed)
    if "matrix" in parts:
        figures |= matrix_figures(config, seed)
    if "shift" in parts:
        figures |= shift_figures(config, seed)
    if "forgetting" in parts:
        figures |= forgetting_figures(config, seed)
    if "sources" in parts:
        figures |= source_figures(config, seed)
    figures["gemm_fp32_gflops"].append(round(gemm_gflops(), 1))
    figures["targets"] = TARGETS
    return figures


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``--part`` (repeatable): measure only those parts."""
    parser.add_argument("--part", action="append", choices=PARTS, help="measure only this part")


def run(args: argparse.Namespace) -> dict:
    """``python -m bench divergence``: the figures of ``measure()``."""
    return measure(tuple(args.part or PARTS))
