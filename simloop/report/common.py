"""What every report kind shares: style, tables, figures, files, line fits and value checks.

Nothing here reads a metrics key by itself; the kinds (``offline``, ``experiments``,
``online``, ``stress``) hand it numbers and text, and the metrics types (TypedDicts) whose
fields ``check_typed`` checks. Files written: none on its own account, but every report file
goes through ``save_png`` (PNGs first) and ``write_markdown`` (the report last), each
atomically through ``scenarios.cache.write_atomic``, so a crash never leaves a
half-written file nor a report linking to a plot that does not exist. Figures are built on
their own ``Figure`` with the Agg canvas (no pyplot, no global figure state).

Units: ADE, FDE, minADE, minFDE, forgetting and BWT in metres; times in seconds; CKLD and
weighted CKLD in nats; memory in samples. Signs: forgetting is "later error minus the lowest
earlier one", so positive means forgotten; BWT has the sign of Lopez-Paz and Ranzato's (GEM),
"error right after learning minus later error", so negative means the error grew.
"""

from __future__ import annotations

import functools
import io
import math
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scenarios.cache import write_atomic
from simloop.errors import SimloopError

if typing.TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.colors import Colormap
    from matplotlib.figure import Figure

REPORT_FILE = "report.md"
METRICS_FILE = "metrics.json"
"""A run's metrics, beside its report: written by ``simloop train|run|demo|stress``."""

CV_NOTE = (
    "CV = constant velocity, the baseline that extrapolates each agent's last observed per-step "
    "displacement, scored on the same windows; a ratio model / CV below 1.00x means the model "
    "beats it."
)
UNITS_NOTE = (
    "Units: ADE, FDE, minADE, minFDE, forgetting and BWT in metres (m); times in seconds (s); "
    "CKLD and weighted CKLD in nats; memory in samples. " + CV_NOTE
)
INTERVAL_LABEL = "weighted CKLD: interval over the MDN repeats"
"""Legend entry of the horizontal error bars every plot of a weighted CKLD draws."""
BWT_NOTE = (
    "BWT = mean over earlier scenarios j of (ADE of j right after learning it - ADE of j after "
    "the last scenario), m, Lopez-Paz and Ranzato's (GEM) BWT on negative error: negative means "
    "the error grew (forgetting), positive means later learning helped. Forgetting of j = ADE "
    "of j after the last scenario - its lowest ADE before, m: positive means forgotten."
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

    def nats_interval(self, value: float | None, interval: Sequence[float] | None) -> str:
        """A divergence and its interval over the repeats: ``61.2 (58.0-64.1)`` (the value
        alone without an interval)."""
        if value is None or not interval:
            return self.nats(value)
        return f"{self.nats(value)} ({self.nats(interval[0])}-{self.nats(interval[1])})"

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


def spearman(x: Sequence[float], y: Sequence[float]) -> float | None:
    """Spearman's rank correlation (ties share their mean rank); None below 2 values or when
    either side is constant."""
    if len(x) != len(y) or len(x) < 2:
        return None
    rx, ry = _ranks(x), _ranks(y)
    if rx.std() == 0 or ry.std() == 0:
        return None
    return round(float(np.corrcoef(rx, ry)[0, 1]), 4)


def _ranks(values: Sequence[float]) -> np.ndarray:
    """0-based ranks of ``values``, tied values sharing their mean rank."""
    data = np.asarray(values, dtype=float)
    ranks = np.empty(len(data))
    ranks[np.argsort(data, kind="stable")] = np.arange(len(data))
    for value in np.unique(data):
        tied = data == value
        ranks[tied] = ranks[tied].mean()
    return ranks


def mean(values: Sequence[float]) -> float:
    """Arithmetic mean of a non-empty sequence."""
    return float(np.mean(np.asarray(values, dtype=float)))


def mean_or_none(values: Iterable[float | None]) -> float | None:
    """Mean of the non-null values (None if there are none)."""
    present = [v for v in values if v is not None]
    return mean(present) if present else None


def in_order(values: Iterable[str]) -> list[str]:
    """The distinct values in order of first appearance."""
    return list(dict.fromkeys(values))


# Value checks of the metrics a report reads.


def is_number(value: object) -> bool:
    """True for an int or float (bools are not numbers here)."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def is_count(value: object) -> bool:
    """True for a non-negative int (bools are not counts)."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def is_optional_number(value: object) -> bool:
    """True for a number or null."""
    return value is None or is_number(value)


def is_number_map(value: object) -> bool:
    """True for a JSON object from names to numbers."""
    return isinstance(value, Mapping) and all(
        isinstance(k, str) and is_number(v) for k, v in value.items()
    )


Field = tuple[Callable[[object], bool], str]
"""A field check: the test a value must pass and what it must be, for the error message."""

NUMBER: Field = (is_number, "a number")
OPTIONAL_NUMBER: Field = (is_optional_number, "a number or null")
COUNT: Field = (is_count, "a non-negative integer")
TEXT: Field = (lambda v: isinstance(v, str), "a string")
FLAG: Field = (lambda v: isinstance(v, bool), "true or false")
NUMBER_MAP: Field = (is_number_map, "an object of numbers")
NUMBER_LIST: Field = (
    lambda v: isinstance(v, list) and all(is_number(x) for x in v),
    "a list of numbers",
)
OBJECT: Field = (lambda v: isinstance(v, Mapping), "an object")

_SCALAR_FIELDS: dict[object, Field] = {
    bool: FLAG,
    int: COUNT,
    float: NUMBER,
    str: TEXT,
    float | None: OPTIONAL_NUMBER,
}


@functools.cache
def typed_hints(kind: type) -> dict[str, object]:
    """The resolved field types of the metrics TypedDict ``kind``, in its order, ``Annotated``
    marks kept."""
    return typing.get_type_hints(kind, include_extras=True)


def required_keys(kind: type) -> tuple[str, ...]:
    """The keys every ``kind`` (a TypedDict) holds, in its order."""
    return tuple(key for key in typed_hints(kind) if key in kind.__required_keys__)


def check_required_keys(metrics: object, kind: type, where: str, what: str = "metrics") -> None:
    """SimloopError unless ``metrics`` is an object holding every required key of ``kind`` (a
    TypedDict); the error lists all the missing ones."""
    if not isinstance(metrics, Mapping):
        raise SimloopError(f"{where}: metrics must be a JSON object, not {type(metrics).__name__}")
    missing = [key for key in required_keys(kind) if key not in metrics]
    if missing:
        raise SimloopError(f"{where}: {what} lack the key(s) {', '.join(map(repr, missing))}")


def _type_field(hint: object) -> Field | None:
    """The check of a value of the metrics field type ``hint``: bool, int (a count: metrics
    hold no negative integer), float, str, float | None, objects of numbers, lists of numbers
    and other objects; None for a TypedDict, a list or object of them (``check_typed`` goes
    into those) and other lists (each report kind checks their shapes)."""
    if hint in _SCALAR_FIELDS:
        return _SCALAR_FIELDS[hint]
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is dict and not typing.is_typeddict(args[1]):
        return NUMBER_MAP if args[1] in (int, float) else OBJECT
    if origin is list and args[0] in (int, float):
        return NUMBER_LIST
    return None


def check_typed(entry: object, kind: type, where: str) -> None:
    """SimloopError naming ``where`` and the field unless ``entry`` is an object holding every
    required key of the TypedDict ``kind``, each value of its field's type (``_type_field``;
    ``Annotated`` marks left aside), nested TypedDicts, and lists and objects of them, checked
    the same way."""
    if not isinstance(entry, Mapping):
        raise SimloopError(f"{where} must be a JSON object, not {type(entry).__name__}")
    for key, hint in typed_hints(kind).items():
        if key not in entry:
            if key in kind.__required_keys__:
                raise SimloopError(f"{where} lacks the key {key!r}")
            continue
        value = entry[key]
        if typing.get_origin(hint) is typing.Annotated:
            hint = hint.__origin__
        field = _type_field(hint)
        if field is not None:
            valid, what = field
            if not valid(value):
                raise SimloopError(f"{where}: key {key!r} is {value!r}, not {what}")
            continue
        args = typing.get_args(hint)
        if typing.is_typeddict(hint):
            check_typed(value, hint, f"{where}: {key}")
        elif typing.get_origin(hint) is list and typing.is_typeddict(args[0]):
            if not isinstance(value, list):
                raise SimloopError(f"{where}: key {key!r} must be a list")
            for number, item in enumerate(value):
                check_typed(item, args[0], f"{where}: {key}[{number}]")
        elif typing.get_origin(hint) is dict and typing.is_typeddict(args[1]):
            if not isinstance(value, Mapping):
                raise SimloopError(f"{where}: key {key!r} must be an object of scenarios")
            for name, item in value.items():
                check_typed(item, args[1], f"{where}: {key}[{name!r}]")


# Text: tables and labels.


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


def plain_table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """An aligned plain-text table: first column left-justified, the others right-justified."""
    widths = [max(len(str(r[i])) for r in [headers, *rows]) for i in range(len(headers))]

    def line(cells: Sequence[str]) -> str:
        first = str(cells[0]).ljust(widths[0])
        rest = [str(c).rjust(w) for c, w in zip(cells[1:], widths[1:], strict=True)]
        return "  ".join([first, *rest]).rstrip()

    rule = "-" * (sum(widths) + 2 * (len(widths) - 1))
    return "\n".join([line(headers), rule, *(line(r) for r in rows)])


def stream_label(names: Sequence[str]) -> str:
    """The stream's scenario names joined by arrows."""
    return " → ".join(names)


def pairs_text(names: Sequence[str], values: Sequence[float], fmt) -> str:
    """``name: value, ...`` for a per-past-scenario list ("-" when it is empty)."""
    if not values:
        return "-"
    return ", ".join(f"{name}: {fmt(value)}" for name, value in zip(names, values, strict=True))


def ckld_pairs_text(
    names: Sequence[str],
    values: Sequence[float],
    intervals: Sequence[Sequence[float]] | None,
    style: ReportStyle,
) -> str:
    """``name: value (low-high), ...`` for weighted CKLDs with their intervals, if recorded."""
    if not intervals:
        return pairs_text(names, values, style.nats)
    pairs = list(zip(values, intervals, strict=True))
    return pairs_text(names, pairs, lambda pair: style.nats_interval(*pair))


# Files: figures, PNGs and the markdown report.


def new_figure(style: ReportStyle, width: float, height: float) -> Figure:
    """A new figure of ``width`` x ``height`` inches on its own Agg canvas."""
    # matplotlib is imported when a report draws: not in the start-up of every command
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width, height), dpi=style.dpi, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def colormap(name: str) -> Colormap:
    """matplotlib's colormap ``name``."""
    import matplotlib

    return matplotlib.colormaps[name]


def two_panel_figure(
    style: ReportStyle,
    width: float,
    panels: Sequence[tuple[str, str]],
    draw: Callable[[Axes, str, str], None],
    title: str,
) -> Figure:
    """Two panels side by side under ``title``: ``draw(ax, key, label)`` fills each of the two
    ``panels`` (key, label)."""
    figure = new_figure(style, width, style.figure_height)
    for ax, (key, label) in zip(figure.subplots(1, 2), panels, strict=True):
        draw(ax, key, label)
    figure.suptitle(title, fontsize=10)
    return figure


def label_axes(ax: Axes, xlabel: str, ylabel: str, title: str) -> None:
    """Axis labels, a ``title`` and the legend of one panel."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7)


def label_points(ax: Axes, points: Iterable[tuple[str, float, float]]) -> None:
    """Write each (label, x, y) point's label just above and right of it."""
    for label, x, y in points:
        ax.annotate(label, (x, y), fontsize=7, xytext=(4, 4), textcoords="offset points")


def save_png(figure: Figure, path: Path, style: ReportStyle) -> str:
    """Write ``figure`` to ``path`` as PNG atomically; returns the file name for links."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=style.dpi)
    write_atomic(path, buffer.getvalue())
    return path.name


def write_markdown(path: Path, sections: Sequence[str]) -> Path:
    """Write the report's sections atomically; returns ``path``."""
    write_atomic(path, ("\n\n".join(sections).rstrip() + "\n").encode("utf-8"))
    return path


def markdown_image(title: str, file_name: str) -> str:
    """A markdown image with a relative link."""
    return f"![{title}]({file_name})"
