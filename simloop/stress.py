"""Stress-testing forgetting: the same scenarios and seeds under stream perturbations, several
strategies on each, compared in one report.

Perturbations of a stream d1, d2, ..., dn:
- ``abrupt``: the stream as given, each switch immediate;
- ``recurring``: d1, d2, ..., dn, then d1 again (does a strategy keep or regain d1?);
- ``most_divergent_next``: d1 first, then always the remaining scenario whose weighted CKLD to
  the current one is largest (measured on windows generated offline);
- ``drift``: max(n, DRIFT_STEPS) steps of gradual drift from d1's variant to another variant
  of d1 (its parameters for the next seed), numeric parameters interpolated;
- ``conflict``: d1, d1 mirrored, d2, d2 mirrored, ...: each scenario followed by the same
  traffic (the same seed) on the other side of the road (``mirror``), which asks for the
  opposite turns and lane changes from every position the first one taught.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import torch

from dgsm.online import OnlineConfig
from dgsm.trainer import TrainConfig
from scenarios.seeds import derive_seed
from scenarios.spec import SOURCES, Spec
from scenarios.stream import Stream, StreamItem, cached_samples, endless_variants
from scenarios.windows import WindowConfig
from simloop import report
from simloop.errors import SimloopError
from simloop.executor import ExecutorConfig
from simloop.learn import divergence_between, learner_stream
from simloop.loop import LoopConfig, run_online
from simloop.progress import ProgressBar
from simloop.sweep import Sweep
from simloop.viz import VizConfig

PERTURBATIONS = ("abrupt", "recurring", "most_divergent_next", "drift", "conflict")
SERIAL_RERUN_MODES = ("spawn", "serve")
"""Rerun modes that show one run in one viewer, so a sweep with them runs one run at a time."""
DRIFT_STEPS = 4
"""Drift takes at least this many steps from the first variant to the second."""
Log = Callable[[str], None]


def most_divergent_order(
    stream: Stream,
    seed: int,
    train: TrainConfig,
    options: dict[str, str],
    samples: int = 1_500,
    log: Log | None = None,
) -> list[int]:
    """Stream positions ordered greedily: d1, then the most divergent remaining one, and so on."""
    cfg = WindowConfig(samples_per_scenario=samples)
    parts = [
        cached_samples(item.spec, item_seed, cfg, options)[0]
        for item, item_seed in zip(stream.items, stream.seeds(seed), strict=True)
    ]
    scenarios = learner_stream(parts)
    first = scenarios[0].train
    div_cfg = train.divergence.for_windows(first.obs_frames, first.fut_frames)
    weighted = divergence_between(scenarios, div_cfg, seed, log)["weighted_ckld"]
    order, left = [0], list(range(1, len(scenarios)))
    while left:
        nxt = max(left, key=lambda j: weighted[order[-1]][j])
        order.append(nxt)
        left.remove(nxt)
    return order


def perturbed_variants(
    name: str,
    stream: Stream,
    seed: int,
    train: TrainConfig,
    options: dict[str, str],
    log: Log | None = None,
) -> list[tuple[Spec, int]]:
    """The (spec, seed) sequence of one perturbation of ``stream``."""
    items = list(zip((i.spec for i in stream.items), stream.seeds(seed), strict=True))
    if name == "abrupt":
        return items
    if name == "recurring":
        return [*items, items[0]]
    if name == "most_divergent_next":
        return [items[i] for i in most_divergent_order(stream, seed, train, options, log=log)]
    if name == "drift":
        first, first_seed = items[0]
        ends = Stream(
            (StreamItem(first, first_seed), StreamItem(first, derive_seed(first_seed, 1)))
        )
        steps = max(len(items), DRIFT_STEPS)
        drift = endless_variants(ends, "drift", seed, drift_steps=steps)
        return [next(drift) for _ in range(steps + 1)]
    if name == "conflict":
        return [pair for spec, seed in items for pair in ((spec, seed), (spec.mirrored(), seed))]
    raise SimloopError(f"unknown perturbation {name!r}; valid: {', '.join(PERTURBATIONS)}")


def stress_run(
    folder: Path,
    variants: list[tuple[Spec, int]],
    loop_cfg: LoopConfig,
    train: TrainConfig,
    online: OnlineConfig,
    options: dict[str, str],
    sources: dict[str, str],
    rerun: str,
    seed: int,
    name: str,
    threads: int,
) -> None:
    """One online run of a stress sweep into ``folder`` (a job for the executor: ``sources``
    are the stream's sources as the driver registered them, ``threads`` torch's threads).
    Raises KeyboardInterrupt when the run was interrupted, so that no partial run is kept."""
    SOURCES.update(sources)
    torch.set_num_threads(threads)
    metrics, _ = run_online(
        iter(variants),
        loop_cfg,
        train,
        online,
        VizConfig(mode=rerun, out_dir=folder, seed=seed, recording_name=name),
        options,
        label=name,
        warn=lambda message: warnings.warn(message, RuntimeWarning, stacklevel=1),
    )
    if metrics["interrupted"]:
        raise KeyboardInterrupt


def stress_sweep(
    stream: Stream,
    perturbations: Sequence[str],
    strategies: Sequence[str],
    seed: int,
    loop_cfg: LoopConfig,
    train: TrainConfig,
    online: OnlineConfig,
    options: dict[str, str] | None = None,
    rerun: str = "off",
    threads: int = 1,
    log: Log | None = None,
) -> Sweep:
    """Every perturbation with every strategy, each an online run in ``<p>/<s>/``."""
    options = options or {}
    log = log or (lambda message: None)
    for name in perturbations:
        if name not in PERTURBATIONS:
            raise SimloopError(
                f"--perturbations: unknown {name!r}; valid: {', '.join(PERTURBATIONS)}"
            )
    sources = {item.spec.source: SOURCES[item.spec.source] for item in stream.items}
    jobs, names, folders, descriptions = [], [], [], []
    for name in perturbations:
        variants = perturbed_variants(name, stream, seed, train, options, log)
        log(f"{name}: {' -> '.join(str(spec) for spec, _ in variants)}")
        for strategy in strategies:
            run_train = replace(train, strategy=strategy)
            job = (variants, loop_cfg, run_train, online, options, sources, rerun, seed, name)
            jobs.append((*job, threads))
            names.append(f"{name}/{strategy}")
            folders.append(Path(name) / strategy)
            descriptions.append(job)
    return Sweep(stress_run, jobs, names, folders, descriptions)


def run_stress(
    sweep: Sweep,
    out: Path,
    executor: ExecutorConfig,
    rerun: str = "off",
    use_cache: bool = True,
    log: Log | None = None,
    progress: ProgressBar | None = None,
) -> Path:
    """Run a ``stress_sweep`` into ``out`` and write the stress report over its runs
    (``out/report.md``, ``out/stress.json``); returns the report's path. ``rerun``: the
    sweep's Rerun mode (a live viewer shows one run at a time). Ctrl-C stops the runs still
    going and reports those that finished before re-raising it."""
    if rerun in SERIAL_RERUN_MODES and not executor.serial:
        if log:
            log(f"--rerun {rerun}: one viewer, so one run at a time")
        executor = ExecutorConfig(1)
    try:
        sweep.run(out, executor, use_cache, log, progress)
    finally:
        runs: dict[str, dict[str, dict]] = {}
        for folder, metrics in sweep.finished(out).items():
            runs.setdefault(folder.parent.name, {})[folder.name] = metrics
        if runs:
            report.write_stress_report(runs, out)
    return out / report.REPORT_FILE
