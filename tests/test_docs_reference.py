"""The reference pages against what they describe: ``docs/cli.md`` against the parser,
``docs/metrics.md`` against the metrics TypedDicts and real metrics files, ``docs/recording.md``
against a real recording. Each test fails when a page and the code drift apart."""

from __future__ import annotations

import argparse
import json
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from rerun.chunk import RrdReader

import simloop.metrics
from dgsm.trainer import OfflineMetrics, RunResults
from scenarios import spec as spec_module
from simloop import clidoc
from simloop.cli import main
from simloop.clidoc import REGENERATE, cli_reference
from simloop.viz import VizStyle
from tests.simloop.test_loop import FAST
from tests.typed_keys import key_mismatches

DOCS = Path(__file__).resolve().parents[1] / "docs"
STREAM = "fake:lanes,fake:weave"
FAST_ONLINE = [*FAST, "--mdn-epochs", "2", "--divergence-repeats", "1"]
"""Online options that keep a two-scenario run of the fake source to a few seconds, with
every kind of entity and figure in it (memory allocations and weighted CKLDs included)."""


@dataclass
class Section:
    """One headed part of a Markdown page: its text lines and the cells of its tables' rows
    (header and rule rows left out), code spans unquoted."""

    lines: list[str] = field(default_factory=list)
    rows: list[list[str]] = field(default_factory=list)


def sections(path: Path) -> dict[str, Section]:
    """The sections of the page at ``path`` by heading text (without the ``#``s)."""
    found: dict[str, Section] = {}
    current = found.setdefault("", Section())
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("#"):
            current = found.setdefault(line.lstrip("#").strip(), Section())
        elif re.fullmatch(r"\|[-| ]+\|", line):
            current.rows.pop()  # the header row above the rule
        elif line.startswith("|"):
            cells = re.split(r"(?<!\\)\|", line.strip()[1:-1])
            current.rows.append([c.strip().strip("`").replace(r"\|", "|") for c in cells])
        else:
            current.lines.append(line)
    return found


# --- docs/cli.md ------------------------------------------------------------------------------


def test_the_cli_reference_is_current():
    written = (DOCS / "cli.md").read_text(encoding="utf-8")
    assert written == cli_reference(), f"docs/cli.md is not the parser's: run `{REGENERATE}`"


def test_the_cli_reference_shows_no_default_of_this_machine(monkeypatch):
    parser = argparse.ArgumentParser(prog="simloop")
    parser.add_argument("--root", help="a folder (default: $HOME/data)")
    parser.add_argument("--weights", default=clidoc.PROJECT / "simloop" / "assets" / "w.pt")
    monkeypatch.setattr(clidoc, "build_parser", lambda: parser)
    rows = [line for line in cli_reference().splitlines() if line.startswith("| `--")]
    assert rows == [
        "| `--root` | `ROOT` | $HOME/data | a folder |",
        "| `--weights` | `WEIGHTS` | `simloop/assets/w.pt` |  |",
    ]
    parser.add_argument("--cache", default=clidoc.PROJECT.parent / "cache")
    with pytest.raises(ValueError, match=r"simloop --cache: default .* is a path of this machine"):
        cli_reference()


# --- docs/metrics.md --------------------------------------------------------------------------

_JSON_NAMES = {int: "integer", float: "number", str: "string", bool: "boolean"}
_JSON_NAMES |= {type(None): "null", typing.Any: "any"}


def json_type(hint) -> str:
    """A field's type as docs/metrics.md writes it: ``list of (number or null)``, ``object of
    OnlineScore`` (a TypedDict by its name)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if typing.is_typeddict(hint):
        return hint.__name__
    if origin in (typing.Union, types.UnionType):
        return " or ".join(json_type(arg) for arg in args)
    if origin in (list, dict):
        inner = args[-1]
        text = json_type(inner)
        if typing.get_origin(inner) in (typing.Union, types.UnionType):
            text = f"({text})"
        return f"{'list' if origin is list else 'object'} of {text}"
    return _JSON_NAMES[hint]


def metrics_types() -> list[type]:
    """Every public TypedDict of the metrics files: those of ``simloop.metrics``, train's
    ``OfflineMetrics`` and ``RunResults``, and every TypedDict their fields hold."""
    found: list[type] = []
    todo = [v for v in vars(simloop.metrics).values() if typing.is_typeddict(v)]
    todo += [OfflineMetrics, RunResults]
    while todo:
        kind = todo.pop(0)
        if kind in found or kind.__name__.startswith("_"):
            continue
        found.append(kind)
        for hint in typing.get_type_hints(kind).values():
            stack = [hint]
            while stack:
                part = stack.pop()
                stack += typing.get_args(part)
                if typing.is_typeddict(part):
                    todo.append(part)
    return found


def documented_fields(page: dict[str, Section], name: str) -> dict[str, str]:
    """key -> type of the section ``name``, with those of the sections it includes ("Every key
    of [`RunResults`](...)")."""
    section = page[name]
    fields = {row[0]: row[1] for row in section.rows}
    for line in section.lines:
        for included in re.findall(r"Every key of \[`(\w+)`\]", line):
            fields |= documented_fields(page, included)
    return fields


def test_every_metrics_type_is_documented_key_for_key():
    page = sections(DOCS / "metrics.md")
    kinds = metrics_types()
    problems = []
    for kind in kinds:
        name = kind.__name__
        if name not in page:
            problems.append(f"no '### {name}' section")
            continue
        documented = documented_fields(page, name)
        hints = typing.get_type_hints(kind)
        if missing := sorted(set(hints) - set(documented)):
            problems.append(f"{name}: keys not documented: {missing}")
        if extra := sorted(set(documented) - set(hints)):
            problems.append(f"{name}: documented keys it does not have: {extra}")
        problems += [
            f"{name}.{key}: documented as {documented[key]!r}, the code says {json_type(hint)!r}"
            for key, hint in hints.items()
            if key in documented and documented[key] != json_type(hint)
        ]
    tables = {heading for heading, section in page.items() if section.rows}
    if strangers := sorted(tables - {kind.__name__ for kind in kinds} - {"stress.json"}):
        problems.append(f"tables of no metrics type: {strangers}")
    assert problems == [], "docs/metrics.md and the metrics types differ:\n" + "\n".join(problems)


@pytest.fixture(scope="module")
def fake_runs(tmp_path_factory):
    """A folder for runs on the test-only fake source (registered while the module's tests
    run, with a cache of their own)."""
    root = tmp_path_factory.mktemp("runs")
    with pytest.MonkeyPatch.context() as patch:
        patch.setitem(spec_module.SOURCES, "fake", "tests.scenarios.fake_source")
        patch.setenv("SIMLOOP_CACHE", str(root / "cache"))
        yield root


@pytest.fixture(scope="module")
def online_run(fake_runs) -> Path:
    """The folder of a short ``simloop run`` over two scenarios, its recording saved."""
    out = fake_runs / "run"
    argv = ["run", "--stream", STREAM, "--rerun", "save", "--out", str(out), *FAST_ONLINE]
    assert main(argv) == 0
    return out


def test_metrics_files_hold_the_documented_keys(fake_runs, online_run):
    train = fake_runs / "train"
    argv = ["train", "--stream", STREAM, "--samples", "60", "--epochs", "1", "--batch-size", "16"]
    argv += ["--memory-cl", "20", "--min-cases", "0", "--mdn-epochs", "2", "--quiet"]
    assert main([*argv, "--divergence-repeats", "1", "--out", str(train)]) == 0
    stress = fake_runs / "stress"
    argv = ["stress", "--stream", STREAM, "--perturbations", "abrupt", "--strategies", "vanilla"]
    assert main([*argv, "--out", str(stress), *FAST_ONLINE]) == 0
    offline = json.loads((train / "metrics.json").read_text())
    online = json.loads((online_run / "metrics.json").read_text())
    figures = json.loads((stress / "stress.json").read_text())
    page = sections(DOCS / "metrics.md")
    assert set(online) == set(typing.get_type_hints(simloop.metrics.OnlineMetrics))
    assert key_mismatches(online, simloop.metrics.OnlineMetrics, "run metrics.json") == []
    assert key_mismatches(offline, OfflineMetrics, "train metrics.json") == []
    assert set(figures) == set(documented_fields(page, "stress.json"))
    for perturbation, by_strategy in figures["runs"].items():
        for strategy, entry in by_strategy.items():
            where = f"stress.json runs.{perturbation}.{strategy}"
            assert key_mismatches(entry, simloop.metrics.StressFigures, where) == []


# --- docs/recording.md ------------------------------------------------------------------------


@dataclass
class Entity:
    """A row of the entity tree of docs/recording.md and what the recording holds under it."""

    pattern: str
    archetypes: set[str]
    timelines: set[str]
    always: bool
    paths: set[str] = field(default_factory=set)
    found_archetypes: set[str] = field(default_factory=set)
    found_timelines: set[str] = field(default_factory=set)

    def matches(self, path: str) -> bool:
        """Whether the entity path ``path`` is one of this row's (a ``<placeholder>`` stands for
        one path part)."""
        wildcard = re.sub(r"<\w+>", "[^/]+", re.escape(self.pattern.lstrip("/")))
        return re.fullmatch(wildcard, path) is not None


def documented_entities() -> list[Entity]:
    """The rows of the entity tree of docs/recording.md."""
    return [
        Entity(
            pattern,
            {a.strip() for a in archetypes.split(",")},
            {t.strip() for t in timelines.split(",")},
            present == "always",
        )
        for pattern, archetypes, timelines, present, _ in sections(DOCS / "recording.md")[
            "Entity tree"
        ].rows
    ]


def archetype_of(column: str) -> str:
    """The archetype a recording's component column belongs to (``LineStrips2D:strips``: a
    LineStrips2D); a column without one is an ``AnyValues`` field."""
    return column.split(":", 1)[0] if ":" in column else "AnyValues"


def test_the_recording_holds_the_documented_entity_tree(online_run):
    entities = documented_entities()
    strangers: set[str] = set()
    for chunk in RrdReader(online_run / "recording.rrd").stream():
        path = chunk.entity_path.lstrip("/").replace("\\", "")
        entity = next((e for e in entities if e.matches(path)), None)
        if entity is None:
            strangers.add(f"/{path}")
            continue
        entity.paths.add(path)
        columns = set(chunk.to_record_batch().schema.names) - set(chunk.timeline_names)
        entity.found_archetypes |= {
            archetype_of(c) for c in columns if not c.startswith("rerun.controls.")
        }
        entity.found_timelines |= {"static"} if chunk.is_static else set(chunk.timeline_names)
    problems = []
    if strangers:
        shown = ", ".join(sorted(strangers)[:5])
        problems.append(f"recorded, not in the entity tree: {shown} ({len(strangers)} paths)")
    for entity in entities:
        if not entity.paths:
            if entity.always:
                problems.append(f"{entity.pattern}: documented as always, not recorded")
            continue
        if entity.found_archetypes != entity.archetypes:
            problems.append(
                f"{entity.pattern}: archetypes {sorted(entity.found_archetypes)} recorded, "
                f"{sorted(entity.archetypes)} documented"
            )
        if entity.found_timelines != entity.timelines:
            problems.append(
                f"{entity.pattern}: timelines {sorted(entity.found_timelines)} recorded, "
                f"{sorted(entity.timelines)} documented"
            )
    assert problems == [], "docs/recording.md and the recording differ:\n" + "\n".join(problems)


def test_the_documented_classes_are_the_annotation_context():
    rows = sections(DOCS / "recording.md")["Classes"].rows
    documented = [(int(i), name, tuple(int(c) for c in rgb.split(","))) for i, name, rgb in rows]
    assert documented == list(VizStyle().classes())
