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
from simloop import report
from simloop.errors import SimloopError

Log = Callable[[str], None]


def task_name(samples: SampleSet) -> str:
    """The learner's name for the scenario of a one-scenario SampleSet: ``source:name``."""
    spec = samples.specs[0]
    return spec.split("?", 1)[0] if spec else samples.scenarios[0]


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


def experiment_forgetting(
    scenarios: list[ScenarioData], cfg: TrainConfig, out: Path, log: Log | None = None
) -> Path:
    """Experiment I: for d1 then each d_j, vanilla forgetting of d1 against their weighted CKLD."""
    if len(scenarios) < 2:
        raise SimloopError("experiment forgetting needs a stream of at least two scenarios")
    runs = []
    first = scenarios[0]
    div_cfg = _divergence_config(cfg, first)
    for j, other in enumerate(scenarios[1:], start=2):
        if other.name == first.name:
            if log:
                log(f"d{j} is {other.name} again, the same scenario as d1: no pair")
            continue
        pair_dir = out / f"d1_d{j}"
        metrics = train_stream([first, other], replace(cfg, strategy="vanilla"), pair_dir, log=log)
        measured = divergence_between([first, other], div_cfg, cfg.seed, log)
        metrics["weighted_ckld"][1] = [measured["weighted_ckld"][1][0]]
        metrics["weighted_ckld_interval"][1] = [measured["weighted_ckld_interval"][1][0]]
        metrics["divergence_fallback"][1] = not measured["reliable"]
        metrics["ckld"] = measured["ckld"]
        write_json(pair_dir / report.METRICS_FILE, metrics)
        runs.append(metrics)
    if not runs:
        raise SimloopError("experiment forgetting: every later scenario is d1 again")
    return report.write_forgetting_report(runs, out)


def experiment_memory(
    scenarios: list[ScenarioData],
    cfg: TrainConfig,
    out: Path,
    sizes: Sequence[int] = (0, 100, 500, 1000),
    log: Log | None = None,
) -> Path:
    """Experiment II: GSM with 0/100/500/1,000 memory samples per past scenario."""
    runs = []
    for size in sizes:
        strategy = "vanilla" if size == 0 else "gsm"
        run_cfg = replace(cfg, strategy=strategy, memory_per_task=size or None)
        metrics = train_stream(
            scenarios, run_cfg, out / f"memory_{size}", log=log, extra={"memory_per_task": size}
        )
        metrics["memory_per_task"] = size
        runs.append(metrics)
    return report.write_memory_report(runs, out)


def experiment_compare(
    scenarios: list[ScenarioData],
    cfg: TrainConfig,
    out: Path,
    strategies: Sequence[str] = ("vanilla", "joint", "gsm", "dgsm"),
    log: Log | None = None,
) -> Path:
    """Experiment III: strategies side by side on the same stream and seed."""
    runs = [
        train_stream(scenarios, replace(cfg, strategy=name), out / name, log=log)
        for name in strategies
    ]
    return report.write_compare_report(runs, out)


def _divergence_config(cfg: TrainConfig, data: ScenarioData) -> div.DivergenceConfig:
    """The divergence config a training config implies for this stream's window lengths."""
    return cfg.divergence.for_windows(data.train.obs_frames, data.train.fut_frames)
