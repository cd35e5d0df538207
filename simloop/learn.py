"""Glue between scenarios and dgsm: sample sets become the learner's scenarios; train, measure
divergence and run the paper's experiments on any stream."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from dgsm import divergence as div
from dgsm import seeds
from dgsm.data import Scenes
from dgsm.seeds import derived_seed
from dgsm.trainer import ContinualRunner, OfflineMetrics, ScenarioData, TrainConfig
from scenarios.cache import write_json
from scenarios.samples import SampleSet
from scenarios.spec import task_of
from simloop import report
from simloop.errors import SimloopError
from simloop.executor import ExecutorConfig
from simloop.sweep import Sweep

Log = Callable[[str], None]


def task_name(samples: SampleSet) -> str:
    """The learner's name for the scenario of a one-scenario SampleSet (``task_of`` its spec)."""
    spec = samples.specs[0]
    return task_of(spec) if spec else samples.scenarios[0]


def scenario_data(samples: SampleSet, name: str, device: str = "cpu") -> ScenarioData:
    """The train/val/test Scenes of one scenario's samples (focal agent first)."""

    def split(which: str) -> Scenes:
        dense = samples.dense(samples.split_indices(which))
        return Scenes.from_positions(dense.positions, dense.mask, samples.obs_frames, device)

    return ScenarioData(name, split("train"), split("val"), split("test"))


def learner_stream(parts: Sequence[SampleSet], device: str = "cpu") -> list[ScenarioData]:
    """One ScenarioData per stream item, named ``source:name`` (a recurring scenario repeats)."""
    return [scenario_data(p, task_name(p), device) for p in parts]


def train_stream(
    scenarios: list[ScenarioData],
    cfg: TrainConfig,
    out: Path,
    resume: bool = False,
    log: Log | None = None,
    epoch_progress=None,
    extra: dict | None = None,
) -> OfflineMetrics:
    """Run one strategy over the stream; writes ``out/metrics.json`` (an ``OfflineMetrics``,
    its ``config`` with ``extra``) and ``out/report.md``."""
    runner = ContinualRunner(scenarios, cfg, log=log, epoch_progress=epoch_progress)
    metrics = runner.run(out, resume=resume)
    metrics["config"] = metrics["config"] | (extra or {})
    write_json(out / report.METRICS_FILE, metrics)
    report.write_run_report(metrics, out)
    return metrics


def divergence_between(
    scenarios: list[ScenarioData], cfg: div.DivergenceConfig, seed: int, log: Log | None = None
) -> dict:
    """CKLD matrix and weighted CKLD (nats) between the scenarios, from their training windows,
    each entry the mean over ``cfg.repeats`` MDN fits with its interval.

    ``ckld[i][j]`` = CKLD(p_i || p_j); ``weighted_ckld[i][j]`` weighs scenario i as the
    current one (w_c) against j (w_r); ``*_interval[i][j]`` = [low, high], the central
    ``cfg.interval`` of the repeats. All MDNs are fitted together; ``heldout_nll``,
    ``converged`` and ``best_epoch`` (per repeat) say how each scenario's fits went,
    ``mc_change`` how far each weighted CKLD moves between half and all of its Monte-Carlo
    draws.
    """
    cases = []
    for i, data in enumerate(scenarios):
        positions = np.concatenate([data.train.obs.numpy(), data.train.fut.numpy()], axis=2)
        mask = data.train.mask.numpy()
        cases.append(div.build_cases(positions, mask, cfg, derived_seed(seed, seeds.CASES, i)))
    n = len(scenarios)
    if log:
        log(f"fitting {n * cfg.repeats} MDNs ({n} scenarios x {cfg.repeats} repeats) together")
    estimates = div.fit_scenarios(
        cases,
        cfg,
        [derived_seed(seed, seeds.ESTIMATES, i) for i in range(n)],
        [data.name for data in scenarios],
    )
    if log:
        log(f"Monte-Carlo CKLD between {n} scenarios, {cfg.n_mc} draws per condition")
    matrix = div.ckld_matrix(estimates, cfg, derived_seed(seed, seeds.DIVERGENCE_MATRIX))
    ckld, weighted = matrix.ckld, matrix.weighted
    return {
        "scenarios": [s.name for s in scenarios],
        "cases": [len(c) for c in cases],
        "ckld": ckld.mean.round(5).tolist(),
        "ckld_interval": ckld.intervals(),
        "weighted_ckld": weighted.mean.round(5).tolist(),
        "weighted_ckld_interval": weighted.intervals(),
        "weights": {"current": cfg.weight_current, "past": cfg.weight_past},
        "repeats": cfg.repeats,
        "interval": cfg.interval,
        "heldout_nll": [round(float(np.mean(e.heldout_nll)), 5) for e in estimates],
        "converged": [all(e.converged) for e in estimates],
        "best_epoch": [list(e.best_epoch) for e in estimates],
        "mc_change": round(float(matrix.mc_change.max()), 5),
        "mc_converged": bool(matrix.mc_change.max() <= cfg.mc_tolerance),
        "reliable": all(e.reliable for e in estimates),
        "min_cases": cfg.min_cases,
    }


def forgetting_pair_run(
    folder: Path, first: ScenarioData, other: ScenarioData, cfg: TrainConfig
) -> None:
    """One pair of experiment I into ``folder``: vanilla on d1 then d_j, and their weighted
    CKLD (a job for the executor)."""
    metrics = train_stream([first, other], replace(cfg, strategy="vanilla"), folder)
    measured = divergence_between([first, other], _divergence_config(cfg, first), cfg.seed)
    metrics["weighted_ckld"][1] = [measured["weighted_ckld"][1][0]]
    metrics["weighted_ckld_interval"][1] = [measured["weighted_ckld_interval"][1][0]]
    metrics["divergence_fallback"][1] = not measured["reliable"]
    metrics["ckld"] = measured["ckld"]
    write_json(folder / report.METRICS_FILE, metrics)


def stream_run(folder: Path, scenarios: list[ScenarioData], cfg: TrainConfig, extra: dict) -> None:
    """One strategy over the stream into ``folder`` (a job for the executor)."""
    train_stream(scenarios, cfg, folder, extra=extra)


def forgetting_sweep(
    scenarios: list[ScenarioData], cfg: TrainConfig, log: Log | None = None
) -> Sweep:
    """Experiment I's runs: for d1 then each d_j, vanilla forgetting of d1 against their
    weighted CKLD, one run per pair in ``d1_d<j>/``."""
    if len(scenarios) < 2:
        raise SimloopError("experiment forgetting needs a stream of at least two scenarios")
    first = scenarios[0]
    jobs, names, folders = [], [], []
    for j, other in enumerate(scenarios[1:], start=2):
        if other.name == first.name:
            if log:
                log(f"d{j} is {other.name} again, the same scenario as d1: no pair")
            continue
        jobs.append((first, other, cfg))
        names.append(f"d1 {first.name} -> d{j} {other.name}")
        folders.append(Path(f"d1_d{j}"))
    if not jobs:
        raise SimloopError("experiment forgetting: every later scenario is d1 again")
    return Sweep(forgetting_pair_run, jobs, names, folders, jobs)


def memory_sweep(
    scenarios: list[ScenarioData], cfg: TrainConfig, sizes: Sequence[int] = (0, 100, 500, 1000)
) -> Sweep:
    """Experiment II's runs: GSM with each of ``sizes`` memory samples per past scenario (0:
    vanilla), in ``memory_<size>/``."""
    jobs = [
        (
            scenarios,
            replace(cfg, strategy="vanilla" if size == 0 else "gsm", memory_per_task=size or None),
            {"memory_per_task": size},
        )
        for size in sizes
    ]
    names = [f"memory {size}" for size in sizes]
    return Sweep(stream_run, jobs, names, [Path(f"memory_{size}") for size in sizes], jobs)


def compare_sweep(
    scenarios: list[ScenarioData],
    cfg: TrainConfig,
    strategies: Sequence[str] = ("vanilla", "joint", "gsm", "dgsm"),
) -> Sweep:
    """Experiment III's runs: the strategies side by side on the same stream and seed."""
    jobs = [(scenarios, replace(cfg, strategy=name), {}) for name in strategies]
    return Sweep(stream_run, jobs, list(strategies), [Path(n) for n in strategies], jobs)


EXPERIMENTS = {
    "forgetting": report.write_forgetting_report,
    "memory": report.write_memory_report,
    "compare": report.write_compare_report,
}
"""Each experiment's report, written over the metrics of its sweep's runs."""


def run_experiment(
    which: str,
    sweep: Sweep,
    out: Path,
    executor: ExecutorConfig | None = None,
    log: Log | None = None,
    progress=None,
) -> Path:
    """Run experiment ``which``'s ``sweep`` (``forgetting_sweep``, ``memory_sweep`` or
    ``compare_sweep``) into ``out`` and write its report; returns the report's path."""
    sweep.run(out, executor or ExecutorConfig(1), log=log, progress=progress)
    runs = list(sweep.finished(out).values())
    if which == "memory":  # the size each run was given (its ``extra``)
        for metrics in runs:
            metrics["memory_per_task"] = metrics["config"]["memory_per_task"]
    return EXPERIMENTS[which](runs, out)


def _divergence_config(cfg: TrainConfig, data: ScenarioData) -> div.DivergenceConfig:
    """The divergence config a training config implies for this stream's window lengths."""
    return cfg.divergence.for_windows(data.train.obs_frames, data.train.fut_frames)
