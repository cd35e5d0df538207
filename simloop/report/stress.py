"""Stress reports: online runs of several strategies under several stream perturbations.

``write_stress_report`` takes ``runs[perturbation][strategy]`` (each an online run's metrics,
checked by ``online.check_online_metrics``) and writes into its ``out_dir``: ``stress.json``
(the ``online.stress_summary`` of every run, a ``simloop.metrics.StressFigures``, metres),
``report.md``, one ``holdout_ade_<n>_<perturbation>.png`` per perturbation with a held-out
evaluation and ``stress_forgetting.png``.

Metrics keys read per run: those of ``online.stress_summary`` (forgetting, BWT, held-out and
online ADE), ``segments`` (``scenario``, ``start_tick``, ``end_tick``), ``forgetting_curve``
(``sim_time``, ``ade``, ``cv_ade``), ``sim_seconds``, ``realtime_factor``,
``faults.simulator_restarts`` and ``interrupted``. Errors in metres, times in seconds.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from scenarios.cache import write_atomic
from scenarios.tracks import FRAME_SECONDS
from simloop.errors import SimloopError
from simloop.report.common import (
    DEFAULT_STYLE,
    REPORT_FILE,
    ReportStyle,
    colormap,
    format_table,
    in_order,
    markdown_image,
    new_figure,
    pairs_text,
    save_png,
    two_panel_figure,
    write_markdown,
)
from simloop.report.online import (
    CV_LINE,
    ONLINE_FORGETTING_NOTE,
    ONLINE_UNITS_NOTE,
    check_online_metrics,
    holdout_matrix,
    online_names,
    row_means,
    scenario_colours,
    shade_spans,
    spans,
    stress_summary,
)

if TYPE_CHECKING:
    from matplotlib.figure import Figure


STRESS_JSON = "stress.json"
STRESS_BARS_PNG = "stress_forgetting.png"


def _checked_stress_runs(runs: object) -> dict[str, dict[str, dict]]:
    """``runs[perturbation][strategy]`` with every run checked; SimloopError naming the run."""
    where = "stress report"
    if not (isinstance(runs, Mapping) and runs):
        raise SimloopError(f"{where}: runs must be a non-empty object perturbation -> strategy")
    checked: dict[str, dict[str, dict]] = {}
    for perturbation, by_strategy in runs.items():
        if not (isinstance(by_strategy, Mapping) and by_strategy):
            raise SimloopError(
                f"{where}: runs[{perturbation!r}] must be a non-empty object strategy -> metrics"
            )
        checked[str(perturbation)] = {
            str(strategy): check_online_metrics(
                run, f"{where}: runs[{perturbation!r}][{strategy!r}]"
            )
            for strategy, run in by_strategy.items()
        }
    return checked


def _file_slug(name: str) -> str:
    """``name`` with every character other than letters, digits, ``-`` and ``_`` as ``_``."""
    return "".join(c if c.isascii() and (c.isalnum() or c in "-_") else "_" for c in name)


def _same_segments(runs: Iterable[Mapping]) -> bool:
    """True when all runs went through the same segments at the same ticks."""
    layouts = {
        tuple((s["scenario"], s["start_tick"], s["end_tick"]) for s in run["segments"])
        for run in runs
    }
    return len(layouts) == 1


def stress_curve_figure(
    perturbation: str, by_strategy: Mapping[str, dict], style: ReportStyle
) -> Figure:
    """Held-out ADE averaged over the scenarios seen against simulated time, one line each;
    CV's, dashed: one black line when every strategy had the same held-out windows (the usual
    case: the simulation does not depend on the learner), else one per strategy."""
    figure = new_figure(style, 1.5 * style.figure_width, style.figure_height)
    ax = figure.subplots()
    runs = list(by_strategy.values())
    if _same_segments(runs):
        names = online_names(runs[0])
        shade_spans(ax, spans(runs[0]), scenario_colours(names, style), style)
    colours = colormap(style.palette)
    baselines = []
    for number, (strategy, run) in enumerate(by_strategy.items()):
        names = online_names(run)
        means = row_means(holdout_matrix(run, names)[1])
        times = np.array([p["sim_time"] for p in run["forgetting_curve"]], dtype=float)
        keep = np.isfinite(means)
        colour = colours(number % colours.N)
        ax.plot(times[keep], means[keep], marker="o", markersize=3, color=colour, label=strategy)
        cv = row_means(holdout_matrix(run, names, "cv_ade")[1])
        keep = np.isfinite(cv)
        baselines.append((times[keep], cv[keep], colour))
    first = np.stack(baselines[0][:2])
    same = all(
        np.stack((t, v)).shape == first.shape and np.allclose(np.stack((t, v)), first)
        for t, v, _ in baselines
    )
    for times, cv, colour in baselines[:1] if same else baselines:
        ax.plot(times, cv, color="black" if same else colour, **CV_LINE)
    ax.plot(
        [],
        [],
        color="black" if same else "grey",
        label="CV (dashed)" if same else "CV (dashed, per strategy)",
        **CV_LINE,
    )
    ax.set_xlim(0.0, max(max(float(run["sim_seconds"]) for run in runs), FRAME_SECONDS))
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("held-out ADE, mean over scenarios seen (m)")
    ax.set_ylim(bottom=0.0)
    ax.set_title(f"Stress test {perturbation!r}: held-out ADE over time", fontsize=10)
    ax.legend(fontsize=7, loc="best")
    return figure


def _stress_bars(
    ax, figures: Mapping[str, Mapping[str, dict]], key: str, label: str, style: ReportStyle
) -> None:
    """One panel: grouped bars of ``key`` per perturbation, one bar per strategy ("n/a" where
    a run has no value)."""
    perturbations = list(figures)
    strategies = in_order(s for by_strategy in figures.values() for s in by_strategy)
    colours = colormap(style.palette)
    groups = np.arange(len(perturbations))
    width = 0.8 / len(strategies)
    for number, strategy in enumerate(strategies):
        values = [figures[p].get(strategy, {}).get(key) for p in perturbations]
        bars = ax.bar(
            groups + (number - (len(strategies) - 1) / 2) * width,
            [0.0 if v is None else v for v in values],  # NaN bars collapse the layout
            width,
            color=colours(number % colours.N),
            label=strategy,
        )
        ax.bar_label(
            bars,
            labels=["" if v is None else style.signed_metres(v) for v in values],
            fontsize=6,
        )
        for bar, value in zip(bars, values, strict=True):
            if value is None:
                ax.text(
                    bar.get_x() + bar.get_width() / 2,
                    0.0,
                    "n/a",
                    ha="center",
                    va="bottom",
                    fontsize=6,
                )
    ax.axhline(0.0, color="grey", linewidth=0.8)
    ax.set_xticks(groups, [style.short(p) for p in perturbations], fontsize=8)
    ax.set_xlabel("perturbation")
    grew = "-" if key == "bwt" else "+"
    ax.set_ylabel(f"{label} over earlier scenarios (m, {grew} = error grew)", fontsize=9)
    ax.set_title(f"{label} per perturbation", fontsize=10)
    ax.legend(fontsize=7)


def _stress_bars_figure(figures: Mapping[str, Mapping[str, dict]], style: ReportStyle) -> Figure:
    """Two panels of grouped bars (mean forgetting, BWT) per perturbation, one bar per strategy."""
    return two_panel_figure(
        style,
        max(2 * style.figure_width, 1.6 * len(figures) + 3.0),
        (("mean_forgetting", "Mean forgetting"), ("bwt", "BWT")),
        lambda ax, key, label: _stress_bars(ax, figures, key, label, style),
        "Stress tests: forgetting of earlier scenarios",
    )


def _write_stress_json(figures: Mapping[str, Mapping[str, dict]], out_dir: Path) -> None:
    """Write ``stress.json``: the units, the definitions and every run's summary."""
    write_atomic(
        out_dir / STRESS_JSON,
        (
            json.dumps(
                {"units": "metres", "definitions": ONLINE_FORGETTING_NOTE, "runs": figures},
                indent=2,
            )
            + "\n"
        ).encode("utf-8"),
    )


def _stress_table(
    runs: Mapping[str, Mapping[str, dict]],
    figures: Mapping[str, Mapping[str, dict]],
    style: ReportStyle,
) -> str:
    """One row per perturbation and strategy: forgetting, BWT, online and held-out ADE, faults."""
    rows = []
    for perturbation, by_strategy in runs.items():
        for strategy, run in by_strategy.items():
            figure = figures[perturbation][strategy]
            rows.append(
                [
                    perturbation,
                    strategy,
                    style.signed_metres(figure["mean_forgetting"]),
                    style.signed_metres(figure["bwt"]),
                    style.metres(figure["mean_online_ade"]),
                    style.metres(figure["mean_online_cv_ade"]),
                    style.metres(figure["mean_final_holdout_ade"]),
                    style.metres(figure["mean_final_holdout_cv_ade"]),
                    pairs_text(
                        list(figure["forgetting"]),
                        list(figure["forgetting"].values()),
                        lambda v: style.signed_metres(v) or "n/a",
                    ),
                    style.ratio(run["realtime_factor"]),
                    str(run["faults"]["simulator_restarts"]),
                    "yes" if run["interrupted"] else "no",
                ]
            )
    return format_table(
        [
            "perturbation",
            "strategy",
            "mean forgetting (m)",
            "BWT (m)",
            "mean online ADE (m)",
            "mean online CV ADE (m)",
            "final held-out ADE (m)",
            "final held-out CV ADE (m)",
            "forgetting per earlier scenario (m)",
            "realtime factor",
            "simulator restarts",
            "interrupted",
        ],
        rows,
    )


def _stress_curve_plots(
    runs: Mapping[str, Mapping[str, dict]], out_dir: Path, style: ReportStyle
) -> list[str]:
    """Write one held-out ADE PNG per perturbation that has an evaluation; each one's text."""
    plots = []
    for number, (perturbation, by_strategy) in enumerate(runs.items()):
        title = f"### {perturbation}\n\n"
        if not any(run["forgetting_curve"] for run in by_strategy.values()):
            plots.append(title + "No plot: no run of this perturbation made a held-out evaluation.")
            continue
        png = save_png(
            stress_curve_figure(perturbation, by_strategy, style),
            out_dir / f"holdout_ade_{number + 1}_{_file_slug(perturbation)}.png",
            style,
        )
        plots.append(title + markdown_image(f"held-out ADE over time, {perturbation}", png))
    return plots


def write_stress_report(
    runs: dict[str, dict[str, dict]], out_dir: Path, style: ReportStyle = DEFAULT_STYLE
) -> Path:
    """Write ``report.md``, ``stress.json`` and PNGs for stress runs; returns the report path.

    ``runs[perturbation][strategy]`` is an online run's metrics dict; the figures of each run
    are those of ``stress_summary`` (metres).
    """
    runs = _checked_stress_runs(runs)
    out_dir = Path(out_dir)
    figures = {p: {s: stress_summary(run) for s, run in by.items()} for p, by in runs.items()}
    _write_stress_json(figures, out_dir)
    table = _stress_table(runs, figures, style)
    plots = _stress_curve_plots(runs, out_dir, style)
    bars_png = save_png(_stress_bars_figure(figures, style), out_dir / STRESS_BARS_PNG, style)
    sections = [
        "# Stress tests: online runs under perturbations",
        ONLINE_UNITS_NOTE + " " + ONLINE_FORGETTING_NOTE,
        "Mean online ADE = mean over scenarios of their online ADE; final held-out ADE = mean "
        "over scenarios of their last held-out ADE; the CV columns are the same means of the "
        f"constant-velocity baseline. The figures are also in `{STRESS_JSON}`.",
        "## Figures per perturbation and strategy\n\n" + table,
        "## Held-out ADE over time\n\nMean over the scenarios seen so far at each evaluation "
        "(it steps when a new scenario joins).\n\n" + "\n\n".join(plots),
        "## Forgetting\n\n" + markdown_image("mean forgetting and BWT per perturbation", bars_png),
    ]
    return write_markdown(out_dir / REPORT_FILE, sections)
