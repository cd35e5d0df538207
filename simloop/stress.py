"""Stress-testing forgetting: the same scenarios and seeds under stream perturbations, several
strategies on each, compared in one report.

Perturbations of a stream d1, d2, ..., dn:
- ``abrupt``: the stream as given, each switch immediate;
- ``recurring``: d1, d2, ..., dn, then d1 again (does a strategy keep or regain d1?);
- ``most_divergent_next``: d1 first, then always the remaining scenario whose weighted CKLD to
  the current one is largest (measured on windows generated offline);
- ``drift``: max(n, DRIFT_STEPS) steps of gradual drift from d1's variant to another variant
  of d1 (its parameters for the next seed), numeric parameters interpolated.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

from dgsm.online import OnlineConfig
from dgsm.trainer import TrainConfig
from scenarios.seeds import derive_seed
from scenarios.spec import Spec
from scenarios.stream import Stream, StreamItem, cached_samples, endless_variants
from scenarios.windows import WindowConfig
from simloop import report
from simloop.errors import SimloopError
from simloop.learn import divergence_between, learner_stream
from simloop.loop import LoopConfig, run_online
from simloop.viz import VizConfig

PERTURBATIONS = ("abrupt", "recurring", "most_divergent_next", "drift")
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
    raise SimloopError(f"unknown perturbation {name!r}; valid: {', '.join(PERTURBATIONS)}")


def run_stress(
    stream: Stream,
    perturbations: Sequence[str],
    strategies: Sequence[str],
    seed: int,
    loop_cfg: LoopConfig,
    train: TrainConfig,
    online: OnlineConfig,
    out: Path,
    options: dict[str, str] | None = None,
    rerun: str = "off",
    log: Log | None = None,
    warn: Log | None = None,
) -> Path:
    """Every perturbation with every strategy, each an online run in ``out/<p>/<s>/``; returns
    the stress report (``out/report.md``, ``out/stress.json``)."""
    options = options or {}
    log = log or (lambda message: None)
    for name in perturbations:
        if name not in PERTURBATIONS:
            raise SimloopError(
                f"--perturbations: unknown {name!r}; valid: {', '.join(PERTURBATIONS)}"
            )
    runs: dict[str, dict[str, dict]] = {}
    for name in perturbations:
        variants = perturbed_variants(name, stream, seed, train, options, log)
        log(f"{name}: {' -> '.join(str(spec) for spec, _ in variants)}")
        for strategy in strategies:
            log(f"  {strategy}")
            run_dir = out / name / strategy
            metrics, _ = run_online(
                iter(copy.deepcopy(variants)),
                loop_cfg,
                replace(train, strategy=strategy),
                online,
                VizConfig(mode=rerun, out_dir=run_dir, seed=seed, recording_name=name),
                options,
                log,
                name,
                warn,
            )
            runs.setdefault(name, {})[strategy] = metrics
            if metrics["interrupted"]:
                return report.write_stress_report(runs, out)
    return report.write_stress_report(runs, out)
