"""Experiments I-III: reports that compare several offline runs (each checked like a run report).

Files written (each function into its own ``out_dir``):
  * ``write_forgetting_report`` (Experiment I, forgetting against traffic divergence):
    ``report.md`` and ``forgetting_vs_wckld.png`` (when any run measured a weighted CKLD);
  * ``write_memory_report`` (Experiment II, memory per past scenario): ``report.md``,
    ``memory.png``;
  * ``write_compare_report`` (Experiment III, strategies compared): ``report.md``,
    ``compare.png``.

Metrics keys read, on top of those ``offline.check_metrics`` checks: ``strategy``,
``scenarios``; Experiment I ``ade``, ``fde``, ``cv_ade``, ``cv_fde`` of the first two
scenarios, ``weighted_ckld`` and ``divergence_fallback``; Experiments II and III the averages
(``avg_ade``, ``avg_fde``, ``avg_min_ade``, ``avg_min_fde``, ``cv_ade``, ``cv_fde``), ``bwt``,
``allocation``, ``seconds_per_epoch``, ``memory_samples_used`` and ``train_seconds``. Errors in
metres, weighted CKLD in nats, times in seconds, memory in samples.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from simloop.errors import SimloopError
from simloop.report.common import (
    BWT_NOTE,
    DEFAULT_STYLE,
    INTERVAL_LABEL,
    REPORT_FILE,
    UNITS_NOTE,
    LineFit,
    ReportStyle,
    colormap,
    fit_line,
    format_table,
    in_order,
    label_axes,
    label_points,
    markdown_image,
    mean,
    new_figure,
    save_png,
    spearman,
    stream_label,
    two_panel_figure,
    write_markdown,
)
from simloop.report.offline import (
    AVERAGE_HEADERS,
    AVERAGE_KEYS,
    CV_OF_AVERAGE,
    ERROR_LABELS,
    FORGETTING_PNG,
    average_cells,
    check_metrics,
    cv_average,
    last_row,
    run_label,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

MEMORY_PNG = "memory.png"
COMPARE_PNG = "compare.png"


def _checked_runs(runs: Sequence[dict], experiment: str) -> list[dict]:
    """Every run checked, with errors naming ``runs[k]``; SimloopError for an empty list."""
    if not runs:
        raise SimloopError(f"{experiment}: no runs given")
    return [check_metrics(run, f"{experiment}: runs[{k}]") for k, run in enumerate(runs)]


def _unique(keys: Sequence[object], experiment: str, what: Callable[[object], str]) -> None:
    """SimloopError naming the two runs when two share ``key``."""
    first: dict[object, int] = {}
    for k, key in enumerate(keys):
        if key in first:
            raise SimloopError(
                f"{experiment}: runs[{first[key]}] and runs[{k}] are both {what(key)}; "
                f"give one run each"
            )
        first[key] = k


# Experiment I: forgetting of d1 after d_j against their weighted CKLD.


@dataclass(frozen=True)
class PairForgetting:
    """Experiment I, one run: d1 then d_j; errors in metres, weighted CKLD in nats."""

    strategy: str
    first: str
    second: str
    ade_before: float
    ade_after: float
    fde_before: float
    fde_after: float
    weighted_ckld: float | None
    reliable: bool
    cv_ade: float | None = None
    cv_fde: float | None = None
    """CV (constant-velocity) ADE and FDE of d1's test windows, metres."""
    ckld_interval: tuple[float, float] | None = None
    """[low, high] of the weighted CKLD over the divergence repeats, nats."""

    @property
    def forgetting_ade(self) -> float:
        """ADE of d1 after learning d_j minus right after learning d1, metres."""
        return self.ade_after - self.ade_before

    @property
    def forgetting_fde(self) -> float:
        """FDE of d1 after learning d_j minus right after learning d1, metres."""
        return self.fde_after - self.fde_before


def _checked_pair_runs(runs: Sequence[dict], experiment: str) -> list[dict]:
    """The runs checked, each a distinct strategy on d1 then d_j that finished d_j."""
    runs = _checked_runs(runs, experiment)
    for k, run in enumerate(runs):
        names = run["scenarios"]
        if len(names) < 2 or names[0] == names[1]:
            raise SimloopError(
                f"{experiment}: runs[{k}] ({run_label(run)}) must start with two different "
                f"scenarios d1 then d_j"
            )
        if run["ade"][1][1] is None:
            raise SimloopError(f"{experiment}: runs[{k}] ({run_label(run)}) never finished d_j")
    _unique(
        [(r["strategy"], r["scenarios"][0], r["scenarios"][1]) for r in runs],
        experiment,
        lambda key: f"{key[0]} on {key[1]} then {key[2]}",
    )
    return runs


def _ckld_of(run: dict) -> tuple[float, bool, tuple[float, float] | None] | None:
    """A run's weighted CKLD of d_j to d1, whether it is reliable and its interval (None if it
    measured none)."""
    if not run["weighted_ckld"][1]:
        return None
    intervals = run["weighted_ckld_interval"][1]
    return (
        float(run["weighted_ckld"][1][0]),
        not run["divergence_fallback"][1],
        tuple(intervals[0]) if intervals else None,
    )


def _measured_ckld(runs: Sequence[dict]) -> dict[tuple[str, str], tuple]:
    """Per pair (d1, d_j): a weighted CKLD some run measured, whether it is reliable and its
    interval (a reliable one preferred)."""
    measured: dict[tuple[str, str], tuple] = {}
    for run in runs:
        entry = _ckld_of(run)
        if entry is not None:
            pair = (run["scenarios"][0], run["scenarios"][1])
            if pair not in measured or (entry[1] and not measured[pair][1]):
                measured[pair] = entry
    return measured


def forgetting_pairs(runs: Sequence[dict]) -> list[PairForgetting]:
    """Experiment I rows: per run, d1's forgetting after d_j (m) and their weighted CKLD (nats).

    d1 and d_j are each run's first two scenarios. A run that measured no weighted CKLD (e.g.
    vanilla) takes it from another run of the same pair that did; a pair without any stays None.
    """
    runs = _checked_pair_runs(runs, "forgetting report")
    measured = _measured_ckld(runs)
    rows = []
    for run in runs:
        pair = (run["scenarios"][0], run["scenarios"][1])
        wckld, reliable, interval = _ckld_of(run) or measured.get(pair, (None, False, None))
        rows.append(
            PairForgetting(
                strategy=run["strategy"],
                first=pair[0],
                second=pair[1],
                ade_before=float(run["ade"][0][0]),
                ade_after=float(run["ade"][1][0]),
                fde_before=float(run["fde"][0][0]),
                fde_after=float(run["fde"][1][0]),
                weighted_ckld=wckld,
                reliable=reliable,
                cv_ade=run["cv_ade"][0],
                cv_fde=run["cv_fde"][0],
                ckld_interval=interval,
            )
        )
    return rows


def _fitted(rows: Sequence[PairForgetting], key: str) -> LineFit:
    """Line fit of forgetting (``forgetting_ade`` or ``forgetting_fde``) on reliable CKLDs."""
    usable = [r for r in rows if r.weighted_ckld is not None and r.reliable]
    return fit_line([r.weighted_ckld for r in usable], [getattr(r, key) for r in usable])


def _forgetting_panel(
    ax: Axes, rows: Sequence[PairForgetting], key: str, style: ReportStyle
) -> None:
    """One panel (``key`` = forgetting_ade or forgetting_fde): points and a line per strategy."""
    colours = colormap(style.palette)
    for number, strategy in enumerate(in_order(r.strategy for r in rows)):
        colour = colours(number % colours.N)
        mine = [r for r in rows if r.strategy == strategy and r.weighted_ckld is not None]
        fit = _fitted(mine, key)
        usable = [r for r in mine if r.reliable]
        rank = spearman([r.weighted_ckld for r in usable], [getattr(r, key) for r in usable])
        r_text = "n/a" if fit.r is None else f"{fit.r:.3f}"
        rank_text = "n/a" if rank is None else f"{rank:.2f}"
        for reliable in (True, False):
            part = [r for r in mine if r.reliable == reliable]
            if part:
                ax.scatter(
                    [r.weighted_ckld for r in part],
                    [getattr(r, key) for r in part],
                    s=40,
                    facecolors=colour if reliable else "none",
                    edgecolors=colour,
                    label=f"{strategy}: r = {r_text}, Spearman {rank_text}"
                    if reliable
                    else f"{strategy}: unreliable CKLD, not fitted",
                )
        spread = [r for r in mine if r.ckld_interval is not None]
        if spread:
            ax.errorbar(
                [r.weighted_ckld for r in spread],
                [getattr(r, key) for r in spread],
                xerr=np.array(
                    [
                        [r.weighted_ckld - r.ckld_interval[0], r.ckld_interval[1] - r.weighted_ckld]
                        for r in spread
                    ]
                ).T.clip(min=0.0),
                fmt="none",
                ecolor=colour,
                elinewidth=0.8,
                capsize=2,
                label=INTERVAL_LABEL if number == 0 else None,
            )
        label_points(ax, [(style.short(r.second), r.weighted_ckld, getattr(r, key)) for r in mine])
        if fit.slope is not None:
            fitted_x = [r.weighted_ckld for r in mine if r.reliable]
            xs = np.array([min(fitted_x), max(fitted_x)])
            ax.plot(xs, fit.slope * xs + fit.intercept, color=colour, linewidth=1.2)
    ax.axhline(0.0, color="grey", linewidth=0.8)


@dataclass(frozen=True)
class _AdeFdeAxes:
    """What a two-panel ADE/FDE figure shows: the metric keys of its two panels, the x label,
    the y label and panel title (formats of the metric's ``{label}``) and the figure title."""

    keys: tuple[str, str]
    xlabel: str
    ylabel: str
    panel_title: str
    title: str


def _ade_fde_figure(
    style: ReportStyle, axes: _AdeFdeAxes, draw: Callable[[Axes, str], None]
) -> Figure:
    """Two panels, ADE (``axes.keys[0]``) and FDE (``axes.keys[1]``), each filled by
    ``draw(ax, key)`` and labelled by ``axes``."""

    def panel(ax: Axes, key: str, label: str) -> None:
        draw(ax, key)
        label_axes(
            ax, axes.xlabel, axes.ylabel.format(label=label), axes.panel_title.format(label=label)
        )

    panels = tuple(zip(axes.keys, ("ADE", "FDE"), strict=True))
    return two_panel_figure(style, 2 * style.figure_width, panels, panel, axes.title)


_FORGETTING_AXES = _AdeFdeAxes(
    ("forgetting_ade", "forgetting_fde"),
    "weighted CKLD between d1 and d_j (nats)",
    "forgetting of d1: {label} after d_j - after d1 (m)",
    "{label} forgetting vs traffic divergence",
    "Experiment I: forgetting of d1 after learning d_j",
)


def _forgetting_figure(rows: Sequence[PairForgetting], style: ReportStyle) -> Figure:
    """Two panels (ADE, FDE): d1's forgetting vs weighted CKLD, a fitted line per strategy."""
    return _ade_fde_figure(
        style, _FORGETTING_AXES, lambda ax, key: _forgetting_panel(ax, rows, key, style)
    )


def _pairs_table(rows: Sequence[PairForgetting], style: ReportStyle) -> str:
    """One row per run: the pair, its weighted CKLD, d1's errors before and after, CV."""
    return format_table(
        [
            "strategy",
            "d1",
            "d_j",
            "weighted CKLD (nats)",
            "ADE after d1 (m)",
            "ADE after d_j (m)",
            "d1 CV ADE (m)",
            "ADE forgetting (m)",
            "ADE increase (%)",
            "FDE after d1 (m)",
            "FDE after d_j (m)",
            "d1 CV FDE (m)",
            "FDE forgetting (m)",
            "FDE increase (%)",
        ],
        [
            [
                r.strategy,
                r.first,
                r.second,
                style.nats_interval(r.weighted_ckld, r.ckld_interval)
                + ("" if r.reliable or r.weighted_ckld is None else " (unreliable)"),
                style.metres(r.ade_before),
                style.metres(r.ade_after),
                style.metres(r.cv_ade),
                style.signed_metres(r.forgetting_ade),
                style.percent(100 * r.forgetting_ade / r.ade_before if r.ade_before else None),
                style.metres(r.fde_before),
                style.metres(r.fde_after),
                style.metres(r.cv_fde),
                style.signed_metres(r.forgetting_fde),
                style.percent(100 * r.forgetting_fde / r.fde_before if r.fde_before else None),
            ]
            for r in rows
        ],
    )


def _fits_table(rows: Sequence[PairForgetting]) -> str:
    """One row per strategy: pairs fitted, slope (m/nat) and Pearson's r for ADE and FDE."""
    fits = []
    for strategy in in_order(r.strategy for r in rows):
        mine = [r for r in rows if r.strategy == strategy]
        ade, fde = _fitted(mine, "forgetting_ade"), _fitted(mine, "forgetting_fde")
        fits.append(
            [
                strategy,
                str(ade.points),
                "" if ade.slope is None else f"{ade.slope:+.4f}",
                "n/a" if ade.r is None else f"{ade.r:.3f}",
                "" if fde.slope is None else f"{fde.slope:+.4f}",
                "n/a" if fde.r is None else f"{fde.r:.3f}",
            ]
        )
    return format_table(
        [
            "strategy",
            "pairs fitted",
            "ADE slope (m/nat)",
            "ADE Pearson r",
            "FDE slope (m/nat)",
            "FDE Pearson r",
        ],
        fits,
    )


def _forgetting_plot_section(
    rows: Sequence[PairForgetting], out_dir: Path, style: ReportStyle
) -> str:
    """Write ``forgetting_vs_wckld.png`` if any CKLD was measured; the Plot section (or why not)."""
    if any(r.weighted_ckld is not None for r in rows):
        png = save_png(_forgetting_figure(rows, style), out_dir / FORGETTING_PNG, style)
        return "## Plot\n\n" + markdown_image("forgetting vs weighted CKLD", png)
    return (
        "No plot: no run measured a weighted CKLD; add a run with a strategy that measures "
        "divergence (dgsm) on the same pairs."
    )


def write_forgetting_report(
    runs: Sequence[dict], out_dir: Path, style: ReportStyle = DEFAULT_STYLE
) -> Path:
    """Write Experiment I (``report.md``, ``forgetting_vs_wckld.png``); returns the report path."""
    rows = forgetting_pairs(runs)
    out_dir = Path(out_dir)
    sections = [
        "# Experiment I: forgetting against traffic divergence",
        UNITS_NOTE,
        "Each run learns d1 then d_j (its first two scenarios). Forgetting of d1 = its test ADE "
        "(FDE) after learning d_j minus right after learning d1, m; positive means forgotten. "
        "Weighted CKLD between d_j (current) and d1 (past), nats, measured when d_j arrived; a "
        "run that measured none (e.g. vanilla) takes it from a run of the same pair that did. "
        "Unreliable CKLDs (too few cases) are shown but not fitted.",
        "## Pairs\n\n" + _pairs_table(rows, style),
        "## Fit per strategy\n\nLeast-squares line forgetting = slope x weighted CKLD + "
        "intercept and Pearson's r over the pairs with a reliable weighted CKLD.\n\n"
        + _fits_table(rows),
        _forgetting_plot_section(rows, out_dir, style),
    ]
    return write_markdown(out_dir / REPORT_FILE, sections)


# Experiments II and III: one table per stream and one figure.


@dataclass(frozen=True)
class _StreamExperiment:
    """What an experiment over several runs per stream shows: ``title``, ``intro`` text, one
    figure (``figure`` drawn into ``png``, shown as ``plot_title``) and per stream the section
    text under its heading (``table``, given that stream's runs). ``run_key`` is what no two
    runs of a stream may share, ``describe`` names a (stream, key) pair in the error."""

    name: str
    title: str
    intro: str
    png: str
    plot_title: str
    run_key: Callable[[Mapping], object]
    describe: Callable[[tuple], str]
    figure: Callable[[Sequence[dict], ReportStyle], Figure]
    table: Callable[[Sequence[dict], ReportStyle], str]


def _streams(runs: Sequence[Mapping]) -> list[tuple[str, ...]]:
    """The runs' streams (scenario tuples) in order of first appearance."""
    return list(dict.fromkeys(tuple(r["scenarios"]) for r in runs))


def _write_stream_experiment(
    experiment: _StreamExperiment, runs: Sequence[dict], out_dir: Path, style: ReportStyle
) -> Path:
    """Check the runs, draw the figure, write one section per stream and the report."""
    runs = _checked_runs(runs, experiment.name)
    _unique(
        [(tuple(r["scenarios"]), experiment.run_key(r)) for r in runs],
        experiment.name,
        experiment.describe,
    )
    out_dir = Path(out_dir)
    png = save_png(experiment.figure(runs, style), out_dir / experiment.png, style)
    sections = [f"# {experiment.title}", UNITS_NOTE + " " + BWT_NOTE, experiment.intro]
    for stream in _streams(runs):
        mine = [r for r in runs if tuple(r["scenarios"]) == stream]
        sections.append(f"## {stream_label(stream)}\n\n" + experiment.table(mine, style))
    sections.append("## Plot\n\n" + markdown_image(experiment.plot_title, png))
    return write_markdown(out_dir / REPORT_FILE, sections)


def memory_per_past_task(metrics: Mapping) -> int:
    """Memory per past scenario of a run, samples: m_max while training its last scenario."""
    last = last_row(metrics, "metrics")
    return int(max(metrics["allocation"][last], default=0))


def _memory_panel(ax: Axes, runs: Sequence[dict], key: str, style: ReportStyle) -> None:
    """One panel: average ``key`` (avg_ade or avg_fde) against memory, one line per stream."""
    for stream in _streams(runs):
        mine = sorted(
            (r for r in runs if tuple(r["scenarios"]) == stream), key=memory_per_past_task
        )
        ax.plot(
            [memory_per_past_task(r) for r in mine],
            [r[key] for r in mine],
            marker="o",
            label=f"{len(stream)} scenarios: {style.short(stream_label(stream))}",
        )
    ax.set_ylim(bottom=0.0)


_MEMORY_AXES = _AdeFdeAxes(
    ("avg_ade", "avg_fde"),
    "memory per past scenario (samples)",
    "average {label} over the scenarios seen (m)",
    "Average {label} vs memory",
    "Experiment II: memory per past scenario",
)


def _memory_figure(runs: Sequence[dict], style: ReportStyle) -> Figure:
    """Two panels (avg ADE, avg FDE) against memory per past task, one line per stream."""
    return _ade_fde_figure(style, _MEMORY_AXES, lambda ax, key: _memory_panel(ax, runs, key, style))


def _memory_table(runs: Sequence[dict], style: ReportStyle) -> str:
    """One stream's runs by memory per past scenario: averages, BWT, time per epoch."""
    return format_table(
        [
            "memory per past scenario (samples)",
            "strategy",
            *AVERAGE_HEADERS,
            "BWT (m)",
            "mean s per epoch",
        ],
        [
            [
                str(memory_per_past_task(r)),
                r["strategy"],
                *average_cells(r, style),
                style.signed_metres(r["bwt"]),
                style.seconds(mean(r["seconds_per_epoch"])),
            ]
            for r in sorted(runs, key=memory_per_past_task)
        ],
    )


_MEMORY_EXPERIMENT = _StreamExperiment(
    name="memory report",
    title="Experiment II: memory per past scenario",
    intro="Memory per past scenario = the largest number of memory samples one earlier scenario "
    "got while the run trained its last scenario (m_max = M_cl // (c - 1), GSM's equal "
    "share; 0 without memory).",
    png=MEMORY_PNG,
    plot_title="average ADE and FDE vs memory",
    run_key=memory_per_past_task,
    describe=lambda key: f"{key[1]} samples per past scenario on {stream_label(key[0])}",
    figure=_memory_figure,
    table=_memory_table,
)


def write_memory_report(
    runs: Sequence[dict], out_dir: Path, style: ReportStyle = DEFAULT_STYLE
) -> Path:
    """Write Experiment II (``report.md``, ``memory.png``); returns the report path.

    A run's memory per past scenario is the largest allocation while training its last
    scenario, m_max = M_cl // (c - 1) samples (GSM's equal share), 0 without memory.
    """
    return _write_stream_experiment(_MEMORY_EXPERIMENT, runs, out_dir, style)


def cost_ratios(runs: Sequence[Mapping]) -> tuple[float | None, float | None]:
    """D-GSM / GSM ratios of mean seconds per epoch and of memory samples used (None if 0)."""
    by_name = {r["strategy"]: r for r in runs}
    dgsm, gsm = by_name["dgsm"], by_name["gsm"]
    gsm_time = mean(gsm["seconds_per_epoch"])
    gsm_memory = float(sum(gsm["memory_samples_used"]))
    time_ratio = mean(dgsm["seconds_per_epoch"]) / gsm_time if gsm_time > 0 else None
    memory_ratio = float(sum(dgsm["memory_samples_used"])) / gsm_memory if gsm_memory > 0 else None
    return time_ratio, memory_ratio


def _error_bars(ax, runs: Sequence[dict], everyone: Sequence[str], style: ReportStyle) -> None:
    """Grouped bars of the average errors (m) of one stream's runs, one colour per strategy."""
    colours = colormap(style.palette)
    width = 0.8 / len(runs)
    groups = np.arange(len(AVERAGE_KEYS))
    for number, run in enumerate(runs):
        colour = colours(everyone.index(run["strategy"]) % colours.N)
        bars = ax.bar(
            groups + (number - (len(runs) - 1) / 2) * width,
            [run[key] for key in AVERAGE_KEYS],
            width,
            color=colour,
            label=run["strategy"],
        )
        ax.bar_label(bars, fmt=f"%.{style.metre_digits - 1}f", fontsize=6)
    for group, key in zip(groups, AVERAGE_KEYS, strict=True):  # the same windows for every run
        baseline = cv_average(runs[0], CV_OF_AVERAGE[key])
        if baseline is not None:
            ax.hlines(
                baseline,
                group - 0.45,
                group + 0.45,
                colors="black",
                linestyles="dashed",
                label="constant velocity" if group == 0 else None,
            )
    ax.set_xticks(groups, [f"avg {ERROR_LABELS[k[4:]]}" for k in AVERAGE_KEYS])
    ax.set_ylabel("error (m)")
    ax.legend(fontsize=7)


def _compare_figure(runs: Sequence[dict], style: ReportStyle) -> Figure:
    """Per stream: bars of the average errors, seconds per epoch and memory per strategy."""
    streams = _streams(runs)
    figure = new_figure(style, 2.2 * style.figure_width, style.panel_height * len(streams))
    grid = figure.subplots(len(streams), 3, squeeze=False, width_ratios=[2, 1, 1])
    colours = colormap(style.palette)
    everyone = in_order(r["strategy"] for r in runs)
    for (errors_ax, time_ax, memory_ax), stream in zip(grid, streams, strict=True):
        mine = [r for r in runs if tuple(r["scenarios"]) == stream]
        _error_bars(errors_ax, mine, everyone, style)
        errors_ax.set_title(style.short(stream_label(stream)), fontsize=9)
        strategies = [r["strategy"] for r in mine]
        bar_colours = [colours(everyone.index(s) % colours.N) for s in strategies]
        time_ax.bar(strategies, [mean(r["seconds_per_epoch"]) for r in mine], color=bar_colours)
        time_ax.set_ylabel("mean time per epoch (s)")
        time_ax.set_title("training cost", fontsize=9)
        memory_ax.bar(strategies, [sum(r["memory_samples_used"]) for r in mine], color=bar_colours)
        memory_ax.set_ylabel("memory samples used, sum (samples)")
        memory_ax.set_title("memory", fontsize=9)
        for ax in (time_ax, memory_ax):
            ax.tick_params(axis="x", labelrotation=30, labelsize=7)
    figure.suptitle("Experiment III: strategies compared", fontsize=10)
    return figure


def _compare_table(runs: Sequence[dict], style: ReportStyle) -> str:
    """One stream's runs by strategy: averages, BWT, time, memory; D-GSM / GSM ratios."""
    table = format_table(
        [
            "strategy",
            *AVERAGE_HEADERS,
            "BWT (m)",
            "mean s per epoch",
            "memory samples used",
            "train (s)",
        ],
        [
            [
                r["strategy"],
                *average_cells(r, style),
                style.signed_metres(r["bwt"]),
                style.seconds(mean(r["seconds_per_epoch"])),
                str(int(sum(r["memory_samples_used"]))),
                style.seconds(float(sum(r["train_seconds"]))),
            ]
            for r in runs
        ],
    )
    if {"dgsm", "gsm"} <= {r["strategy"] for r in runs}:
        time_ratio, memory_ratio = cost_ratios(runs)
        table += (
            f"\n\nD-GSM / GSM: time per epoch {style.ratio(time_ratio)}, memory samples "
            f"{style.ratio(memory_ratio)}."
        )
    return table


_COMPARE_EXPERIMENT = _StreamExperiment(
    name="compare report",
    title="Experiment III: strategies compared",
    intro="Averages over the scenarios seen, tested after the last scenario. Time per epoch is "
    "the mean over the stream's scenarios; memory samples are summed over the scenarios.",
    png=COMPARE_PNG,
    plot_title="strategies compared",
    run_key=lambda run: run["strategy"],
    describe=lambda key: f"{key[1]} on {stream_label(key[0])}",
    figure=_compare_figure,
    table=_compare_table,
)


def write_compare_report(
    runs: Sequence[dict], out_dir: Path, style: ReportStyle = DEFAULT_STYLE
) -> Path:
    """Write Experiment III (``report.md``, ``compare.png``); returns the report path."""
    return _write_stream_experiment(_COMPARE_EXPERIMENT, runs, out_dir, style)
