"""Result reports: markdown tables and PNG plots from the metrics of continual-learning runs.

Inputs are the ``metrics.json`` dicts that ``dgsm.trainer`` writes (one per run); outputs are
files. Every function here is pure apart from the files it writes: figures are built on their
own ``Figure`` with the Agg canvas (no pyplot, no global figure state), PNGs are written first
and the markdown last, each through ``scenarios.cache.write_atomic``, so a crash never leaves a
half-written file nor a report linking to a plot that does not exist.

Files written (each function into its own ``out_dir``):
  * ``write_run_report``: ``report.md``, ``error_matrix.png``, ``forgetting_vs_wckld.png``
    (only when the run measured a weighted CKLD), ``cost_vs_memory.png``;
  * ``write_forgetting_report`` (Experiment I): ``report.md``, ``forgetting_vs_wckld.png``;
  * ``write_memory_report`` (Experiment II): ``report.md``, ``memory.png``;
  * ``write_compare_report`` (Experiment III): ``report.md``, ``compare.png``.

Units: ADE, FDE, minADE, minFDE, forgetting and BWT in metres; times in seconds; CKLD and
weighted CKLD in nats; memory in samples. Signs: forgetting and BWT are "later error minus
earlier error", so positive means the error grew (forgotten), negative means it fell.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from scenarios.cache import write_atomic
from simloop.errors import SimloopError

REPORT_FILE = "report.md"
ERROR_MATRIX_PNG = "error_matrix.png"
FORGETTING_PNG = "forgetting_vs_wckld.png"
COST_PNG = "cost_vs_memory.png"
MEMORY_PNG = "memory.png"
COMPARE_PNG = "compare.png"

MATRIX_KEYS = ("ade", "fde", "min_ade", "min_fde")
CV_KEYS = ("cv_ade", "cv_fde")
AVERAGE_KEYS = ("avg_ade", "avg_fde", "avg_min_ade", "avg_min_fde")
PER_SCENARIO_KEYS = (
    "weighted_ckld",
    "allocation",
    "divergence_fallback",
    "memory_samples_used",
    "train_seconds",
    "seconds_per_epoch",
    "cv_ade",
    "cv_fde",
)
REQUIRED_KEYS = (
    "strategy",
    "scenarios",
    *MATRIX_KEYS,
    *AVERAGE_KEYS,
    "forgetting",
    "bwt",
    *PER_SCENARIO_KEYS,
    "projections",
    "qp_failures",
)
TRAINED_TESTED = "after training on \\ tested on"
ERROR_LABELS = {"ade": "ADE", "fde": "FDE", "min_ade": "minADE", "min_fde": "minFDE"}

CV_NOTE = (
    "CV = constant velocity, the baseline that extrapolates each agent's last observed per-step "
    "displacement, scored on the same windows; a ratio model / CV below 1.00x means the model "
    "beats it."
)
UNITS_NOTE = (
    "Units: ADE, FDE, minADE, minFDE, forgetting and BWT in metres (m); times in seconds (s); "
    "CKLD and weighted CKLD in nats; memory in samples. " + CV_NOTE
)
BWT_NOTE = (
    "BWT = mean over earlier scenarios j of (ADE of j after the last scenario - ADE of j right "
    "after learning it), m: positive means the error grew (forgetting), negative means later "
    "learning helped. Forgetting of j = ADE of j after the last scenario - its lowest ADE "
    "before, m: positive means forgotten."
)


@dataclass(frozen=True)
class ReportStyle:
    """How reports look: decimals per unit, figure sizes (inches) and resolution."""

    metre_digits: int = 3
    nats_digits: int = 3
    seconds_digits: int = 2
    percent_digits: int = 1
    dpi: int = 100
    figure_width: float = 6.4
    figure_height: float = 4.8
    heatmap_cell: float = 0.9
    panel_height: float = 3.6
    name_width: int = 22
    colormap: str = "viridis"
    palette: str = "tab10"
    ratio_floor: float = 1e-3
    """A baseline error below this (m) gives no ratio ("n/a"): CV is exact there."""

    def metres(self, value: float | None) -> str:
        """``value`` in metres as text ("" for null)."""
        return _fixed(value, self.metre_digits)

    def signed_metres(self, value: float | None) -> str:
        """A signed difference in metres as text, always with its sign ("" for null)."""
        return _fixed(value, self.metre_digits, signed=True)

    def nats(self, value: float | None) -> str:
        """A divergence in nats as text ("" for null)."""
        return _fixed(value, self.nats_digits)

    def seconds(self, value: float | None) -> str:
        """A duration in seconds as text ("" for null)."""
        return _fixed(value, self.seconds_digits)

    def percent(self, value: float | None) -> str:
        """A signed percentage as text ("" for null)."""
        return _fixed(value, self.percent_digits, signed=True)

    def ratio(self, value: float | None) -> str:
        """A ratio as text, e.g. ``0.45x`` ("n/a" for null)."""
        return "n/a" if value is None else f"{value:.2f}x"

    def versus(self, value: float | None, baseline: float | None) -> str:
        """``value / baseline`` of two errors in metres as a ratio text ("n/a" when either is
        null or the baseline is below ``ratio_floor``)."""
        if value is None or baseline is None or baseline < self.ratio_floor:
            return self.ratio(None)
        return self.ratio(value / baseline)

    def short(self, name: str) -> str:
        """``name`` cut to ``name_width`` characters for plot labels."""
        return name if len(name) <= self.name_width else name[: self.name_width - 1] + "…"


DEFAULT_STYLE = ReportStyle()


@dataclass(frozen=True)
class LineFit:
    """Least-squares line y = slope * x + intercept and Pearson's r over ``points`` points."""

    slope: float | None
    intercept: float | None
    r: float | None
    points: int


def _fixed(value: float | None, digits: int, signed: bool = False) -> str:
    """Fixed-point text of ``value`` ("" for null)."""
    if value is None:
        return ""
    return f"{value:+.{digits}f}" if signed else f"{value:.{digits}f}"


def _is_number(value: object) -> bool:
    """True for an int or float (bools are not numbers here)."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def fit_line(x: Sequence[float], y: Sequence[float]) -> LineFit:
    """Least-squares line and Pearson correlation of finite (x, y) pairs (None where undefined)."""
    xs = np.asarray(x, dtype=float)
    ys = np.asarray(y, dtype=float)
    keep = np.isfinite(xs) & np.isfinite(ys)
    xs, ys = xs[keep], ys[keep]
    if len(xs) < 2:
        return LineFit(None, None, None, len(xs))
    dx, dy = xs - xs.mean(), ys - ys.mean()
    sxx, syy, sxy = float(dx @ dx), float(dy @ dy), float(dx @ dy)
    if sxx == 0:
        return LineFit(None, None, None, len(xs))
    slope = sxy / sxx
    r = sxy / math.sqrt(sxx * syy) if syy > 0 else None
    return LineFit(slope, float(ys.mean()) - slope * float(xs.mean()), r, len(xs))


def format_table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A markdown table (first column left-aligned, the others right-aligned); null is blank."""
    width = len(headers)
    if not width:
        raise SimloopError("format_table: the header has no columns")
    for number, row in enumerate(rows):
        if len(row) != width:
            raise SimloopError(
                f"format_table: row {number} has {len(row)} cells, the header has {width}"
            )

    def cell(value: object) -> str:
        return "" if value is None else str(value).replace("|", "\\|").replace("\n", " ")

    lines = [
        "| " + " | ".join(cell(h) for h in headers) + " |",
        "|" + "|".join([":---", *["---:"] * (width - 1)]) + "|",
    ]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def _plain_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """An aligned plain-text table: first column left-justified, the others right-justified."""
    widths = [max(len(str(r[i])) for r in [headers, *rows]) for i in range(len(headers))]

    def line(cells: Sequence[str]) -> str:
        first = str(cells[0]).ljust(widths[0])
        rest = [str(c).rjust(w) for c, w in zip(cells[1:], widths[1:], strict=True)]
        return "  ".join([first, *rest]).rstrip()

    rule = "-" * (sum(widths) + 2 * (len(widths) - 1))
    return "\n".join([line(headers), rule, *(line(r) for r in rows)])


def _check_metrics(metrics: object, where: str) -> dict:
    """``metrics`` after checking the keys and shapes a report reads; SimloopError otherwise."""
    if not isinstance(metrics, Mapping):
        raise SimloopError(f"{where}: metrics must be a JSON object, not {type(metrics).__name__}")
    missing = [key for key in REQUIRED_KEYS if key not in metrics]
    if missing:
        raise SimloopError(f"{where}: metrics lack the key(s) {', '.join(map(repr, missing))}")
    names = metrics["scenarios"]
    if not (isinstance(names, list) and names and all(isinstance(n, str) for n in names)):
        raise SimloopError(f"{where}: key 'scenarios' must be a non-empty list of names")
    n = len(names)
    for key in (*MATRIX_KEYS, *(["ckld"] if metrics.get("ckld") is not None else [])):
        matrix = metrics[key]
        if not (
            isinstance(matrix, list)
            and len(matrix) == n
            and all(isinstance(row, list) and len(row) == n for row in matrix)
        ):
            raise SimloopError(f"{where}: key {key!r} must be a {n} x {n} matrix (nested lists)")
        for i, row in enumerate(matrix):
            for j, value in enumerate(row):
                if value is not None and not _is_number(value):
                    raise SimloopError(f"{where}: {key}[{i}][{j}] is {value!r}, not a number")
    for key in PER_SCENARIO_KEYS:
        if not (isinstance(metrics[key], list) and len(metrics[key]) == n):
            raise SimloopError(f"{where}: key {key!r} must hold one entry per scenario ({n})")
    for key in ("weighted_ckld", "allocation"):
        for c, entry in enumerate(metrics[key]):
            past = len(_past_names(names, c))
            if not (
                isinstance(entry, list)
                and len(entry) in (0, past)
                and all(_is_number(v) for v in entry)
            ):
                raise SimloopError(
                    f"{where}: {key}[{c}] must be a list of {past} numbers (one per earlier "
                    f"scenario) or empty"
                )
    for key in (*AVERAGE_KEYS, "bwt", "projections", "qp_failures"):
        if not _is_number(metrics[key]):
            raise SimloopError(f"{where}: key {key!r} is {metrics[key]!r}, not a number")
    for key in CV_KEYS:
        for i, value in enumerate(metrics[key][: _last_row(metrics, where) + 1]):
            if not _is_number(value):
                raise SimloopError(f"{where}: {key}[{i}] is {value!r}, not a number")
    forgetting = metrics["forgetting"]
    if not (isinstance(forgetting, list) and all(_is_number(v) for v in forgetting)):
        raise SimloopError(f"{where}: key 'forgetting' must be a list of numbers")
    if len(forgetting) != _last_row(metrics, where):
        raise SimloopError(
            f"{where}: key 'forgetting' has {len(forgetting)} entries, expected one per "
            f"scenario before the last finished one"
        )
    return dict(metrics)


def _last_row(metrics: Mapping, where: str) -> int:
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
    return _check_metrics(metrics, str(path))


def _run_label(metrics: Mapping) -> str:
    """``strategy on a → b → c``."""
    return f"{metrics['strategy']} on {_stream_label(metrics['scenarios'])}"


def _stream_label(names: Sequence[str]) -> str:
    """The stream's scenario names joined by arrows."""
    return " → ".join(names)


def _past_names(names: Sequence[str], c: int) -> list[str]:
    """The past scenarios the learner saw at position c, in the trainer's order (first arrival)."""
    seen = list(dict.fromkeys(names[: c + 1]))
    return [name for name in seen if name != names[c]]


def _lower_matrix(matrix: Sequence[Sequence[float | None]]) -> np.ndarray:
    """The matrix as floats with NaN for nulls and everything above the diagonal."""
    values = np.array([[np.nan if v is None else v for v in row] for row in matrix], dtype=float)
    values[np.triu_indices(len(values), k=1)] = np.nan
    return values


def _figure(style: ReportStyle, width: float, height: float) -> Figure:
    """A new figure of ``width`` x ``height`` inches on its own Agg canvas."""
    figure = Figure(figsize=(width, height), dpi=style.dpi, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def _save_png(figure: Figure, path: Path, style: ReportStyle) -> str:
    """Write ``figure`` to ``path`` as PNG atomically; returns the file name for links."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=style.dpi)
    write_atomic(path, buffer.getvalue())
    return path.name


def _write_markdown(path: Path, sections: Sequence[str]) -> Path:
    """Write the report's sections atomically; returns ``path``."""
    write_atomic(path, ("\n\n".join(sections).rstrip() + "\n").encode("utf-8"))
    return path


def _image(title: str, file_name: str) -> str:
    """A markdown image with a relative link."""
    return f"![{title}]({file_name})"


def _scenario_tick(index: int, name: str, style: ReportStyle) -> str:
    """Tick label ``d<i> <short name>``."""
    return f"d{index + 1} {style.short(name)}"


def _short_label(metrics: Mapping, style: ReportStyle) -> str:
    """``strategy on a → b`` with each scenario name cut short, for plot titles."""
    names = [style.short(name) for name in metrics["scenarios"]]
    return f"{metrics['strategy']} on {_stream_label(names)}"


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
    figure = _figure(style, max(style.figure_width, 2 * side + 1.0), max(3.0, side))
    colormap = matplotlib.colormaps[style.colormap].with_extremes(bad="white")
    ticks = [_scenario_tick(i, name, style) for i, name in enumerate(names)]
    for ax, key in zip(figure.subplots(1, 2), ("ade", "fde"), strict=True):
        values = _lower_matrix(metrics[key])
        image = ax.imshow(np.ma.masked_invalid(values), cmap=colormap)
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
    last = _last_row(metrics, "metrics")
    past = _past_names(names, last)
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
    last = _last_row(metrics, "metrics")
    unreliable = bool(metrics["divergence_fallback"][last])
    figure = _figure(style, style.figure_width, style.figure_height)
    ax = figure.subplots()
    x = [p[1] for p in points]
    y = [p[2] for p in points]
    label = "unreliable weighted CKLD (too few cases)" if unreliable else "earlier scenario j"
    ax.scatter(x, y, s=40, facecolors="none" if unreliable else "C0", edgecolors="C0", label=label)
    for j, wckld, forgetting in points:
        ax.annotate(
            f"d{j + 1} {style.short(names[j])}",
            (wckld, forgetting),
            fontsize=7,
            xytext=(4, 4),
            textcoords="offset points",
        )
    ax.axhline(0.0, color="grey", linewidth=0.8)
    ax.set_xlabel(f"weighted CKLD between d{last + 1} (current) and d_j (nats)")
    ax.set_ylabel(f"forgetting of d_j after d{last + 1}: ADE increase (m)")
    ax.set_title(f"Forgetting vs weighted CKLD to the last scenario d{last + 1}", fontsize=10)
    ax.legend(fontsize=7)
    return figure


def _cost_figure(metrics: Mapping, style: ReportStyle) -> Figure:
    """Scatter of seconds per epoch against memory samples used, one point per scenario."""
    names = metrics["scenarios"]
    figure = _figure(style, style.figure_width, style.figure_height)
    ax = figure.subplots()
    memory = [float(m) for m in metrics["memory_samples_used"]]
    seconds = [float(s) for s in metrics["seconds_per_epoch"]]
    ax.scatter(memory, seconds, s=40, color="C1")
    for i, (m, s) in enumerate(zip(memory, seconds, strict=True)):
        ax.annotate(
            f"d{i + 1} {style.short(names[i])}",
            (m, s),
            fontsize=7,
            xytext=(4, 4),
            textcoords="offset points",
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


def _cv_average(metrics: Mapping, key: str) -> float | None:
    """Mean CV error (m) of ``key`` (cv_ade or cv_fde) over the scenarios up to the last
    finished one: the baseline of avg_ade / avg_fde."""
    return _mean_or_none(metrics[key][: _last_row(metrics, "metrics") + 1])


AVERAGE_HEADERS = (
    "avg ADE (m)",
    "avg CV ADE (m)",
    "avg ADE / CV",
    "avg FDE (m)",
    "avg CV FDE (m)",
    "avg minADE (m)",
    "avg minFDE (m)",
)


def _average_cells(metrics: Mapping, style: ReportStyle) -> list[str]:
    """The averages of one run under ``AVERAGE_HEADERS``: model and CV side by side (m)."""
    cv_ade, cv_fde = _cv_average(metrics, "cv_ade"), _cv_average(metrics, "cv_fde")
    return [
        style.metres(metrics["avg_ade"]),
        style.metres(cv_ade),
        style.versus(metrics["avg_ade"], cv_ade),
        style.metres(metrics["avg_fde"]),
        style.metres(cv_fde),
        style.metres(metrics["avg_min_ade"]),
        style.metres(metrics["avg_min_fde"]),
    ]


def _pairs_text(names: Sequence[str], values: Sequence[float], fmt) -> str:
    """``name: value, ...`` for a per-past-scenario list ("-" when it is empty)."""
    if not values:
        return "-"
    return ", ".join(f"{name}: {fmt(value)}" for name, value in zip(names, values, strict=True))


def _per_scenario_rows(metrics: Mapping, style: ReportStyle) -> list[list[str]]:
    """Per scenario: ADE right after it, ADE at the end, forgetting, CV, memory, time."""
    last = _last_row(metrics, "metrics")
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
        past = _past_names(names, c)
        allocation = metrics["allocation"][c]
        rows.append(
            [
                f"d{c + 1} {name}",
                _pairs_text(past, allocation, str),
                str(int(sum(allocation))),
                _pairs_text(past, metrics["weighted_ckld"][c], style.nats),
                "yes: equal allocation" if metrics["divergence_fallback"][c] else "no",
            ]
        )
    return rows


def _summary_row(metrics: Mapping, style: ReportStyle) -> list[str]:
    """Averages (model beside CV), BWT, projection counts and total training time of one run."""
    return [
        *_average_cells(metrics, style),
        style.signed_metres(metrics["bwt"]),
        str(metrics["projections"]),
        str(metrics["qp_failures"]),
        style.seconds(float(sum(metrics["train_seconds"]))),
    ]


SUMMARY_HEADERS = (
    *AVERAGE_HEADERS,
    "BWT (m, + = error grew)",
    "projections",
    "QP failures",
    "train (s)",
)


def write_run_report(metrics: dict, out_dir: Path, style: ReportStyle = DEFAULT_STYLE) -> Path:
    """Write ``out_dir/report.md`` and its PNGs for one run; returns the report's path."""
    metrics = _check_metrics(metrics, "metrics")
    out_dir = Path(out_dir)
    last = _last_row(metrics, "metrics")
    matrix_png = _save_png(_error_matrix_figure(metrics, style), out_dir / ERROR_MATRIX_PNG, style)
    points = _run_forgetting_points(metrics)
    forgetting_png = (
        _save_png(_run_forgetting_figure(metrics, points, style), out_dir / FORGETTING_PNG, style)
        if points
        else None
    )
    cost_png = _save_png(_cost_figure(metrics, style), out_dir / COST_PNG, style)
    stream = "\n".join(f"{i + 1}. d{i + 1}: {n}" for i, n in enumerate(metrics["scenarios"]))
    sections = [
        f"# Run report: {_run_label(metrics)}",
        UNITS_NOTE + " " + BWT_NOTE,
        f"Stream (in training order):\n\n{stream}",
        "## Summary\n\nAverages over the scenarios seen, tested after the last scenario "
        f"(d{last + 1}).\n\n" + format_table(SUMMARY_HEADERS, [_summary_row(metrics, style)]),
        "## ADE matrix (m)\n\nRow i: after training on scenario i; column j: tested on "
        "scenario j; blank above the diagonal. Last row: CV on scenario j's test windows.\n\n"
        + _matrix_table(metrics, "ade", style.metres, TRAINED_TESTED, "cv_ade"),
        "## FDE matrix (m)\n\n"
        + _matrix_table(metrics, "fde", style.metres, TRAINED_TESTED, "cv_fde"),
        "## Per scenario\n\n"
        + format_table(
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
        ),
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
        ),
    ]
    ckld = metrics.get("ckld")
    if ckld is not None and any(v is not None for row in ckld for v in row):
        sections.append(
            "## CKLD matrix (nats)\n\nRow i: CKLD(p_i || p_j) measured when scenario i arrived, "
            "column j an earlier scenario.\n\n"
            + _matrix_table(metrics, "ckld", style.nats, "current scenario \\ earlier scenario")
        )
    plots = [_image("ADE and FDE matrices", matrix_png)]
    if forgetting_png:
        plots.append(
            f"Forgetting of each earlier scenario after the last one, against its weighted CKLD "
            f"to the last scenario d{last + 1}.\n\n"
            + _image("forgetting vs weighted CKLD", forgetting_png)
        )
    else:
        plots.append(
            "No forgetting plot: this run measured no weighted CKLD to the last scenario "
            f"(strategy {metrics['strategy']!r} or a single scenario)."
        )
    plots.append(_image("seconds per epoch vs memory samples", cost_png))
    sections.append("## Plots\n\n" + "\n\n".join(plots))
    return _write_markdown(out_dir / REPORT_FILE, sections)


def summary_table(metrics: dict, style: ReportStyle = DEFAULT_STYLE) -> str:
    """A compact plain-text table of one run for the terminal (metres, seconds, samples)."""
    metrics = _check_metrics(metrics, "metrics")
    last = _last_row(metrics, "metrics")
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
    rows.append(["average", *_average_cells(metrics, style), "", "", ""])
    footer = (
        f"BWT {style.signed_metres(metrics['bwt'])} m (positive = error grew); "
        f"projections {metrics['projections']}, QP failures {metrics['qp_failures']}; "
        f"train {style.seconds(float(sum(metrics['train_seconds'])))} s"
    )
    title = f"{_run_label(metrics)}: errors after d{last + 1} (CV: constant velocity)"
    return "\n".join([title, _plain_table(headers, rows), footer])


def _checked_runs(runs: Sequence[dict], experiment: str) -> list[dict]:
    """Every run checked, with errors naming ``runs[k]``; SimloopError for an empty list."""
    if not runs:
        raise SimloopError(f"{experiment}: no runs given")
    return [_check_metrics(run, f"{experiment}: runs[{k}]") for k, run in enumerate(runs)]


def _mean(values: Sequence[float]) -> float:
    """Arithmetic mean of a non-empty sequence."""
    return float(np.mean(np.asarray(values, dtype=float)))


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

    @property
    def forgetting_ade(self) -> float:
        """ADE of d1 after learning d_j minus right after learning d1, metres."""
        return self.ade_after - self.ade_before

    @property
    def forgetting_fde(self) -> float:
        """FDE of d1 after learning d_j minus right after learning d1, metres."""
        return self.fde_after - self.fde_before


def forgetting_pairs(runs: Sequence[dict]) -> list[PairForgetting]:
    """Experiment I rows: per run, d1's forgetting after d_j (m) and their weighted CKLD (nats).

    d1 and d_j are each run's first two scenarios. A run that measured no weighted CKLD (e.g.
    vanilla) takes it from another run of the same pair that did; a pair without any stays None.
    """
    experiment = "forgetting report"
    runs = _checked_runs(runs, experiment)
    for k, run in enumerate(runs):
        names = run["scenarios"]
        if len(names) < 2 or names[0] == names[1]:
            raise SimloopError(
                f"{experiment}: runs[{k}] ({_run_label(run)}) must start with two different "
                f"scenarios d1 then d_j"
            )
        if run["ade"][1][1] is None:
            raise SimloopError(f"{experiment}: runs[{k}] ({_run_label(run)}) never finished d_j")
    _unique(
        [(r["strategy"], r["scenarios"][0], r["scenarios"][1]) for r in runs],
        experiment,
        lambda key: f"{key[0]} on {key[1]} then {key[2]}",
    )
    measured: dict[tuple[str, str], tuple[float, bool]] = {}
    for run in runs:
        if run["weighted_ckld"][1]:
            pair = (run["scenarios"][0], run["scenarios"][1])
            entry = (float(run["weighted_ckld"][1][0]), not run["divergence_fallback"][1])
            if pair not in measured or (entry[1] and not measured[pair][1]):
                measured[pair] = entry
    rows = []
    for run in runs:
        pair = (run["scenarios"][0], run["scenarios"][1])
        own = run["weighted_ckld"][1]
        wckld, reliable = (
            (float(own[0]), not run["divergence_fallback"][1])
            if own
            else measured.get(pair, (None, False))
        )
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
            )
        )
    return rows


def _fitted(rows: Sequence[PairForgetting], key: str) -> LineFit:
    """Line fit of forgetting (``forgetting_ade`` or ``forgetting_fde``) on reliable CKLDs."""
    usable = [r for r in rows if r.weighted_ckld is not None and r.reliable]
    return fit_line([r.weighted_ckld for r in usable], [getattr(r, key) for r in usable])


def _in_order(values: Iterable[str]) -> list[str]:
    """The distinct values in order of first appearance."""
    return list(dict.fromkeys(values))


def _forgetting_figure(rows: Sequence[PairForgetting], style: ReportStyle) -> Figure:
    """Two panels (ADE, FDE): d1's forgetting vs weighted CKLD, a fitted line per strategy."""
    figure = _figure(style, 2 * style.figure_width, style.figure_height)
    colours = matplotlib.colormaps[style.palette]
    for ax, key, label in zip(
        figure.subplots(1, 2), ("forgetting_ade", "forgetting_fde"), ("ADE", "FDE"), strict=True
    ):
        for number, strategy in enumerate(_in_order(r.strategy for r in rows)):
            colour = colours(number % colours.N)
            mine = [r for r in rows if r.strategy == strategy and r.weighted_ckld is not None]
            fit = _fitted(mine, key)
            r_text = "n/a" if fit.r is None else f"{fit.r:.3f}"
            for reliable in (True, False):
                part = [r for r in mine if r.reliable == reliable]
                if part:
                    ax.scatter(
                        [r.weighted_ckld for r in part],
                        [getattr(r, key) for r in part],
                        s=40,
                        facecolors=colour if reliable else "none",
                        edgecolors=colour,
                        label=f"{strategy}: r = {r_text}"
                        if reliable
                        else f"{strategy}: unreliable CKLD, not fitted",
                    )
            for row in mine:
                ax.annotate(
                    style.short(row.second),
                    (row.weighted_ckld, getattr(row, key)),
                    fontsize=7,
                    xytext=(4, 4),
                    textcoords="offset points",
                )
            if fit.slope is not None:
                fitted_x = [r.weighted_ckld for r in mine if r.reliable]
                xs = np.array([min(fitted_x), max(fitted_x)])
                ax.plot(xs, fit.slope * xs + fit.intercept, color=colour, linewidth=1.2)
        ax.axhline(0.0, color="grey", linewidth=0.8)
        ax.set_xlabel("weighted CKLD between d1 and d_j (nats)")
        ax.set_ylabel(f"forgetting of d1: {label} after d_j - after d1 (m)")
        ax.set_title(f"{label} forgetting vs traffic divergence", fontsize=10)
        ax.legend(fontsize=7)
    figure.suptitle("Experiment I: forgetting of d1 after learning d_j", fontsize=10)
    return figure


def write_forgetting_report(
    runs: Sequence[dict], out_dir: Path, style: ReportStyle = DEFAULT_STYLE
) -> Path:
    """Write Experiment I (``report.md``, ``forgetting_vs_wckld.png``); returns the report path."""
    rows = forgetting_pairs(runs)
    out_dir = Path(out_dir)
    table = format_table(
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
                style.nats(r.weighted_ckld)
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
    fits = []
    for strategy in _in_order(r.strategy for r in rows):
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
    sections = [
        "# Experiment I: forgetting against traffic divergence",
        UNITS_NOTE,
        "Each run learns d1 then d_j (its first two scenarios). Forgetting of d1 = its test ADE "
        "(FDE) after learning d_j minus right after learning d1, m; positive means forgotten. "
        "Weighted CKLD between d_j (current) and d1 (past), nats, measured when d_j arrived; a "
        "run that measured none (e.g. vanilla) takes it from a run of the same pair that did. "
        "Unreliable CKLDs (too few cases) are shown but not fitted.",
        "## Pairs\n\n" + table,
        "## Fit per strategy\n\nLeast-squares line forgetting = slope x weighted CKLD + "
        "intercept and Pearson's r over the pairs with a reliable weighted CKLD.\n\n"
        + format_table(
            [
                "strategy",
                "pairs fitted",
                "ADE slope (m/nat)",
                "ADE Pearson r",
                "FDE slope (m/nat)",
                "FDE Pearson r",
            ],
            fits,
        ),
    ]
    if any(r.weighted_ckld is not None for r in rows):
        png = _save_png(_forgetting_figure(rows, style), out_dir / FORGETTING_PNG, style)
        sections.append("## Plot\n\n" + _image("forgetting vs weighted CKLD", png))
    else:
        sections.append(
            "No plot: no run measured a weighted CKLD; add a run with a strategy that measures "
            "divergence (dgsm) on the same pairs."
        )
    return _write_markdown(out_dir / REPORT_FILE, sections)


def memory_per_past_task(metrics: Mapping) -> int:
    """Memory per past scenario of a run, samples: m_max while training its last scenario."""
    last = _last_row(metrics, "metrics")
    return int(max(metrics["allocation"][last], default=0))


def _streams(runs: Sequence[Mapping]) -> list[tuple[str, ...]]:
    """The runs' streams (scenario tuples) in order of first appearance."""
    return list(dict.fromkeys(tuple(r["scenarios"]) for r in runs))


def _memory_figure(runs: Sequence[dict], style: ReportStyle) -> Figure:
    """Two panels (avg ADE, avg FDE) against memory per past task, one line per stream."""
    figure = _figure(style, 2 * style.figure_width, style.figure_height)
    for ax, key, label in zip(
        figure.subplots(1, 2), ("avg_ade", "avg_fde"), ("ADE", "FDE"), strict=True
    ):
        for stream in _streams(runs):
            mine = sorted(
                (r for r in runs if tuple(r["scenarios"]) == stream), key=memory_per_past_task
            )
            ax.plot(
                [memory_per_past_task(r) for r in mine],
                [r[key] for r in mine],
                marker="o",
                label=f"{len(stream)} scenarios: {style.short(_stream_label(stream))}",
            )
        ax.set_xlabel("memory per past scenario (samples)")
        ax.set_ylabel(f"average {label} over the scenarios seen (m)")
        ax.set_title(f"Average {label} vs memory", fontsize=10)
        ax.set_ylim(bottom=0.0)
        ax.legend(fontsize=7)
    figure.suptitle("Experiment II: memory per past scenario", fontsize=10)
    return figure


def write_memory_report(
    runs: Sequence[dict], out_dir: Path, style: ReportStyle = DEFAULT_STYLE
) -> Path:
    """Write Experiment II (``report.md``, ``memory.png``); returns the report path.

    A run's memory per past scenario is the largest allocation while training its last
    scenario, m_max = M_cl // (c - 1) samples (GSM's equal share), 0 without memory.
    """
    experiment = "memory report"
    runs = _checked_runs(runs, experiment)
    _unique(
        [(tuple(r["scenarios"]), memory_per_past_task(r)) for r in runs],
        experiment,
        lambda key: f"{key[1]} samples per past scenario on {_stream_label(key[0])}",
    )
    out_dir = Path(out_dir)
    png = _save_png(_memory_figure(runs, style), out_dir / MEMORY_PNG, style)
    sections = [
        "# Experiment II: memory per past scenario",
        UNITS_NOTE + " " + BWT_NOTE,
        "Memory per past scenario = the largest number of memory samples one earlier scenario "
        "got while the run trained its last scenario (m_max = M_cl // (c - 1), GSM's equal "
        "share; 0 without memory).",
    ]
    for stream in _streams(runs):
        mine = sorted(
            (r for r in runs if tuple(r["scenarios"]) == stream), key=memory_per_past_task
        )
        sections.append(
            f"## {_stream_label(stream)}\n\n"
            + format_table(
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
                        *_average_cells(r, style),
                        style.signed_metres(r["bwt"]),
                        style.seconds(_mean(r["seconds_per_epoch"])),
                    ]
                    for r in mine
                ],
            )
        )
    sections.append("## Plot\n\n" + _image("average ADE and FDE vs memory", png))
    return _write_markdown(out_dir / REPORT_FILE, sections)


def cost_ratios(runs: Sequence[Mapping]) -> tuple[float | None, float | None]:
    """D-GSM / GSM ratios of mean seconds per epoch and of memory samples used (None if 0)."""
    by_name = {r["strategy"]: r for r in runs}
    dgsm, gsm = by_name["dgsm"], by_name["gsm"]
    gsm_time = _mean(gsm["seconds_per_epoch"])
    gsm_memory = float(sum(gsm["memory_samples_used"]))
    time_ratio = _mean(dgsm["seconds_per_epoch"]) / gsm_time if gsm_time > 0 else None
    memory_ratio = float(sum(dgsm["memory_samples_used"])) / gsm_memory if gsm_memory > 0 else None
    return time_ratio, memory_ratio


def _compare_figure(runs: Sequence[dict], style: ReportStyle) -> Figure:
    """Per stream: bars of the average errors, seconds per epoch and memory per strategy."""
    streams = _streams(runs)
    figure = _figure(style, 2.2 * style.figure_width, style.panel_height * len(streams))
    grid = figure.subplots(len(streams), 3, squeeze=False, width_ratios=[2, 1, 1])
    colours = matplotlib.colormaps[style.palette]
    everyone = _in_order(r["strategy"] for r in runs)
    for (errors_ax, time_ax, memory_ax), stream in zip(grid, streams, strict=True):
        mine = [r for r in runs if tuple(r["scenarios"]) == stream]
        width = 0.8 / len(mine)
        groups = np.arange(len(AVERAGE_KEYS))
        for number, run in enumerate(mine):
            colour = colours(everyone.index(run["strategy"]) % colours.N)
            bars = errors_ax.bar(
                groups + (number - (len(mine) - 1) / 2) * width,
                [run[key] for key in AVERAGE_KEYS],
                width,
                color=colour,
                label=run["strategy"],
            )
            errors_ax.bar_label(bars, fmt=f"%.{style.metre_digits - 1}f", fontsize=6)
        errors_ax.set_xticks(groups, [f"avg {ERROR_LABELS[k[4:]]}" for k in AVERAGE_KEYS])
        errors_ax.set_ylabel("error (m)")
        errors_ax.set_title(style.short(_stream_label(stream)), fontsize=9)
        errors_ax.legend(fontsize=7)
        strategies = [r["strategy"] for r in mine]
        bar_colours = [colours(everyone.index(s) % colours.N) for s in strategies]
        time_ax.bar(strategies, [_mean(r["seconds_per_epoch"]) for r in mine], color=bar_colours)
        time_ax.set_ylabel("mean time per epoch (s)")
        time_ax.set_title("training cost", fontsize=9)
        memory_ax.bar(strategies, [sum(r["memory_samples_used"]) for r in mine], color=bar_colours)
        memory_ax.set_ylabel("memory samples used, sum (samples)")
        memory_ax.set_title("memory", fontsize=9)
        for ax in (time_ax, memory_ax):
            ax.tick_params(axis="x", labelrotation=30, labelsize=7)
    figure.suptitle("Experiment III: strategies compared", fontsize=10)
    return figure


def write_compare_report(
    runs: Sequence[dict], out_dir: Path, style: ReportStyle = DEFAULT_STYLE
) -> Path:
    """Write Experiment III (``report.md``, ``compare.png``); returns the report path."""
    experiment = "compare report"
    runs = _checked_runs(runs, experiment)
    _unique(
        [(tuple(r["scenarios"]), r["strategy"]) for r in runs],
        experiment,
        lambda key: f"{key[1]} on {_stream_label(key[0])}",
    )
    out_dir = Path(out_dir)
    png = _save_png(_compare_figure(runs, style), out_dir / COMPARE_PNG, style)
    sections = [
        "# Experiment III: strategies compared",
        UNITS_NOTE + " " + BWT_NOTE,
        "Averages over the scenarios seen, tested after the last scenario. Time per epoch is "
        "the mean over the stream's scenarios; memory samples are summed over the scenarios.",
    ]
    for stream in _streams(runs):
        mine = [r for r in runs if tuple(r["scenarios"]) == stream]
        section = f"## {_stream_label(stream)}\n\n" + format_table(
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
                    *_average_cells(r, style),
                    style.signed_metres(r["bwt"]),
                    style.seconds(_mean(r["seconds_per_epoch"])),
                    str(int(sum(r["memory_samples_used"]))),
                    style.seconds(float(sum(r["train_seconds"]))),
                ]
                for r in mine
            ],
        )
        if {"dgsm", "gsm"} <= {r["strategy"] for r in mine}:
            time_ratio, memory_ratio = cost_ratios(mine)
            section += (
                f"\n\nD-GSM / GSM: time per epoch {style.ratio(time_ratio)}, memory samples "
                f"{style.ratio(memory_ratio)}."
            )
        sections.append(section)
    sections.append("## Plot\n\n" + _image("strategies compared", png))
    return _write_markdown(out_dir / REPORT_FILE, sections)


TICK_SECONDS = 0.1  # one tick of simloop.loop is one 10 Hz frame
FORGETTING_CURVE_PNG = "forgetting_curve.png"
ONLINE_ADE_PNG = "online_ade.png"
SEGMENT_MEMORY_PNG = "memory_per_segment.png"
STRESS_JSON = "stress.json"
STRESS_BARS_PNG = "stress_forgetting.png"
ONLINE_REQUIRED_KEYS = (
    "online",
    "segments",
    "forgetting_curve",
    "online_curve",
    "realtime_factor",
    "sim_seconds",
    "seconds",
    "rerun_seconds",
    "rerun_share",
    "faults",
    "train_steps",
    "skipped_steps",
    "projections",
    "qp_failures",
    "interrupted",
    "config",
)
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
    "over earlier scenarios j of (last held-out ADE of j - held-out ADE of j at the end of its "
    "own first segment), m; positive means the error grew, negative means later learning helped."
)


def _is_count(value: object) -> bool:
    """True for a non-negative int (bools are not counts)."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _is_optional_number(value: object) -> bool:
    """True for a number or null."""
    return value is None or _is_number(value)


def _is_number_map(value: object) -> bool:
    """True for a JSON object from names to numbers."""
    return isinstance(value, Mapping) and all(
        isinstance(k, str) and _is_number(v) for k, v in value.items()
    )


def _check_fields(
    entry: object, fields: Mapping[str, tuple[Callable[[object], bool], str]], where: str
) -> None:
    """SimloopError naming ``where`` and the field when ``entry`` lacks one or has a bad one."""
    if not isinstance(entry, Mapping):
        raise SimloopError(f"{where} must be a JSON object, not {type(entry).__name__}")
    for key, (valid, kind) in fields.items():
        if key not in entry:
            raise SimloopError(f"{where} lacks the key {key!r}")
        if not valid(entry[key]):
            raise SimloopError(f"{where}: key {key!r} is {entry[key]!r}, not {kind}")


def _check_list(
    metrics: Mapping,
    key: str,
    fields: Mapping[str, tuple[Callable[[object], bool], str]],
    where: str,
) -> None:
    """Check that ``metrics[key]`` is a list whose entries all carry ``fields``."""
    if not isinstance(metrics[key], list):
        raise SimloopError(f"{where}: key {key!r} must be a list")
    for number, entry in enumerate(metrics[key]):
        _check_fields(entry, fields, f"{where}: {key}[{number}]")


_NUMBER = (_is_number, "a number")
_COUNT = (_is_count, "a non-negative integer")
_TEXT = (lambda v: isinstance(v, str), "a string")
_FLAG = (lambda v: isinstance(v, bool), "true or false")
_NUMBER_MAP = (_is_number_map, "an object of numbers")


def _check_online_metrics(metrics: object, where: str) -> dict:
    """``metrics`` of an online run after checking what a report reads; SimloopError otherwise."""
    if not isinstance(metrics, Mapping):
        raise SimloopError(f"{where}: metrics must be a JSON object, not {type(metrics).__name__}")
    missing = [key for key in ONLINE_REQUIRED_KEYS if key not in metrics]
    if missing:
        raise SimloopError(
            f"{where}: online metrics lack the key(s) {', '.join(map(repr, missing))}"
        )
    if not isinstance(metrics["online"], Mapping):
        raise SimloopError(f"{where}: key 'online' must be an object of scenarios")
    optional = (_is_optional_number, "a number or null")
    for name, score in metrics["online"].items():
        _check_fields(
            score,
            {
                "ade": optional,
                "fde": optional,
                "cv_ade": optional,
                "cv_fde": optional,
                "predictions": _COUNT,
                "train_steps": _COUNT,
            },
            f"{where}: online[{name!r}]",
        )
    _check_list(
        metrics,
        "segments",
        {
            "scenario": _TEXT,
            "spec": _TEXT,
            "start_tick": _COUNT,
            "end_tick": _COUNT,
            "ticks": _COUNT,
            "memory": _NUMBER_MAP,
            "weighted_ckld": _NUMBER_MAP,
            "divergence_fallback": _FLAG,
        },
        where,
    )
    _check_list(
        metrics,
        "forgetting_curve",
        {
            "tick": _COUNT,
            "sim_time": _NUMBER,
            "current": _TEXT,
            "ade": _NUMBER_MAP,
            "cv_ade": _NUMBER_MAP,
        },
        where,
    )
    _check_list(
        metrics,
        "online_curve",
        {"tick": _COUNT, "sim_time": _NUMBER, "scenario": _TEXT, "ade": _NUMBER, "cv_ade": _NUMBER},
        where,
    )
    _check_fields(
        metrics,
        {
            key: _NUMBER
            for key in (
                "realtime_factor",
                "sim_seconds",
                "seconds",
                "rerun_seconds",
                "rerun_share",
                "train_steps",
                "skipped_steps",
                "projections",
                "qp_failures",
            )
        }
        | {"interrupted": _FLAG},
        where,
    )
    _check_fields(
        metrics["faults"],
        {"simulator_restarts": _NUMBER, "sink_failures": _NUMBER},
        f"{where}: faults",
    )
    config = metrics["config"]
    train = config.get("train") if isinstance(config, Mapping) else None
    if not (isinstance(train, Mapping) and isinstance(train.get("strategy"), str)):
        raise SimloopError(f"{where}: key 'config' must hold train.strategy (a string)")
    return dict(metrics)


@dataclass(frozen=True)
class _Span:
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

    @property
    def forgetting(self) -> float | None:
        """Last held-out ADE minus the lowest before it, m."""
        if self.last is None or self.lowest_before_last is None:
            return None
        return self.last - self.lowest_before_last

    @property
    def backward_transfer(self) -> float | None:
        """Last held-out ADE minus the one at the end of the scenario's first segment, m."""
        if self.last is None or self.at_first_segment_end is None:
            return None
        return self.last - self.at_first_segment_end


def _online_strategy(metrics: Mapping) -> str:
    """The run's strategy name (config.train.strategy)."""
    return metrics["config"]["train"]["strategy"]


def _online_names(metrics: Mapping) -> list[str]:
    """Every scenario the run saw, in order of first appearance."""
    return _in_order(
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


def _spans(metrics: Mapping) -> list[_Span]:
    """The segments on the time axis, plus the cut-short one of an interrupted run."""
    spans = [
        _Span(
            number + 1,
            s["scenario"],
            s["start_tick"] * TICK_SECONDS,
            s["end_tick"] * TICK_SECONDS,
            s["divergence_fallback"],
            True,
        )
        for number, s in enumerate(metrics["segments"])
    ]
    running = _interrupted_scenario(metrics)
    start = spans[-1].end if spans else 0.0
    if running is not None and metrics["sim_seconds"] > start:
        spans.append(
            _Span(len(spans) + 1, running, start, float(metrics["sim_seconds"]), False, False)
        )
    return spans


def _final_scenario(metrics: Mapping) -> str | None:
    """The scenario running at the end of the run (None if the run saw none)."""
    spans = _spans(metrics)
    if spans:
        return spans[-1].scenario
    curve = metrics["forgetting_curve"]
    return curve[-1]["current"] if curve else None


def _holdout_matrix(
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
    ticks, values = _holdout_matrix(metrics, names)
    _, cv = _holdout_matrix(metrics, names, "cv_ade")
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
        )
    return histories


def _mean_or_none(values: Iterable[float | None]) -> float | None:
    """Mean of the non-null values (None if there are none)."""
    present = [v for v in values if v is not None]
    return _mean(present) if present else None


def stress_figures(metrics: dict) -> dict:
    """Forgetting, BWT and held-out/online ADE figures of one online run (all in metres).

    ``forgetting[j]`` = last held-out ADE of j minus its lowest held-out ADE before that last
    measurement; ``bwt`` = mean over earlier scenarios j of (last held-out ADE of j minus the one
    at the end of j's first segment); earlier scenarios are all seen but the one running at the
    end. Positive means the error grew. Means skip scenarios without a value (None if none).
    The ``*_cv_ade`` figures are constant velocity's on the same windows.
    """
    metrics = _check_online_metrics(metrics, "stress figures")
    names = _online_names(metrics)
    histories = _holdout_histories(metrics, names)
    final = _final_scenario(metrics)
    earlier = [name for name in names if name != final]
    forgetting = {name: histories[name].forgetting for name in earlier}
    transfer = {name: histories[name].backward_transfer for name in earlier}
    final_ade = {name: h.last for name, h in histories.items() if h.last is not None}
    final_cv = {name: h.last_cv for name, h in histories.items() if h.last_cv is not None}
    return {
        "strategy": _online_strategy(metrics),
        "stream": [s["scenario"] for s in metrics["segments"]],
        "final_scenario": final,
        "earlier_scenarios": earlier,
        "forgetting": forgetting,
        "mean_forgetting": _mean_or_none(forgetting.values()),
        "bwt_per_scenario": transfer,
        "bwt": _mean_or_none(transfer.values()),
        "final_holdout_ade": final_ade,
        "mean_final_holdout_ade": _mean_or_none(final_ade.values()),
        "final_holdout_cv_ade": final_cv,
        "mean_final_holdout_cv_ade": _mean_or_none(final_cv.values()),
        "mean_online_ade": _mean_or_none(s["ade"] for s in metrics["online"].values()),
        "mean_online_cv_ade": _mean_or_none(s["cv_ade"] for s in metrics["online"].values()),
        "interrupted": metrics["interrupted"],
    }


def _scenario_colours(names: Sequence[str], style: ReportStyle) -> dict[str, tuple]:
    """One palette colour per scenario, in order of first appearance."""
    colours = matplotlib.colormaps[style.palette]
    return {name: colours(k % colours.N) for k, name in enumerate(names)}


def _shade_spans(
    ax, spans: Sequence[_Span], colour_of: Mapping[str, tuple], style: ReportStyle
) -> None:
    """Shade each segment in its scenario's colour, mark its start and label it at the top."""
    for span in spans:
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


def _time_axis(ax, metrics: Mapping, spans: Sequence[_Span]) -> None:
    """Simulated time on x from 0 to the end of the run (s)."""
    end = max([float(metrics["sim_seconds"]), *(s.end for s in spans)])
    ax.set_xlim(0.0, max(end, TICK_SECONDS))
    ax.set_xlabel("simulated time (s)")


CV_LINE = {"linestyle": "--", "linewidth": 1.0, "marker": "x", "markersize": 4}
"""How a CV (constant-velocity) reference line is drawn, in its scenario's colour (the markers
show a single measurement too)."""


def _cv_legend_entry(ax) -> None:
    """One legend entry "CV" for the dashed reference lines (drawn in each scenario's colour)."""
    ax.plot([], [], color="grey", label="CV (dashed, per scenario)", **CV_LINE)


def _forgetting_curve_figure(metrics: Mapping, names: Sequence[str], style: ReportStyle) -> Figure:
    """Held-out ADE of every scenario (and their mean) against simulated time, segments shaded;
    CV's held-out ADE of each scenario dashed in its colour."""
    figure = _figure(style, 1.5 * style.figure_width, style.figure_height)
    ax = figure.subplots()
    spans = _spans(metrics)
    colour_of = _scenario_colours(names, style)
    _shade_spans(ax, spans, colour_of, style)
    times = np.array([p["sim_time"] for p in metrics["forgetting_curve"]], dtype=float)
    _, values = _holdout_matrix(metrics, names)
    _, cv = _holdout_matrix(metrics, names, "cv_ade")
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
        _row_means(values),
        color="black",
        linestyle="-.",
        linewidth=1.0,
        label="mean over scenarios seen",
    )
    _cv_legend_entry(ax)
    _time_axis(ax, metrics, spans)
    ax.set_ylabel("held-out ADE (m)")
    ax.set_ylim(bottom=0.0)
    ax.set_title(f"Forgetting curve: {_online_strategy(metrics)}", fontsize=10)
    ax.legend(fontsize=7, loc="best")
    return figure


def _row_means(values: np.ndarray) -> np.ndarray:
    """Mean of each row's finite entries (NaN for a row without any)."""
    finite = np.isfinite(values)
    counts = finite.sum(axis=1)
    sums = np.where(finite, values, 0.0).sum(axis=1)
    return np.divide(sums, counts, out=np.full(len(values), np.nan), where=counts > 0)


def _online_ade_figure(metrics: Mapping, names: Sequence[str], style: ReportStyle) -> Figure:
    """Running online ADE of the current scenario against simulated time, one colour each;
    CV's running online ADE on the same agents dashed."""
    figure = _figure(style, 1.5 * style.figure_width, style.figure_height)
    ax = figure.subplots()
    spans = _spans(metrics)
    colour_of = _scenario_colours(names, style)
    _shade_spans(ax, spans, colour_of, style)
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
        labelled.add(name)
    if curve:
        _cv_legend_entry(ax)
    _time_axis(ax, metrics, spans)
    ax.set_ylabel("online ADE so far, current scenario (m)")
    ax.set_ylim(bottom=0.0)
    ax.set_title(f"Online (prequential) ADE: {_online_strategy(metrics)}", fontsize=10)
    ax.legend(fontsize=7, loc="best")
    return figure


def _segment_memory_figure(metrics: Mapping, names: Sequence[str], style: ReportStyle) -> Figure:
    """Grouped bars: memory samples allocated to each past scenario at the end of each segment."""
    segments = metrics["segments"]
    past = [name for name in names if any(name in s["memory"] for s in segments)]
    figure = _figure(style, max(style.figure_width, 0.9 * len(segments) + 2.0), style.figure_height)
    ax = figure.subplots()
    colour_of = _scenario_colours(names, style)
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
    ax.set_title(f"Memory per past scenario: {_online_strategy(metrics)}", fontsize=10)
    ax.legend(fontsize=7, title="past scenario", title_fontsize=7)
    return figure


def _online_summary_rows(metrics: Mapping, figures: Mapping, style: ReportStyle) -> list[list[str]]:
    """Quantity/value rows of an online run's summary."""
    faults = metrics["faults"]
    rows = [
        ["strategy", _online_strategy(metrics)],
        [
            "stream",
            _stream_label(
                [
                    f"s{s.number} {s.scenario}" + ("" if s.recorded else " (interrupted)")
                    for s in _spans(metrics)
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
        ["BWT (m, + = error grew)", style.signed_metres(figures["bwt"])],
        ["interrupted", "yes" if metrics["interrupted"] else "no"],
    ]
    if metrics.get("rss_mb"):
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
                style.metres(score["fde"]),
                style.metres(score["cv_fde"]),
                str(score["predictions"]),
                str(score.get("scored_agents", "")),
                str(score["train_steps"]),
                str(score.get("windows", "")),
                str(score.get("holdout_windows", "")),
                style.seconds(score.get("sim_seconds")),
            ]
        )
    return rows


def _segment_rows(metrics: Mapping, style: ReportStyle) -> list[list[str]]:
    """Per segment: spec, seed, start and length (s), memory, weighted CKLD, fallback."""
    rows = []
    for span in _spans(metrics):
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
                str(segment.get("seed", "")),
                style.seconds(span.start),
                style.seconds(segment["ticks"] * TICK_SECONDS),
                _pairs_text(list(memory), list(memory.values()), lambda m: str(int(m))),
                str(int(sum(memory.values()))),
                _pairs_text(
                    list(segment["weighted_ckld"]),
                    list(segment["weighted_ckld"].values()),
                    style.nats,
                ),
                "yes: equal allocation" if segment["divergence_fallback"] else "no",
            ]
        )
    return rows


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


def write_online_report(metrics: dict, out_dir: Path, style: ReportStyle = DEFAULT_STYLE) -> Path:
    """Write ``out_dir/report.md`` and its PNGs for one online run; returns the report's path."""
    metrics = _check_online_metrics(metrics, "online report")
    figures = stress_figures(metrics)
    names = _online_names(metrics)
    out_dir = Path(out_dir)
    plots = []
    if metrics["forgetting_curve"]:
        png = _save_png(
            _forgetting_curve_figure(metrics, names, style), out_dir / FORGETTING_CURVE_PNG, style
        )
        plots.append(
            "Held-out ADE of every scenario seen against simulated time; shaded bands are the "
            "segments (hatched: divergence fallback or interrupted).\n\n"
            + _image("forgetting curve", png)
        )
    else:
        plots.append(
            "No forgetting curve: the run made no held-out evaluation (it was shorter "
            "than one evaluation period)."
        )
    if metrics["online_curve"]:
        png = _save_png(_online_ade_figure(metrics, names, style), out_dir / ONLINE_ADE_PNG, style)
        plots.append(
            "Running online ADE of the current scenario.\n\n" + _image("online ADE over time", png)
        )
    else:
        plots.append("No online ADE curve: no prediction was scored at a logging tick.")
    if any(m > 0 for s in metrics["segments"] for m in s["memory"].values()):
        png = _save_png(
            _segment_memory_figure(metrics, names, style), out_dir / SEGMENT_MEMORY_PNG, style
        )
        plots.append(
            "Memory allocated to each past scenario at the end of each segment.\n\n"
            + _image("memory per past scenario", png)
        )
    sections = [
        f"# Online run report: {_online_strategy(metrics)}",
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
        "## Online error per scenario\n\nSummed over all visits of a scenario.\n\n"
        + format_table(
            [
                "scenario",
                "online ADE (m)",
                "online CV ADE (m)",
                "ADE / CV",
                "online FDE (m)",
                "online CV FDE (m)",
                "predictions",
                "scored agents",
                "train steps",
                "training windows",
                "held-out windows",
                "simulated (s)",
            ],
            _online_score_rows(metrics, names, style),
        ),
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
        ),
    ]
    if metrics["forgetting_curve"]:
        sections.append(
            f"## Held-out ADE at the end of the run\n\nLast measurement at "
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
    else:
        sections.append("## Held-out ADE at the end of the run\n\nNo held-out evaluation was made.")
    sections.append("## Plots\n\n" + "\n\n".join(plots))
    return _write_markdown(out_dir / REPORT_FILE, sections)


def online_summary(metrics: dict, style: ReportStyle = DEFAULT_STYLE) -> str:
    """A compact plain-text table of an online run for the terminal (metres, seconds)."""
    metrics = _check_online_metrics(metrics, "online summary")
    figures = stress_figures(metrics)
    names = _online_names(metrics)
    rows = [
        [
            name,
            style.metres(score["ade"]),
            style.metres(score["cv_ade"]),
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
    table = _plain_table(
        [
            "scenario",
            "ADE m",
            "CV ADE m",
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
        f"{style.signed_metres(figures['bwt']) or 'n/a'} m; CV = constant velocity on the same "
        "windows, held-out = last evaluation"
    )
    title = (
        f"{_online_strategy(metrics)} online: "
        + (_stream_label([s["scenario"] for s in metrics["segments"]]) or "no segment finished")
        + (" (interrupted)" if metrics["interrupted"] else "")
    )
    return "\n".join([title, table, footer])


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
            str(strategy): _check_online_metrics(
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


def _stress_curve_figure(
    perturbation: str, by_strategy: Mapping[str, dict], style: ReportStyle
) -> Figure:
    """Held-out ADE averaged over the scenarios seen against simulated time, one line each;
    CV's, dashed: one black line when every strategy had the same held-out windows (the usual
    case: the simulation does not depend on the learner), else one per strategy."""
    figure = _figure(style, 1.5 * style.figure_width, style.figure_height)
    ax = figure.subplots()
    runs = list(by_strategy.values())
    if _same_segments(runs):
        names = _online_names(runs[0])
        _shade_spans(ax, _spans(runs[0]), _scenario_colours(names, style), style)
    colours = matplotlib.colormaps[style.palette]
    baselines = []
    for number, (strategy, run) in enumerate(by_strategy.items()):
        names = _online_names(run)
        means = _row_means(_holdout_matrix(run, names)[1])
        times = np.array([p["sim_time"] for p in run["forgetting_curve"]], dtype=float)
        keep = np.isfinite(means)
        colour = colours(number % colours.N)
        ax.plot(times[keep], means[keep], marker="o", markersize=3, color=colour, label=strategy)
        cv = _row_means(_holdout_matrix(run, names, "cv_ade")[1])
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
    ax.set_xlim(0.0, max(max(float(run["sim_seconds"]) for run in runs), TICK_SECONDS))
    ax.set_xlabel("simulated time (s)")
    ax.set_ylabel("held-out ADE, mean over scenarios seen (m)")
    ax.set_ylim(bottom=0.0)
    ax.set_title(f"Stress test {perturbation!r}: held-out ADE over time", fontsize=10)
    ax.legend(fontsize=7, loc="best")
    return figure


def _stress_bars_figure(figures: Mapping[str, Mapping[str, dict]], style: ReportStyle) -> Figure:
    """Two panels of grouped bars (mean forgetting, BWT) per perturbation, one bar per strategy."""
    perturbations = list(figures)
    strategies = _in_order(s for by_strategy in figures.values() for s in by_strategy)
    figure = _figure(
        style, max(2 * style.figure_width, 1.6 * len(perturbations) + 3.0), style.figure_height
    )
    colours = matplotlib.colormaps[style.palette]
    groups = np.arange(len(perturbations))
    width = 0.8 / len(strategies)
    for ax, key, label in zip(
        figure.subplots(1, 2), ("mean_forgetting", "bwt"), ("Mean forgetting", "BWT"), strict=True
    ):
        for number, strategy in enumerate(strategies):
            values = [figures[p].get(strategy, {}).get(key) for p in perturbations]
            bars = ax.bar(
                groups + (number - (len(strategies) - 1) / 2) * width,
                [np.nan if v is None else v for v in values],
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
        ax.set_ylabel(f"{label} over earlier scenarios (m, + = error grew)", fontsize=9)
        ax.set_title(f"{label} per perturbation", fontsize=10)
        ax.legend(fontsize=7)
    figure.suptitle("Stress tests: forgetting of earlier scenarios", fontsize=10)
    return figure


def write_stress_report(
    runs: dict[str, dict[str, dict]], out_dir: Path, style: ReportStyle = DEFAULT_STYLE
) -> Path:
    """Write ``report.md``, ``stress.json`` and PNGs for stress runs; returns the report path.

    ``runs[perturbation][strategy]`` is an online run's metrics dict; the figures of each run
    are those of ``stress_figures`` (metres).
    """
    runs = _checked_stress_runs(runs)
    out_dir = Path(out_dir)
    figures = {p: {s: stress_figures(run) for s, run in by.items()} for p, by in runs.items()}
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
                    _pairs_text(
                        list(figure["forgetting"]),
                        list(figure["forgetting"].values()),
                        lambda v: style.signed_metres(v) or "n/a",
                    ),
                    style.ratio(run["realtime_factor"]),
                    str(run["faults"]["simulator_restarts"]),
                    "yes" if run["interrupted"] else "no",
                ]
            )
    plots = []
    for number, (perturbation, by_strategy) in enumerate(runs.items()):
        title = f"### {perturbation}\n\n"
        if not any(run["forgetting_curve"] for run in by_strategy.values()):
            plots.append(title + "No plot: no run of this perturbation made a held-out evaluation.")
            continue
        png = _save_png(
            _stress_curve_figure(perturbation, by_strategy, style),
            out_dir / f"holdout_ade_{number + 1}_{_file_slug(perturbation)}.png",
            style,
        )
        plots.append(title + _image(f"held-out ADE over time, {perturbation}", png))
    bars_png = _save_png(_stress_bars_figure(figures, style), out_dir / STRESS_BARS_PNG, style)
    sections = [
        "# Stress tests: online runs under perturbations",
        ONLINE_UNITS_NOTE + " " + ONLINE_FORGETTING_NOTE,
        "Mean online ADE = mean over scenarios of their online ADE; final held-out ADE = mean "
        "over scenarios of their last held-out ADE; the CV columns are the same means of the "
        f"constant-velocity baseline. The figures are also in `{STRESS_JSON}`.",
        "## Figures per perturbation and strategy\n\n"
        + format_table(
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
        ),
        "## Held-out ADE over time\n\nMean over the scenarios seen so far at each evaluation "
        "(it steps when a new scenario joins).\n\n" + "\n\n".join(plots),
        "## Forgetting\n\n" + _image("mean forgetting and BWT per perturbation", bars_png),
    ]
    return _write_markdown(out_dir / REPORT_FILE, sections)
