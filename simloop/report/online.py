"""Online run reports: one ``simloop.loop`` run over a stream of scenario segments.

``check_online_metrics`` is the schema check of an online run's metrics (the stress report
checks each of its runs with it too); ``stress_summary`` reduces a run to its forgetting, BWT
and held-out/online ADE figures (metres), shown in the online report and stored per run by the
stress report; ``write_online_report`` writes into its ``out_dir``: ``report.md``,
``forgetting_curve.png`` (when the run made a held-out evaluation), ``online_ade.png`` (when a
prediction was scored at a logging tick) and ``memory_per_segment.png`` (when a segment
allocated memory); ``online_summary`` is the run as plain text for the terminal.

The metrics are a ``simloop.metrics.OnlineMetrics`` (its fields and units are there), which
``check_online_metrics`` checks in full. Keys read: ``online`` (per scenario ``ade``, ``fde``,
``cv_ade``, ``cv_fde``, ``gated_ade``, ``predictions``, ``cv_predictions``, ``scored_agents``,
``train_steps``, ``windows``,
``holdout_windows``, ``sim_seconds``), ``segments`` (``scenario``, ``spec``, ``seed``,
``start_tick``, ``end_tick``, ``ticks``, ``memory``, ``weighted_ckld``,
``divergence_fallback``), ``forgetting_curve`` (``tick``, ``sim_time``, ``current``, ``ade``,
``cv_ade``), ``online_curve`` (``tick``, ``sim_time``, ``scenario``, ``ade``, ``cv_ade``),
``realtime_factor``, ``sim_seconds``, ``seconds``, ``rerun_seconds``, ``rerun_share``,
``faults`` (``simulator_restarts``, ``sink_failures``), ``train_steps``, ``skipped_steps``,
``projections``, ``qp_failures``, ``interrupted``, ``rss_mb`` and ``config.train.strategy``.
Errors in metres, times in seconds (a tick is ``FRAME_SECONDS``), weighted CKLD in nats, memory
in samples.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dgsm.metrics import backward_transfer
from dgsm.metrics import forgetting as metrics_forgetting
from dgsm.trainer import TrainConfig
from scenarios.tracks import FRAME_SECONDS
from simloop.errors import SimloopError
from simloop.metrics import OnlineMetrics, StressFigures
from simloop.report.common import (
    CV_NOTE,
    DEFAULT_STYLE,
    REPORT_FILE,
    ReportStyle,
    check_required_keys,
    check_typed,
    ckld_pairs_text,
    colormap,
    format_table,
    in_order,
    markdown_image,
    mean_or_none,
    new_figure,
    pairs_text,
    plain_table,
    required_keys,
    save_png,
    stream_label,
    write_markdown,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

FORGETTING_CURVE_PNG = "forgetting_curve.png"
ONLINE_ADE_PNG = "online_ade.png"
SEGMENT_MEMORY_PNG = "memory_per_segment.png"
ONLINE_REQUIRED_KEYS = required_keys(OnlineMetrics)
"""The keys of ``simloop.metrics.OnlineMetrics``, in its order."""
ONLINE_UNITS_NOTE = (
    "Units: ADE and FDE, forgetting and BWT in metres (m); simulated and wall-clock times in "
    "seconds (s); weighted CKLD in nats; memory in samples. Online ADE/FDE are prequential: "
    "each prediction is scored once its 4 s future has happened, before the learner trains on "
    "it. Held-out ADE is measured periodically and at each scenario's end on held-out windows of "
    "every scenario seen. " + CV_NOTE
)
ONLINE_FORGETTING_NOTE = (
    "Earlier scenarios are those seen before, other than the scenario running at the end. "
    "Forgetting of j = its last held-out ADE - its lowest held-out ADE from its first "
    "measurement up to (not including) the last one, m; positive means forgotten. BWT = mean "
    "over earlier scenarios j of (held-out ADE of j at the end of its own first segment - last "
    "held-out ADE of j), m, Lopez-Paz and Ranzato's (GEM) BWT on negative error: negative means "
    "the error grew (forgetting), positive means later learning helped."
)


def check_online_metrics(metrics: object, where: str) -> dict:
    """``metrics`` of an online run after checking it is a ``simloop.metrics.OnlineMetrics``:
    every key of the type and of its entries there, each value of its field's type
    (``common.check_typed``), and ``config.train.strategy`` a string; SimloopError otherwise."""
    check_required_keys(metrics, OnlineMetrics, where, "online metrics")
    config = metrics["config"]
    train = config.get("train") if isinstance(config, Mapping) else None
    if not (isinstance(train, Mapping) and isinstance(train.get("strategy"), str)):
        raise SimloopError(f"{where}: key 'config' must hold train.strategy (a string)")
    check_typed(metrics, OnlineMetrics, where)
    return dict(metrics)


# The run on the time axis and the held-out ADE history of each scenario.


@dataclass(frozen=True)
class Span:
    """One segment of the stream on the time axis (s); ``recorded`` is False if interrupted."""

    number: int
    scenario: str
    start: float
    end: float
    fallback: bool
    recorded: bool


@dataclass(frozen=True)
class _Holdout:
    """Held-out ADE history of one scenario (m; None where never measured); ``last_cv`` is
    CV's held-out ADE at the same (last) measurement."""

    first: float | None
    lowest_before_last: float | None
    at_first_segment_end: float | None
    last: float | None
    last_cv: float | None = None

    history: tuple[float, ...] = ()

    @property
    def forgetting(self) -> float | None:
        """``dgsm.metrics.forgetting`` of the held-out ADE history, m."""
        return metrics_forgetting(self.history)

    @property
    def backward_transfer(self) -> float | None:
        """Held-out ADE at the end of the scenario's first segment minus the last one, m
        (``dgsm.metrics.backward_transfer``: negative means the error grew)."""
        return backward_transfer(self.at_first_segment_end, self.last)


def online_strategy(metrics: Mapping) -> str:
    """The run's strategy name (config.train.strategy)."""
    return metrics["config"]["train"]["strategy"]


def online_predictor(metrics: Mapping) -> str:
    """The run's predictor (config.train.predictor; the default one for runs written before
    it was an option)."""
    return metrics["config"]["train"].get("predictor", TrainConfig.predictor)


def online_label(metrics: Mapping) -> str:
    """The run's strategy, and its predictor where that is not the default one."""
    predictor = online_predictor(metrics)
    strategy = online_strategy(metrics)
    return strategy if predictor == TrainConfig.predictor else f"{strategy}, predictor {predictor}"


def online_names(metrics: Mapping) -> list[str]:
    """Every scenario the run saw, in order of first appearance."""
    return in_order(
        [
            *(s["scenario"] for s in metrics["segments"]),
            *metrics["online"],
            *(p["current"] for p in metrics["forgetting_curve"]),
            *(name for p in metrics["forgetting_curve"] for name in p["ade"]),
            *(p["scenario"] for p in metrics["online_curve"]),
        ]
    )


def _interrupted_scenario(metrics: Mapping) -> str | None:
    """The scenario an interrupted run was in when it stopped (its segment is not recorded)."""
    if not metrics["interrupted"]:
        return None
    recorded = {s["scenario"] for s in metrics["segments"]}
    unrecorded = [name for name in metrics["online"] if name not in recorded]
    if unrecorded:
        return unrecorded[-1]
    end = metrics["segments"][-1]["end_tick"] if metrics["segments"] else 0
    later = [(p["tick"], p["current"]) for p in metrics["forgetting_curve"] if p["tick"] >= end]
    later += [(p["tick"], p["scenario"]) for p in metrics["online_curve"] if p["tick"] >= end]
    return max(later)[1] if later else None


def spans(metrics: Mapping) -> list[Span]:
    """The segments on the time axis, plus the cut-short one of an interrupted run."""
    found = [
        Span(
            number + 1,
            s["scenario"],
            s["start_tick"] * FRAME_SECONDS,
            s["end_tick"] * FRAME_SECONDS,
            s["divergence_fallback"],
            True,
        )
        for number, s in enumerate(metrics["segments"])
    ]
    running = _interrupted_scenario(metrics)
    start = found[-1].end if found else 0.0
    if running is not None and metrics["sim_seconds"] > start:
        found.append(
            Span(len(found) + 1, running, start, float(metrics["sim_seconds"]), False, False)
        )
    return found


def _final_scenario(metrics: Mapping) -> str | None:
    """The scenario running at the end of the run (None if the run saw none)."""
    found = spans(metrics)
    if found:
        return found[-1].scenario
    curve = metrics["forgetting_curve"]
    return curve[-1]["current"] if curve else None


def holdout_matrix(
    metrics: Mapping, names: Sequence[str], key: str = "ade"
) -> tuple[np.ndarray, np.ndarray]:
    """(ticks [p], held-out ``key`` (ade, or cv_ade for CV) [p, scenarios] in m, NaN where not
    measured)."""
    curve = metrics["forgetting_curve"]
    column = {name: j for j, name in enumerate(names)}
    values = np.full((len(curve), len(names)), np.nan)
    for row, point in enumerate(curve):
        for name, ade in point[key].items():
            values[row, column[name]] = ade
    return np.array([p["tick"] for p in curve], dtype=np.int64), values


def _holdout_histories(metrics: Mapping, names: Sequence[str]) -> dict[str, _Holdout]:
    """Per scenario: first, lowest before the last, end of its first segment and last ADE (m)."""
    ticks, values = holdout_matrix(metrics, names)
    _, cv = holdout_matrix(metrics, names, "cv_ade")
    first_segment = {}
    for segment in metrics["segments"]:
        first_segment.setdefault(segment["scenario"], segment)
    histories = {}
    for j, name in enumerate(names):
        measured = np.flatnonzero(np.isfinite(values[:, j]))
        if not len(measured):
            histories[name] = _Holdout(None, None, None, None)
            continue
        column = values[measured, j]
        segment = first_segment.get(name)
        at_end = None
        if segment is not None:
            inside = (ticks[measured] >= segment["start_tick"]) & (
                ticks[measured] < segment["end_tick"]
            )
            if inside.any():
                at_end = float(column[np.flatnonzero(inside)[-1]])
        histories[name] = _Holdout(
            first=float(column[0]),
            lowest_before_last=float(column[:-1].min()) if len(column) > 1 else None,
            at_first_segment_end=at_end,
            last=float(column[-1]),
            last_cv=float(cv[measured[-1], j]) if np.isfinite(cv[measured[-1], j]) else None,
            history=tuple(float(v) for v in column),
        )
    return histories


def stress_summary(metrics: dict) -> StressFigures:
    """Forgetting, BWT and held-out/online ADE figures of one online run (all in metres).

    ``forgetting[j]`` = last held-out ADE of j minus its lowest held-out ADE before that last
    measurement (positive means forgotten); ``bwt`` = mean over earlier scenarios j of (held-out
    ADE at the end of j's first segment minus the last one of j), GEM's sign: negative means the
    error grew. Earlier scenarios are all seen but the one running at the end. Means skip
    scenarios without a value (None if none).
    The ``*_cv_ade`` figures are constant velocity's on the same windows.
    """
    metrics = check_online_metrics(metrics, "stress figures")
    names = online_names(metrics)
    histories = _holdout_histories(metrics, names)
    final = _final_scenario(metrics)
    earlier = [name for name in names if name != final]
    forgetting = {name: histories[name].forgetting for name in earlier}
    transfer = {name: histories[name].backward_transfer for name in earlier}
    final_ade = {name: h.last for name, h in histories.items() if h.last is not None}
    final_cv = {name: h.last_cv for name, h in histories.items() if h.last_cv is not None}
    return {
        "strategy": online_strategy(metrics),
        "stream": [s["scenario"] for s in metrics["segments"]],
        "final_scenario": final,
        "earlier_scenarios": earlier,
        "forgetting": forgetting,
        "mean_forgetting": mean_or_none(forgetting.values()),
        "bwt_per_scenario": transfer,
        "bwt": mean_or_none(transfer.values()),
        "final_holdout_ade": final_ade,
        "mean_final_holdout_ade": mean_or_none(final_ade.values()),
        "final_holdout_cv_ade": final_cv,
        "mean_final_holdout_cv_ade": mean_or_none(final_cv.values()),
        "mean_online_ade": mean_or_none(s["ade"] for s in metrics["online"].values()),
        "mean_online_cv_ade": mean_or_none(s["cv_ade"] for s in metrics["online"].values()),
        "interrupted": metrics["interrupted"],
    }


# Figures.


def scenario_colours(names: Sequence[str], style: ReportStyle) -> dict[str, tuple]:
    """One palette colour per scenario, in order of first appearance."""
    colours = colormap(style.palette)
    return {name: colours(k % colours.N) for k, name in enumerate(names)}


def shade_spans(
    ax, found: Sequence[Span], colour_of: Mapping[str, tuple], style: ReportStyle
) -> None:
    """Shade each segment in its scenario's colour, mark its start and label it at the top."""
    for span in found:
        ax.axvspan(
            span.start,
            span.end,
            color=colour_of[span.scenario],
            alpha=0.12,
            linewidth=0,
            hatch="//" if span.fallback or not span.recorded else None,
        )
        ax.axvline(span.start, color="grey", linewidth=0.6, linestyle=":")
        note = " (fallback)" if span.fallback else "" if span.recorded else " (interrupted)"
        ax.text(
            span.start,
            0.98,
            f" s{span.number} {style.short(span.scenario)}{note}",
            transform=ax.get_xaxis_transform(),
            rotation=90,
            va="top",
            ha="left",
            fontsize=7,
        )


def _finish_timeline(ax, metrics: Mapping, found: Sequence[Span], ylabel: str, title: str) -> None:
    """Simulated time on x from 0 to the end of the run (s), ``ylabel`` on y from 0 up,
    ``title`` with the run's strategy, and the legend."""
    end = max([float(metrics["sim_seconds"]), *(s.end for s in found)])
    ax.set_xlim(0.0, max(end, FRAME_SECONDS))
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel(ylabel)
    ax.set_ylim(bottom=0.0)
    ax.set_title(f"{title}: {online_label(metrics)}", fontsize=10)
    ax.legend(fontsize=7, loc="best")


CV_LINE = {"linestyle": "--", "linewidth": 1.0, "marker": "x", "markersize": 4}
"""How a CV (constant-velocity) reference line is drawn, in its scenario's colour (the markers
show a single measurement too)."""


GATED_LINE = {"linestyle": ":", "linewidth": 1.5}
"""How the online ADE of the delivered paths (the CV gate's blend) is drawn."""


def _cv_legend_entry(ax) -> None:
    """One legend entry "CV" for the dashed reference lines (drawn in each scenario's colour)."""
    ax.plot([], [], color="grey", label="CV (dashed, per scenario)", **CV_LINE)


def row_means(values: np.ndarray) -> np.ndarray:
    """Mean of each row's finite entries (NaN for a row without any)."""
    finite = np.isfinite(values)
    counts = finite.sum(axis=1)
    sums = np.where(finite, values, 0.0).sum(axis=1)
    return np.divide(sums, counts, out=np.full(len(values), np.nan), where=counts > 0)


def _timeline(
    metrics: Mapping, names: Sequence[str], style: ReportStyle
) -> tuple[Figure, Axes, list[Span], dict[str, tuple]]:
    """A wide one-panel figure over simulated time with the run's segments shaded: the figure,
    its axes, the segments and each scenario's colour."""
    figure = new_figure(style, 1.5 * style.figure_width, style.figure_height)
    ax = figure.subplots()
    found = spans(metrics)
    colour_of = scenario_colours(names, style)
    shade_spans(ax, found, colour_of, style)
    return figure, ax, found, colour_of


def forgetting_curve_figure(metrics: Mapping, names: Sequence[str], style: ReportStyle) -> Figure:
    """Held-out ADE of every scenario (and their mean) against simulated time, segments shaded;
    CV's held-out ADE of each scenario dashed in its colour."""
    figure, ax, found, colour_of = _timeline(metrics, names, style)
    times = np.array([p["sim_time"] for p in metrics["forgetting_curve"]], dtype=float)
    _, values = holdout_matrix(metrics, names)
    _, cv = holdout_matrix(metrics, names, "cv_ade")
    for j, name in enumerate(names):
        measured = np.isfinite(values[:, j])
        if measured.any():
            ax.plot(
                times[measured],
                values[measured, j],
                marker="o",
                markersize=3,
                color=colour_of[name],
                label=style.short(name),
            )
        baseline = np.isfinite(cv[:, j])
        if baseline.any():
            ax.plot(times[baseline], cv[baseline, j], color=colour_of[name], **CV_LINE)
    ax.plot(
        times,
        row_means(values),
        color="black",
        linestyle="-.",
        linewidth=1.0,
        label="mean over scenarios seen",
    )
    _cv_legend_entry(ax)
    _finish_timeline(ax, metrics, found, "held-out ADE (m)", "Forgetting curve")
    return figure


def online_ade_figure(metrics: Mapping, names: Sequence[str], style: ReportStyle) -> Figure:
    """Running online ADE of the current scenario against simulated time, one colour each;
    CV's running online ADE on the same agents dashed."""
    figure, ax, found, colour_of = _timeline(metrics, names, style)
    labelled: set[str] = set()
    curve = metrics["online_curve"]
    breaks = [
        0,
        *(k for k in range(1, len(curve)) if curve[k]["scenario"] != curve[k - 1]["scenario"]),
        len(curve),
    ]
    for start, stop in zip(breaks[:-1], breaks[1:], strict=True):
        name = curve[start]["scenario"]
        times = [p["sim_time"] for p in curve[start:stop]]
        ax.plot(
            times,
            [p["ade"] for p in curve[start:stop]],
            marker="o",
            markersize=3,
            color=colour_of[name],
            label=None if name in labelled else style.short(name),
        )
        ax.plot(times, [p["cv_ade"] for p in curve[start:stop]], color=colour_of[name], **CV_LINE)
        ax.plot(
            times, [p["gated_ade"] for p in curve[start:stop]], color=colour_of[name], **GATED_LINE
        )
        labelled.add(name)
    if curve:
        _cv_legend_entry(ax)
        ax.plot([], [], color="grey", label="gated: delivered (dotted)", **GATED_LINE)
    _finish_timeline(
        ax, metrics, found, "online ADE so far, current scenario (m)", "Online (prequential) ADE"
    )
    return figure


def _segment_memory_figure(metrics: Mapping, names: Sequence[str], style: ReportStyle) -> Figure:
    """Grouped bars: memory samples allocated to each past scenario at the end of each segment."""
    segments = metrics["segments"]
    past = [name for name in names if any(name in s["memory"] for s in segments)]
    figure = new_figure(
        style, max(style.figure_width, 0.9 * len(segments) + 2.0), style.figure_height
    )
    ax = figure.subplots()
    colour_of = scenario_colours(names, style)
    groups = np.arange(len(segments))
    width = 0.8 / len(past)
    for number, name in enumerate(past):
        ax.bar(
            groups + (number - (len(past) - 1) / 2) * width,
            [s["memory"].get(name, 0) for s in segments],
            width,
            color=colour_of[name],
            label=style.short(name),
        )
    ax.set_xticks(
        groups,
        [f"s{k + 1} {style.short(s['scenario'])}" for k, s in enumerate(segments)],
        fontsize=7,
        rotation=30,
        ha="right",
        rotation_mode="anchor",
    )
    ax.set_xlabel("segment (current scenario)")
    ax.set_ylabel("memory allocated to the past scenario (samples)")
    ax.set_title(f"Memory per past scenario: {online_label(metrics)}", fontsize=10)
    ax.legend(fontsize=7, title="past scenario", title_fontsize=7)
    return figure


# Report sections.


def _online_plots(
    metrics: Mapping, names: Sequence[str], out_dir: Path, style: ReportStyle
) -> list[str]:
    """Write the run's PNGs (those it has data for); the text of each plot or of its absence."""
    plots = []
    if metrics["forgetting_curve"]:
        png = save_png(
            forgetting_curve_figure(metrics, names, style), out_dir / FORGETTING_CURVE_PNG, style
        )
        plots.append(
            "Held-out ADE of every scenario seen against simulated time; shaded bands are the "
            "segments (hatched: divergence fallback or interrupted).\n\n"
            + markdown_image("forgetting curve", png)
        )
    else:
        plots.append(
            "No forgetting curve: the run made no held-out evaluation (it was shorter "
            "than one evaluation period)."
        )
    if metrics["online_curve"]:
        png = save_png(online_ade_figure(metrics, names, style), out_dir / ONLINE_ADE_PNG, style)
        plots.append(
            "Running online ADE of the current scenario.\n\n"
            + markdown_image("online ADE over time", png)
        )
    else:
        plots.append("No online ADE curve: no prediction was scored at a logging tick.")
    if any(m > 0 for s in metrics["segments"] for m in s["memory"].values()):
        png = save_png(
            _segment_memory_figure(metrics, names, style), out_dir / SEGMENT_MEMORY_PNG, style
        )
        plots.append(
            "Memory allocated to each past scenario at the end of each segment.\n\n"
            + markdown_image("memory per past scenario", png)
        )
    return plots


def _online_summary_rows(metrics: Mapping, figures: Mapping, style: ReportStyle) -> list[list[str]]:
    """Quantity/value rows of an online run's summary."""
    faults = metrics["faults"]
    rows = [
        ["strategy", online_strategy(metrics)],
        ["predictor", online_predictor(metrics)],
        [
            "stream",
            stream_label(
                [
                    f"s{s.number} {s.scenario}" + ("" if s.recorded else " (interrupted)")
                    for s in spans(metrics)
                ]
            )
            or "-",
        ],
        ["simulated time (s)", style.seconds(metrics["sim_seconds"])],
        ["wall-clock time (s)", style.seconds(metrics["seconds"])],
        ["realtime factor (simulated s per wall s)", style.ratio(metrics["realtime_factor"])],
        ["Rerun logging (s)", style.seconds(metrics["rerun_seconds"])],
        [
            "Rerun share of wall time (%)",
            f"{100 * metrics['rerun_share']:.{style.percent_digits}f}",
        ],
        ["simulator restarts", str(faults["simulator_restarts"])],
        ["sink failures", str(faults["sink_failures"])],
        ["train steps (skipped)", f"{metrics['train_steps']} ({metrics['skipped_steps']})"],
        ["gradient projections", str(metrics["projections"])],
        ["QP failures", str(metrics["qp_failures"])],
        ["mean online ADE over scenarios (m)", style.metres(figures["mean_online_ade"])],
        ["mean online CV ADE over scenarios (m)", style.metres(figures["mean_online_cv_ade"])],
        ["mean last held-out ADE (m)", style.metres(figures["mean_final_holdout_ade"])],
        ["mean last held-out CV ADE (m)", style.metres(figures["mean_final_holdout_cv_ade"])],
        ["mean forgetting (m)", style.signed_metres(figures["mean_forgetting"])],
        ["BWT (m, - = error grew)", style.signed_metres(figures["bwt"])],
        ["interrupted", "yes" if metrics["interrupted"] else "no"],
    ]
    if metrics["rss_mb"]:
        rows.append(["peak resident memory (MB)", f"{max(metrics['rss_mb']):.1f}"])
    return rows


def _online_score_rows(
    metrics: Mapping, names: Sequence[str], style: ReportStyle
) -> list[list[str]]:
    """Per scenario: online ADE/FDE beside CV's, predictions, scored agents, train steps,
    windows, time."""
    rows = []
    for name in names:
        score = metrics["online"].get(name)
        if score is None:
            continue
        rows.append(
            [
                name,
                style.metres(score["ade"]),
                style.metres(score["cv_ade"]),
                style.versus(score["ade"], score["cv_ade"]),
                style.metres(score["gated_ade"]),
                style.metres(score["fde"]),
                style.metres(score["cv_fde"]),
                str(score["predictions"]),
                str(score["cv_predictions"]),
                str(score["scored_agents"]),
                str(score["train_steps"]),
                str(score["windows"]),
                str(score["holdout_windows"]),
                style.seconds(score["sim_seconds"]),
            ]
        )
    return rows


def _online_scores_section(metrics: Mapping, names: Sequence[str], style: ReportStyle) -> str:
    """The Online error per scenario section."""
    return "## Online error per scenario\n\nSummed over all visits of a scenario.\n\n" + (
        format_table(
            [
                "scenario",
                "online ADE (m)",
                "online CV ADE (m)",
                "ADE / CV",
                "gated ADE (m)",
                "online FDE (m)",
                "online CV FDE (m)",
                "predictions",
                "CV-gated predictions",
                "scored agents",
                "train steps",
                "training windows",
                "held-out windows",
                "simulated (s)",
            ],
            _online_score_rows(metrics, names, style),
        )
    )


def _segment_rows(metrics: Mapping, style: ReportStyle) -> list[list[str]]:
    """Per segment: spec, seed, start and length (s), memory, weighted CKLD, fallback."""
    rows = []
    for span in spans(metrics):
        if not span.recorded:
            rows.append(
                [
                    f"s{span.number} {span.scenario}",
                    "(interrupted, not recorded)",
                    "",
                    style.seconds(span.start),
                    style.seconds(span.end - span.start),
                    "",
                    "",
                    "",
                    "",
                ]
            )
            continue
        segment = metrics["segments"][span.number - 1]
        memory = segment["memory"]
        rows.append(
            [
                f"s{span.number} {span.scenario}",
                segment["spec"],
                str(segment["seed"]),
                style.seconds(span.start),
                style.seconds(segment["ticks"] * FRAME_SECONDS),
                pairs_text(list(memory), list(memory.values()), lambda m: str(int(m))),
                str(int(sum(memory.values()))),
                ckld_pairs_text(
                    list(segment["weighted_ckld"]),
                    list(segment["weighted_ckld"].values()),
                    [segment["weighted_ckld_interval"].get(p) for p in segment["weighted_ckld"]],
                    style,
                ),
                "yes: equal allocation" if segment["divergence_fallback"] else "no",
            ]
        )
    return rows


def _segments_section(metrics: Mapping, style: ReportStyle) -> str:
    """The Segments section: memory and weighted CKLD allocated at each segment's end."""
    return (
        "## Segments\n\nMemory and weighted CKLD to each past scenario as allocated at the end "
        "of the segment; with a divergence fallback the CKLD was unreliable and memory was split "
        "equally.\n\n"
        + format_table(
            [
                "segment",
                "spec",
                "seed",
                "start (s)",
                "simulated (s)",
                "memory per past scenario (samples)",
                "memory total (samples)",
                "weighted CKLD (nats)",
                "divergence fallback",
            ],
            _segment_rows(metrics, style),
        )
    )


def _holdout_rows(
    metrics: Mapping, names: Sequence[str], figures: Mapping, style: ReportStyle
) -> list[list[str]]:
    """Per scenario: first, lowest, end-of-first-segment and last held-out ADE (with CV's
    beside the last), forgetting, BWT."""
    histories = _holdout_histories(metrics, names)
    rows = []
    for name in names:
        history = histories[name]
        earlier = name in figures["earlier_scenarios"]
        rows.append(
            [
                name if earlier else f"{name} (current at the end)",
                style.metres(history.first),
                style.metres(history.lowest_before_last),
                style.metres(history.at_first_segment_end),
                style.metres(history.last),
                style.metres(history.last_cv),
                style.versus(history.last, history.last_cv),
                style.signed_metres(history.forgetting) if earlier else "",
                style.signed_metres(history.backward_transfer) if earlier else "",
            ]
        )
    return rows


def _holdout_section(
    metrics: Mapping, names: Sequence[str], figures: Mapping, style: ReportStyle
) -> str:
    """The Held-out ADE at the end of the run section (or a note that none was measured)."""
    title = "## Held-out ADE at the end of the run\n\n"
    if not metrics["forgetting_curve"]:
        return title + "No held-out evaluation was made."
    return (
        f"{title}Last measurement at "
        f"{style.seconds(metrics['forgetting_curve'][-1]['sim_time'])} s of simulated "
        f"time.\n\n"
        + format_table(
            [
                "scenario",
                "first held-out ADE (m)",
                "lowest before the last (m)",
                "at the end of its first segment (m)",
                "last held-out ADE (m)",
                "last held-out CV ADE (m)",
                "last ADE / CV",
                "forgetting (m)",
                "BWT term (m)",
            ],
            _holdout_rows(metrics, names, figures, style),
        )
    )


def write_online_report(metrics: dict, out_dir: Path, style: ReportStyle = DEFAULT_STYLE) -> Path:
    """Write ``out_dir/report.md`` and its PNGs for one online run; returns the report's path."""
    metrics = check_online_metrics(metrics, "online report")
    figures = stress_summary(metrics)
    names = online_names(metrics)
    out_dir = Path(out_dir)
    plots = _online_plots(metrics, names, out_dir, style)
    sections = [
        f"# Online run report: {online_label(metrics)}",
        ONLINE_UNITS_NOTE + " " + ONLINE_FORGETTING_NOTE,
    ]
    if metrics["interrupted"]:
        sections.append(
            "**Interrupted**: the run was stopped early; the segment it was in is cut short and "
            "has no memory or CKLD record."
        )
    sections += [
        "## Summary\n\n"
        + format_table(["quantity", "value"], _online_summary_rows(metrics, figures, style)),
        _online_scores_section(metrics, names, style),
        _segments_section(metrics, style),
        _holdout_section(metrics, names, figures, style),
        "## Plots\n\n" + "\n\n".join(plots),
    ]
    return write_markdown(out_dir / REPORT_FILE, sections)


def online_summary(metrics: dict, style: ReportStyle = DEFAULT_STYLE) -> str:
    """A compact plain-text table of an online run for the terminal (metres, seconds)."""
    metrics = check_online_metrics(metrics, "online summary")
    figures = stress_summary(metrics)
    names = online_names(metrics)
    rows = [
        [
            name,
            style.metres(score["ade"]),
            style.metres(score["cv_ade"]),
            style.metres(score["gated_ade"]),
            style.metres(score["fde"]),
            style.metres(score["cv_fde"]),
            str(score["predictions"]),
            str(score["train_steps"]),
            style.metres(figures["final_holdout_ade"].get(name)),
            style.metres(figures["final_holdout_cv_ade"].get(name)),
        ]
        for name in names
        if (score := metrics["online"].get(name)) is not None
    ]
    table = plain_table(
        [
            "scenario",
            "ADE m",
            "CV ADE m",
            "gated ADE m",
            "FDE m",
            "CV FDE m",
            "predictions",
            "train steps",
            "held-out ADE m",
            "held-out CV ADE m",
        ],
        rows,
    )
    faults = metrics["faults"]
    footer = (
        f"realtime factor {style.ratio(metrics['realtime_factor'])} "
        f"({style.seconds(metrics['sim_seconds'])} s simulated in "
        f"{style.seconds(metrics['seconds'])} s); faults: {faults['simulator_restarts']} "
        f"simulator restarts, {faults['sink_failures']} sink failures; mean forgetting "
        f"{style.signed_metres(figures['mean_forgetting']) or 'n/a'} m, BWT "
        f"{style.signed_metres(figures['bwt']) or 'n/a'} m (negative = error grew); CV = "
        "constant velocity on the same windows, gated = what was delivered (model and CV "
        "blended by their recent errors), held-out = last evaluation"
    )
    title = (
        f"{online_label(metrics)} online: "
        + (stream_label([s["scenario"] for s in metrics["segments"]]) or "no segment finished")
        + (" (interrupted)" if metrics["interrupted"] else "")
    )
    return "\n".join([title, table, footer])
