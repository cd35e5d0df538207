"""Offline run reports: one ``dgsm.trainer`` run, its metrics checked, tabled and plotted.

``check_metrics`` (and ``load_metrics``, which reads a ``metrics.json``) is the schema check of
an offline run that every offline and experiment report goes through; ``write_run_report``
writes into its ``out_dir``: ``report.md``, ``error_matrix.png``, ``forgetting_vs_wckld.png``
(only when the run measured a weighted CKLD to its last scenario) and ``cost_vs_memory.png``;
``summary_table`` is the same run as plain text for the terminal.

The metrics are a ``dgsm.trainer.OfflineMetrics`` (its fields and units are there), which
``check_metrics`` checks: every key of the type, the c x c matrices (``Matrix``) and the lists of
one entry per scenario (``PER_SCENARIO``) by their shapes, every other value by its type. All
of it is read. Errors in metres, times in seconds, CKLD in nats, memory in samples.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from dgsm.trainer import PER_SCENARIO, Matrix, OfflineMetrics
from simloop.errors import SimloopError
from simloop.report.common import (
    BWT_NOTE,
    DEFAULT_STYLE,
    INTERVAL_LABEL,
    REPORT_FILE,
    UNITS_NOTE,
    ReportStyle,
    check_required_keys,
    check_typed,
    ckld_pairs_text,
    colormap,
    format_table,
    is_number,
    label_points,
    markdown_image,
    mean_or_none,
    new_figure,
    pairs_text,
    plain_table,
    required_keys,
    save_png,
    stream_label,
    typed_hints,
    write_markdown,
)

if TYPE_CHECKING:
    from matplotlib.figure import Figure

ERROR_MATRIX_PNG = "error_matrix.png"
FORGETTING_PNG = "forgetting_vs_wckld.png"
COST_PNG = "cost_vs_memory.png"

REQUIRED_KEYS = required_keys(OfflineMetrics)
"""The keys of every ``dgsm.trainer.OfflineMetrics``, in its order."""
MATRIX_KEYS = tuple(key for key, hint in typed_hints(OfflineMetrics).items() if hint == Matrix)
"""The c x c matrices: ``ade``, ``fde``, ``min_ade``, ``min_fde``, ``ckld``."""
PER_SCENARIO_KEYS = tuple(
    key
    for key, hint in typed_hints(OfflineMetrics).items()
    if PER_SCENARIO in getattr(hint, "__metadata__", ())
)
"""The lists of one entry per scenario (``cv_ade``, ``weighted_ckld``, ``allocation``, ...)."""
CV_KEYS = ("cv_ade", "cv_fde")
AVERAGE_KEYS = ("avg_ade", "avg_fde", "avg_min_ade", "avg_min_fde")
TRAINED_TESTED = "after training on \\ tested on"
ERROR_LABELS = {"ade": "ADE", "fde": "FDE", "min_ade": "minADE", "min_fde": "minFDE"}


def check_metrics(metrics: object, where: str) -> dict:
    """``metrics`` after checking it is a ``dgsm.trainer.OfflineMetrics``: its keys, the shapes
    of its matrices and per-scenario lists, and every other value by its field's type
    (``common.check_typed``); SimloopError otherwise."""
    check_required_keys(metrics, OfflineMetrics, where)
    names = metrics["scenarios"]
    if not (isinstance(names, list) and names and all(isinstance(n, str) for n in names)):
        raise SimloopError(f"{where}: key 'scenarios' must be a non-empty list of names")
    n = len(names)
    for key in MATRIX_KEYS:
        _check_matrix(metrics, key, n, where)
    for key in PER_SCENARIO_KEYS:
        if not (isinstance(metrics[key], list) and len(metrics[key]) == n):
            raise SimloopError(f"{where}: key {key!r} must hold one entry per scenario ({n})")
    for key in ("weighted_ckld", "allocation"):
        for c, entry in enumerate(metrics[key]):
            past = len(past_names(names, c))
            if not (
                isinstance(entry, list)
                and len(entry) in (0, past)
                and all(is_number(v) for v in entry)
            ):
                raise SimloopError(
                    f"{where}: {key}[{c}] must be a list of {past} numbers (one per earlier "
                    f"scenario) or empty"
                )
    for key in CV_KEYS:
        for i, value in enumerate(metrics[key][: last_row(metrics, where) + 1]):
            if not is_number(value):
                raise SimloopError(f"{where}: {key}[{i}] is {value!r}, not a number")
    forgetting = metrics["forgetting"]
    if not (isinstance(forgetting, list) and all(is_number(v) for v in forgetting)):
        raise SimloopError(f"{where}: key 'forgetting' must be a list of numbers")
    if len(forgetting) != last_row(metrics, where):
        raise SimloopError(
            f"{where}: key 'forgetting' has {len(forgetting)} entries, expected one per "
            f"scenario before the last finished one"
        )
    check_typed(metrics, OfflineMetrics, where)
    return dict(metrics)


def _check_matrix(metrics: Mapping, key: str, n: int, where: str) -> None:
    """SimloopError unless ``metrics[key]`` is an n x n matrix of numbers and nulls."""
    matrix = metrics[key]
    if not (
        isinstance(matrix, list)
        and len(matrix) == n
        and all(isinstance(row, list) and len(row) == n for row in matrix)
    ):
        raise SimloopError(f"{where}: key {key!r} must be a {n} x {n} matrix (nested lists)")
    for i, row in enumerate(matrix):
        for j, value in enumerate(row):
            if value is not None and not is_number(value):
                raise SimloopError(f"{where}: {key}[{i}][{j}] is {value!r}, not a number")


def last_row(metrics: Mapping, where: str) -> int:
    """Index of the last scenario whose training finished (its diagonal ADE is set)."""
    done = [i for i, row in enumerate(metrics["ade"]) if row[i] is not None]
    if not done:
        raise SimloopError(f"{where}: no scenario has finished (the ADE diagonal is all null)")
    return done[-1]


def load_metrics(path: Path) -> dict:
    """The metrics dict stored in a run's ``metrics.json``, checked; SimloopError if unusable."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise SimloopError(f"{path}: cannot read metrics ({exc.strerror})") from None
    try:
        metrics = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SimloopError(f"{path}:{exc.lineno}: not valid JSON ({exc.msg})") from None
    return check_metrics(metrics, str(path))


def run_label(metrics: Mapping) -> str:
    """``strategy on a → b → c``."""
    return f"{metrics['strategy']} on {stream_label(metrics['scenarios'])}"


def past_names(names: Sequence[str], c: int) -> list[str]:
    """The past scenarios the learner saw at position c, in the trainer's order (first arrival)."""
    seen = list(dict.fromkeys(names[: c + 1]))
    return [name for name in seen if name != names[c]]


def _lower_matrix(matrix: Sequence[Sequence[float | None]]) -> np.ndarray:
    """The matrix as floats with NaN for nulls and everything above the diagonal."""
    values = np.array([[np.nan if v is None else v for v in row] for row in matrix], dtype=float)
    values[np.triu_indices(len(values), k=1)] = np.nan
    return values


def _scenario_tick(index: int, name: str, style: ReportStyle) -> str:
    """Tick label ``d<i> <short name>``."""
    return f"d{index + 1} {style.short(name)}"


def _short_label(metrics: Mapping, style: ReportStyle) -> str:
    """``strategy on a → b`` with each scenario name cut short, for plot titles."""
    names = [style.short(name) for name in metrics["scenarios"]]
    return f"{metrics['strategy']} on {stream_label(names)}"


def _annotate_heatmap(ax, values: np.ndarray, image, style: ReportStyle) -> None:
    """Write each finite cell's value on the heatmap, dark on light cells and light on dark."""
    for i, j in zip(*np.nonzero(np.isfinite(values)), strict=True):
        red, green, blue, _ = image.cmap(image.norm(values[i, j]))
        dark = 0.299 * red + 0.587 * green + 0.114 * blue < 0.5
        ax.text(
            j,
            i,
            style.metres(values[i, j]),
            ha="center",
            va="center",
            fontsize=8,
            color="white" if dark else "black",
        )


def _error_matrix_figure(metrics: Mapping, style: ReportStyle) -> Figure:
    """Annotated heatmaps of the ADE and FDE matrices (blank above the diagonal)."""
    names = metrics["scenarios"]
    n = len(names)
    side = n * style.heatmap_cell + 2.0
    figure = new_figure(style, max(style.figure_width, 2 * side + 1.0), max(3.0, side))
    shading = colormap(style.colormap).with_extremes(bad="white")
    ticks = [_scenario_tick(i, name, style) for i, name in enumerate(names)]
    for ax, key in zip(figure.subplots(1, 2), ("ade", "fde"), strict=True):
        values = _lower_matrix(metrics[key])
        image = ax.imshow(np.ma.masked_invalid(values), cmap=shading)
        _annotate_heatmap(ax, values, image, style)
        ax.set_xticks(range(n), ticks, fontsize=7, rotation=30, ha="right", rotation_mode="anchor")
        ax.set_yticks(range(n), ticks, fontsize=7)
        ax.set_xlabel("tested on scenario j")
        ax.set_ylabel("after training on scenario i")
        ax.set_title(f"{ERROR_LABELS[key]} (m)")
        figure.colorbar(image, ax=ax, shrink=0.8, label=f"{ERROR_LABELS[key]} (m)")
    figure.suptitle(f"Test error matrices: {_short_label(metrics, style)}", fontsize=9)
    return figure


def _run_forgetting_points(metrics: Mapping) -> list[tuple[int, float, float]]:
    """(j, weighted CKLD of the last scenario to j in nats, forgetting of j in m) per earlier j."""
    names = metrics["scenarios"]
    last = last_row(metrics, "metrics")
    past = past_names(names, last)
    measured = metrics["weighted_ckld"][last]
    if len(measured) != len(past):
        return []
    points = []
    for j, forgetting in enumerate(metrics["forgetting"]):
        if names[j] in past:
            points.append((j, float(measured[past.index(names[j])]), float(forgetting)))
    return points


def _run_forgetting_figure(
    metrics: Mapping, points: list[tuple[int, float, float]], style: ReportStyle
) -> Figure:
    """Scatter of each earlier scenario's forgetting against its weighted CKLD to the last one."""
    names = metrics["scenarios"]
    last = last_row(metrics, "metrics")
    unreliable = bool(metrics["divergence_fallback"][last])
    figure = new_figure(style, style.figure_width, style.figure_height)
    ax = figure.subplots()
    x = [p[1] for p in points]
    y = [p[2] for p in points]
    label = "unreliable weighted CKLD (too few cases)" if unreliable else "earlier scenario j"
    ax.scatter(x, y, s=40, facecolors="none" if unreliable else "C0", edgecolors="C0", label=label)
    intervals = metrics["weighted_ckld_interval"][last]
    if intervals:
        past = past_names(names, last)
        spans = np.array([intervals[past.index(names[j])] for j, _, _ in points])
        below, above = np.array(x) - spans[:, 0], spans[:, 1] - np.array(x)
        ax.errorbar(
            x,
            y,
            xerr=np.stack([below, above]).clip(min=0.0),
            fmt="none",
            ecolor="C0",
            elinewidth=0.8,
            capsize=2,
            label=INTERVAL_LABEL,
        )
    label_points(ax, [(f"d{j + 1} {style.short(names[j])}", x, y) for j, x, y in points])
    ax.axhline(0.0, color="grey", linewidth=0.8)
    ax.set_xlabel(f"weighted CKLD between d{last + 1} (current) and d_j (nats)")
    ax.set_ylabel(f"forgetting of d_j after d{last + 1}: ADE increase (m)")
    ax.set_title(f"Forgetting vs weighted CKLD to the last scenario d{last + 1}", fontsize=10)
    ax.legend(fontsize=7)
    return figure


def _cost_figure(metrics: Mapping, style: ReportStyle) -> Figure:
    """Scatter of seconds per epoch against memory samples used, one point per scenario."""
    names = metrics["scenarios"]
    figure = new_figure(style, style.figure_width, style.figure_height)
    ax = figure.subplots()
    memory = [float(m) for m in metrics["memory_samples_used"]]
    seconds = [float(s) for s in metrics["seconds_per_epoch"]]
    ax.scatter(memory, seconds, s=40, color="C1")
    label_points(
        ax,
        [
            (f"d{i + 1} {style.short(names[i])}", m, s)
            for i, (m, s) in enumerate(zip(memory, seconds, strict=True))
        ],
    )
    ax.set_xlabel("memory samples used while training the scenario (samples)")
    ax.set_ylabel("training time per epoch (s)")
    ax.set_title(f"Cost vs memory: {_short_label(metrics, style)}", fontsize=9)
    ax.set_xlim(left=min(0.0, *memory) - 0.05 * max(1.0, *memory))
    ax.set_ylim(bottom=0.0, top=max(1e-9, *seconds) * 1.15)
    return figure


def _matrix_table(metrics: Mapping, key: str, fmt, corner: str, baseline: str | None = None) -> str:
    """The c x c matrix ``key`` as a markdown table, blank above the diagonal; with
    ``baseline`` (a per-scenario key such as ``cv_ade``) a last row of that baseline."""
    names = metrics["scenarios"]
    values = metrics[key]
    headers = [corner, *(f"d{j + 1} {n}" for j, n in enumerate(names))]
    rows = [
        [f"d{i + 1} {name}", *(fmt(values[i][j]) if j <= i else "" for j in range(len(names)))]
        for i, name in enumerate(names)
    ]
    if baseline is not None:
        rows.append(["CV (constant velocity)", *(fmt(v) for v in metrics[baseline])])
    return format_table(headers, rows)


def cv_average(metrics: Mapping, key: str) -> float | None:
    """Mean CV error (m) of ``key`` (cv_ade or cv_fde) over the scenarios up to the last
    finished one: the baseline of avg_ade / avg_fde."""
    return mean_or_none(metrics[key][: last_row(metrics, "metrics") + 1])


CV_OF_AVERAGE = {
    "avg_ade": "cv_ade",
    "avg_fde": "cv_fde",
    "avg_min_ade": "cv_ade",
    "avg_min_fde": "cv_fde",
}
"""The CV error each of ``AVERAGE_KEYS`` stands beside: a point prediction's best of K samples
is the prediction itself, so minADE's baseline is CV's ADE."""


AVERAGE_HEADERS = (
    "avg ADE (m)",
    "avg CV ADE (m)",
    "avg ADE / CV",
    "avg FDE (m)",
    "avg CV FDE (m)",
    "avg minADE (m)",
    "avg minFDE (m)",
)


def average_cells(metrics: Mapping, style: ReportStyle) -> list[str]:
    """The averages of one run under ``AVERAGE_HEADERS``: model and CV side by side (m)."""
    cv_ade, cv_fde = cv_average(metrics, "cv_ade"), cv_average(metrics, "cv_fde")
    return [
        style.metres(metrics["avg_ade"]),
        style.metres(cv_ade),
        style.versus(metrics["avg_ade"], cv_ade),
        style.metres(metrics["avg_fde"]),
        style.metres(cv_fde),
        style.metres(metrics["avg_min_ade"]),
        style.metres(metrics["avg_min_fde"]),
    ]


def _per_scenario_rows(metrics: Mapping, style: ReportStyle) -> list[list[str]]:
    """Per scenario: ADE right after it, ADE at the end, forgetting, CV, memory, time."""
    last = last_row(metrics, "metrics")
    rows = []
    for i, name in enumerate(metrics["scenarios"]):
        forgetting = metrics["forgetting"][i] if i < len(metrics["forgetting"]) else None
        final = metrics["ade"][last][i] if i <= last else None
        rows.append(
            [
                f"d{i + 1} {name}",
                style.metres(metrics["ade"][i][i]),
                style.metres(final),
                style.signed_metres(forgetting),
                style.metres(metrics["cv_ade"][i]),
                style.versus(final, metrics["cv_ade"][i]) if i <= last else "",
                style.metres(metrics["cv_fde"][i]),
                str(metrics["memory_samples_used"][i]),
                style.seconds(metrics["seconds_per_epoch"][i]),
                style.seconds(metrics["train_seconds"][i]),
            ]
        )
    return rows


def _allocation_rows(metrics: Mapping, style: ReportStyle) -> list[list[str]]:
    """Per scenario: memory per earlier scenario, weighted CKLD to each, fallback flag."""
    names = metrics["scenarios"]
    rows = []
    for c, name in enumerate(names):
        past = past_names(names, c)
        allocation = metrics["allocation"][c]
        rows.append(
            [
                f"d{c + 1} {name}",
                pairs_text(past, allocation, str),
                str(int(sum(allocation))),
                ckld_pairs_text(
                    past,
                    metrics["weighted_ckld"][c],
                    metrics["weighted_ckld_interval"][c],
                    style,
                ),
                "yes: equal allocation" if metrics["divergence_fallback"][c] else "no",
            ]
        )
    return rows


def _summary_row(metrics: Mapping, style: ReportStyle) -> list[str]:
    """Averages (model beside CV), BWT, projection counts and total training time of one run."""
    return [
        *average_cells(metrics, style),
        style.signed_metres(metrics["bwt"]),
        str(metrics["projections"]),
        str(metrics["qp_failures"]),
        style.seconds(float(sum(metrics["train_seconds"]))),
    ]


SUMMARY_HEADERS = (
    *AVERAGE_HEADERS,
    "BWT (m, - = error grew)",
    "projections",
    "QP failures",
    "train (s)",
)


def _run_plots_section(metrics: Mapping, out_dir: Path, style: ReportStyle) -> str:
    """Write the run's PNGs (error matrices, forgetting if measured, cost); the Plots section."""
    last = last_row(metrics, "metrics")
    matrix_png = save_png(_error_matrix_figure(metrics, style), out_dir / ERROR_MATRIX_PNG, style)
    points = _run_forgetting_points(metrics)
    forgetting_png = (
        save_png(_run_forgetting_figure(metrics, points, style), out_dir / FORGETTING_PNG, style)
        if points
        else None
    )
    cost_png = save_png(_cost_figure(metrics, style), out_dir / COST_PNG, style)
    plots = [markdown_image("ADE and FDE matrices", matrix_png)]
    if forgetting_png:
        plots.append(
            f"Forgetting of each earlier scenario after the last one, against its weighted CKLD "
            f"to the last scenario d{last + 1}.\n\n"
            + markdown_image("forgetting vs weighted CKLD", forgetting_png)
        )
    else:
        plots.append(
            "No forgetting plot: this run measured no weighted CKLD to the last scenario "
            f"(strategy {metrics['strategy']!r} or a single scenario)."
        )
    plots.append(markdown_image("seconds per epoch vs memory samples", cost_png))
    return "## Plots\n\n" + "\n\n".join(plots)


def _per_scenario_section(metrics: Mapping, style: ReportStyle) -> str:
    """The Per scenario section: errors right after and at the end, CV, memory, time."""
    last = last_row(metrics, "metrics")
    return "## Per scenario\n\n" + format_table(
        [
            "scenario",
            "ADE right after it (m)",
            f"ADE after d{last + 1} (m)",
            "forgetting (m)",
            "CV ADE (m)",
            f"ADE after d{last + 1} / CV",
            "CV FDE (m)",
            "memory samples used",
            "s per epoch",
            "train (s)",
        ],
        _per_scenario_rows(metrics, style),
    )


def _allocation_section(metrics: Mapping, style: ReportStyle) -> str:
    """The Memory allocation section: memory and weighted CKLD per earlier scenario."""
    return (
        "## Memory allocation\n\nMemory samples m_r given to each earlier scenario while "
        "training the scenario of the row, and the weighted CKLD (nats) to each; with a "
        "divergence fallback the CKLD was unreliable and memory was split equally.\n\n"
        + format_table(
            [
                "scenario",
                "memory per earlier scenario (samples)",
                "total (samples)",
                "weighted CKLD (nats)",
                "divergence fallback",
            ],
            _allocation_rows(metrics, style),
        )
    )


def write_run_report(metrics: dict, out_dir: Path, style: ReportStyle = DEFAULT_STYLE) -> Path:
    """Write ``out_dir/report.md`` and its PNGs for one run; returns the report's path."""
    metrics = check_metrics(metrics, "metrics")
    out_dir = Path(out_dir)
    last = last_row(metrics, "metrics")
    plots = _run_plots_section(metrics, out_dir, style)
    stream = "\n".join(f"{i + 1}. d{i + 1}: {n}" for i, n in enumerate(metrics["scenarios"]))
    sections = [
        f"# Run report: {run_label(metrics)}",
        UNITS_NOTE + " " + BWT_NOTE,
        f"Stream (in training order):\n\n{stream}",
        "## Summary\n\nAverages over the scenarios seen, tested after the last scenario "
        f"(d{last + 1}).\n\n" + format_table(SUMMARY_HEADERS, [_summary_row(metrics, style)]),
        "## ADE matrix (m)\n\nRow i: after training on scenario i; column j: tested on "
        "scenario j; blank above the diagonal. Last row: CV on scenario j's test windows.\n\n"
        + _matrix_table(metrics, "ade", style.metres, TRAINED_TESTED, "cv_ade"),
        "## FDE matrix (m)\n\n"
        + _matrix_table(metrics, "fde", style.metres, TRAINED_TESTED, "cv_fde"),
        _per_scenario_section(metrics, style),
        _allocation_section(metrics, style),
    ]
    if any(v is not None for row in metrics["ckld"] for v in row):
        sections.append(
            "## CKLD matrix (nats)\n\nRow i: CKLD(p_i || p_j) measured when scenario i arrived, "
            "column j an earlier scenario.\n\n"
            + _matrix_table(metrics, "ckld", style.nats, "current scenario \\ earlier scenario")
        )
    sections.append(plots)
    return write_markdown(out_dir / REPORT_FILE, sections)


def summary_table(metrics: dict, style: ReportStyle = DEFAULT_STYLE) -> str:
    """A compact plain-text table of one run for the terminal (metres, seconds, samples)."""
    metrics = check_metrics(metrics, "metrics")
    last = last_row(metrics, "metrics")
    headers = [
        "scenario",
        "ADE m",
        "CV ADE m",
        "ADE/CV",
        "FDE m",
        "CV FDE m",
        "minADE m",
        "minFDE m",
        "forget m",
        "memory",
        "s/epoch",
    ]
    rows = []
    for i, name in enumerate(metrics["scenarios"][: last + 1]):
        forgetting = metrics["forgetting"][i] if i < last else None
        ade, cv_ade = metrics["ade"][last][i], metrics["cv_ade"][i]
        rows.append(
            [
                f"d{i + 1} {name}",
                style.metres(ade),
                style.metres(cv_ade),
                style.versus(ade, cv_ade),
                style.metres(metrics["fde"][last][i]),
                style.metres(metrics["cv_fde"][i]),
                style.metres(metrics["min_ade"][last][i]),
                style.metres(metrics["min_fde"][last][i]),
                style.signed_metres(forgetting),
                str(metrics["memory_samples_used"][i]),
                style.seconds(metrics["seconds_per_epoch"][i]),
            ]
        )
    rows.append(["average", *average_cells(metrics, style), "", "", ""])
    footer = (
        f"BWT {style.signed_metres(metrics['bwt'])} m (negative = error grew); "
        f"projections {metrics['projections']}, QP failures {metrics['qp_failures']}; "
        f"train {style.seconds(float(sum(metrics['train_seconds'])))} s"
    )
    title = f"{run_label(metrics)}: errors after d{last + 1} (CV: constant velocity)"
    return "\n".join([title, plain_table(headers, rows), footer])
