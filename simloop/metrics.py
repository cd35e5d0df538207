"""The metrics of an online run (``metrics.json`` of ``simloop run|demo``, one per stress run),
as types: ``simloop.loop.loop_metrics`` produces an ``OnlineMetrics`` and
``simloop.report.online.check_online_metrics`` checks one against these types;
``simloop.report.online.stress_summary`` reduces one to ``StressFigures`` (``stress.json``).

Its own module, imported by both, because ``simloop.loop`` imports ``simloop.report``. Errors
in metres (m), times in seconds (s; a tick is ``scenarios.tracks.FRAME_SECONDS``), weighted
CKLD in nats, memory in samples; a scenario is named ``source:name``.
"""

from __future__ import annotations

from typing import Any, TypedDict

MEASURED_KEYS = frozenset(
    {"realtime_factor", "seconds", "rerun_seconds", "rerun_share", "rss_mb", "divergence_timing"}
    | {"train_seconds", "seconds_per_epoch"}
)
"""Top-level keys of an online or offline run's metrics that measure the machine (wall time,
memory), not the run: the same command with the same seed gives the same metrics but these."""


def reproducible(metrics: dict) -> dict:
    """``metrics`` without its ``MEASURED_KEYS``: what the same command and seed reproduce."""
    return {key: value for key, value in metrics.items() if key not in MEASURED_KEYS}


class OnlineScore(TypedDict):
    """Online (prequential) figures of one scenario, summed over its visits: each prediction
    is scored once its future has happened, before the learner trains on it."""

    ade: float | None
    """Mean ADE of the model over the scored agents, m; null before any agent was scored."""
    fde: float | None
    """Mean FDE of the model, m."""
    cv_ade: float | None
    """Mean ADE of constant velocity on the same agents and futures, m."""
    cv_fde: float | None
    """Mean FDE of constant velocity, m."""
    gated_ade: float | None
    """Mean ADE of what was delivered: the CV gate's blend of the model's and CV's paths (the
    model's alone with ``cv_gate`` off), m."""
    gated_fde: float | None
    """Mean FDE of what was delivered, m."""
    predictions: int
    """Ticks with a batched prediction, count."""
    cv_predictions: int
    """Of those, predictions in which CV's paths had the larger share, count."""
    scored_agents: int
    """Agents whose prediction was scored, count."""
    train_steps: int
    """Optimiser steps taken while in the scenario, count."""
    windows: int
    """Training scenes added (``--train-agents all``: of every simulated agent whose window
    ended in a training block; ``perceived``: the ego's scored scene), count."""
    holdout_windows: int
    """Windows held out for evaluation, count."""
    sim_seconds: float
    """Simulated time spent in the scenario, s."""


class Segment(TypedDict):
    """One stretch of the stream: a scenario variant from start to end (an interrupted run's
    last stretch ends where it was stopped)."""

    index: int
    """Position in the stream, from 0."""
    scenario: str
    """The scenario's name, ``source:name``."""
    spec: str
    """The spec it ran, parameters included."""
    seed: int
    """The variant's seed."""
    start_tick: int
    """First tick of the segment (ticks count over the whole run)."""
    block_ticks: int
    """Length of its held-out and training blocks, ticks."""
    params: dict[str, Any]
    """Every parameter value of the variant (given or drawn)."""
    end_tick: int
    """Tick after its last one."""
    ticks: int
    """Ticks it ran."""
    memory: dict[str, int]
    """Memory samples allocated to each past scenario at its end, samples."""
    weighted_ckld: dict[str, float]
    """Weighted CKLD to each past scenario at its end, nats (mean over the divergence repeats)."""
    weighted_ckld_interval: dict[str, list[float]]
    """[low, high] of each weighted CKLD over the repeats, nats."""
    divergence_fallback: bool
    """True where the CKLD was unreliable and memory was split equally."""
    divergence_cases: int
    """Divergence cases (traffic windows) the learner has seen, count."""
    allocation_tick: int | None
    """The tick until which the traffic was measured for the allocation in effect at its end
    (null: no measurement yet, memory split equally)."""


class HoldoutPoint(TypedDict):
    """A point of the forgetting curve: a held-out evaluation of every scenario seen."""

    tick: int
    """Tick of the evaluation."""
    sim_time: float
    """Simulated time of the evaluation, s."""
    current: str
    """The scenario running then."""
    ade: dict[str, float]
    """Held-out ADE of the model per scenario with held-out windows, m."""
    cv_ade: dict[str, float]
    """Held-out ADE of constant velocity on the same windows, m."""


class OnlinePoint(TypedDict):
    """A point of the online curve: the running online ADE of the current scenario."""

    tick: int
    """Tick of the point."""
    sim_time: float
    """Simulated time, s."""
    scenario: str
    """The scenario running."""
    ade: float
    """Online ADE of the model in it so far, m."""
    cv_ade: float
    """Online ADE of constant velocity on the same agents so far, m."""
    gated_ade: float
    """Online ADE of what was delivered (the CV gate's blend) so far, m."""


class Faults(TypedDict):
    """Faults the run survived."""

    simulator_restarts: int
    """Simulator runs restarted after a fault, count."""
    sink_failures: int
    """Rerun logging calls that failed, count."""


class DivergenceTiming(TypedDict):
    """Where the divergence measurements ran and what they cost the loop (the machine's
    figures: a measurement takes effect at the same tick however long it took)."""

    in_worker: bool
    """True where the MDN fits ran in a worker process beside the loop."""
    waits: int
    """Ticks at which the loop waited for a measurement that was due and not done, count."""
    wait_seconds: float
    """Wall-clock time of those waits, s."""
    worker_faults: int
    """Divergence workers that died (their measurement was made in the loop's process), count."""


class OnlineRunConfig(TypedDict):
    """The options of the run."""

    loop: dict[str, Any]
    """``asdict(simloop.loop.LoopConfig)``."""
    train: dict[str, Any]
    """``asdict(dgsm.trainer.TrainConfig)``; ``strategy`` names the learner's strategy."""
    online: dict[str, Any]
    """``asdict(dgsm.online.OnlineConfig)``."""
    stream: str
    """The stream's label (a perturbation's name in stress runs; may be empty)."""


class OnlineMetrics(TypedDict):
    """An online run's metrics."""

    online: dict[str, OnlineScore]
    """Online figures per scenario."""
    segments: list[Segment]
    """The finished segments, in order."""
    forgetting_curve: list[HoldoutPoint]
    """Every held-out evaluation, in order."""
    online_curve: list[OnlinePoint]
    """The running online ADE at logging ticks, in order."""
    realtime_factor: float
    """Simulated seconds per wall-clock second."""
    sim_seconds: float
    """Simulated time, s."""
    seconds: float
    """Wall-clock time, s."""
    rerun_seconds: float
    """Wall-clock time spent logging to Rerun, s."""
    rerun_share: float
    """``rerun_seconds`` over the wall-clock time (a fraction, 0 to 1)."""
    faults: Faults
    """Faults the run survived."""
    train_steps: int
    """Optimiser steps over the run, count."""
    skipped_steps: int
    """Steps skipped for a non-finite loss or gradient, count."""
    projections: int
    """Gradient projections, count."""
    qp_failures: int
    """Projections whose quadratic programme failed, count."""
    divergence_timing: DivergenceTiming
    """Where the divergence was measured and how long the loop waited for it."""
    interrupted: bool
    """True when the run was stopped early (Ctrl-C, SIGTERM or SIGHUP)."""
    rss_mb: list[float]
    """Resident memory of the process at each held-out evaluation, MB (2**20 bytes)."""
    config: OnlineRunConfig
    """The options of the run."""


class StressFigures(TypedDict):
    """What one stress run (a perturbation under a strategy) is reduced to in ``stress.json``.
    Means skip scenarios without a value and are null when none has one."""

    strategy: str
    """The run's strategy."""
    stream: list[str]
    """The scenario of each segment, in order."""
    final_scenario: str | None
    """The scenario running at the end."""
    earlier_scenarios: list[str]
    """Every scenario seen but the final one."""
    forgetting: dict[str, float | None]
    """Per earlier scenario: its last held-out ADE minus the lowest before it, m (positive:
    forgotten)."""
    mean_forgetting: float | None
    """Mean of ``forgetting``, m."""
    bwt_per_scenario: dict[str, float | None]
    """Per earlier scenario: held-out ADE at the end of its first segment minus the last one,
    m (GEM's sign: negative means the error grew)."""
    bwt: float | None
    """Mean of ``bwt_per_scenario``, m."""
    final_holdout_ade: dict[str, float]
    """The last held-out ADE per scenario, m."""
    mean_final_holdout_ade: float | None
    """Mean of ``final_holdout_ade``, m."""
    final_holdout_cv_ade: dict[str, float]
    """Constant velocity's last held-out ADE per scenario, m."""
    mean_final_holdout_cv_ade: float | None
    """Mean of ``final_holdout_cv_ade``, m."""
    mean_online_ade: float | None
    """Mean over scenarios of the online ADE, m."""
    mean_online_cv_ade: float | None
    """Mean over scenarios of constant velocity's online ADE, m."""
    interrupted: bool
    """True when the run was stopped early."""
