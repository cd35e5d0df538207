"""Scenario specs (``source:name?key=value&...``), parameter definitions and the source registry."""

from __future__ import annotations

import importlib
from collections.abc import Generator, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Protocol
from urllib.parse import parse_qsl

import numpy as np

from scenarios import seeds
from scenarios.errors import ScenarioError, quoted, shown
from scenarios.tracks import Tracks

Value = float | int | str


@dataclass(frozen=True)
class Param:
    """One tunable of a scenario: default, the range a user may set, the range seeds draw from.

    A value given in the spec is used as it is (checked against ``low``..``high`` or ``choices``).
    A value not given is drawn from ``vary`` (a sub-range, or a tuple of choices) with the
    scenario's seed, so each seed is one reproducible variant; without ``vary`` the default holds.
    """

    name: str
    default: Value
    help: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    vary: tuple = ()

    @property
    def kind(self) -> type:
        """The Python type of the value: int, float or str."""
        return type(self.default)

    def parse(self, text: str, where: str) -> Value:
        """The value of ``text`` for this parameter; ScenarioError if malformed or out of range."""
        if self.kind is str:
            value: Value = text
        else:
            try:
                value = self.kind(float(text)) if self.kind is int else float(text)
            except ValueError:
                raise ScenarioError(
                    f"{where}: parameter {self.name}={quoted(text)} is not a number"
                ) from None
            if self.kind is int and float(text) != int(float(text)):
                raise ScenarioError(
                    f"{where}: parameter {self.name}={quoted(text)} must be an integer"
                )
        self.check(value, where)
        return value

    def check(self, value: Value, where: str) -> None:
        """Raise ScenarioError if ``value`` is outside the allowed range or choices."""
        if self.choices and value not in self.choices:
            raise ScenarioError(
                f"{where}: parameter {self.name}={quoted(value)} not one of "
                f"{', '.join(self.choices)}"
            )
        if self.kind is not str:
            if not np.isfinite(value):
                raise ScenarioError(f"{where}: parameter {self.name}={quoted(value)} is not finite")
            if (self.low is not None and value < self.low) or (
                self.high is not None and value > self.high
            ):
                raise ScenarioError(
                    f"{where}: parameter {self.name}={value} out of range [{self.low}, {self.high}]"
                )

    def draw(self, rng: np.random.Generator) -> Value:
        """A seeded variant value from ``vary``, or the default when the parameter does not vary."""
        if not self.vary:
            return self.default
        if self.kind is str:
            return self.vary[int(rng.integers(len(self.vary)))]
        lo, hi = self.vary
        if self.kind is int:
            return int(rng.integers(int(lo), int(hi) + 1))
        return float(rng.uniform(lo, hi))

    def describe(self) -> str:
        """One line for ``simloop scenarios``: default, seeded variation and allowed range."""
        parts = [f"default {self.default}"]
        if self.vary:
            parts.append(
                f"varies {'|'.join(map(str, self.vary))} by seed"
                if self.kind is str
                else f"varies {self.vary[0]}..{self.vary[1]} by seed"
            )
        if self.choices:
            parts.append(f"one of {'|'.join(self.choices)}")
        elif self.low is not None or self.high is not None:
            parts.append(f"range {self.low}..{self.high}")
        return ", ".join(parts)


@dataclass(frozen=True)
class ScenarioDef:
    """A named scenario of a source with its parameters."""

    name: str
    help: str
    params: tuple[Param, ...] = ()

    def param(self, name: str) -> Param | None:
        """The parameter called ``name``, or None."""
        return next((p for p in self.params if p.name == name), None)


def checked_params(
    definition: ScenarioDef, params: Mapping[str, Value], where: str
) -> dict[str, Value]:
    """All parameters of ``definition``: given ones checked, missing ones at their defaults."""
    for name in params:
        if definition.param(name) is None:
            valid = ", ".join(p.name for p in definition.params)
            raise ScenarioError(
                f"{where}: unknown parameter {quoted(name)}; valid parameters: {valid}"
            )
    resolved: dict[str, Value] = {}
    for param in definition.params:
        value = params.get(param.name, param.default)
        if param.kind is not str:
            if isinstance(value, str | bool) or not isinstance(value, int | float | np.number):
                raise ScenarioError(
                    f"{where}: parameter {param.name}={quoted(value)} is not a number"
                )
            if param.kind is int and not float(value).is_integer():
                raise ScenarioError(
                    f"{where}: parameter {param.name}={quoted(value)} must be an integer"
                )
            value = param.kind(value)
        param.check(value, where)
        resolved[param.name] = value
    return resolved


def checked_request(
    source: Source,
    scenario: str,
    params: Mapping[str, Value],
    seed: int,
    options: Mapping[str, str],
    chunk_frames: int,
) -> dict[str, Value]:
    """The one check of a ``Source.open`` request, which every source makes first: a scenario
    the source offers, a non-negative integer seed, a positive integer ``chunk_frames`` (for a
    simulator) and known, well-typed parameters in range. Returns every parameter's value
    (missing ones at their defaults); ScenarioError naming ``source:scenario`` otherwise."""
    where = f"{source.name}:{scenario}"
    definitions = source.scenarios(options)
    if scenario not in definitions:
        raise ScenarioError(
            f"unknown scenario {where}; valid names: {', '.join(sorted(definitions))}"
        )
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ScenarioError(f"{where}: seed must be a non-negative integer, got {seed!r}")
    if source.simulated and (
        isinstance(chunk_frames, bool) or not isinstance(chunk_frames, int) or chunk_frames < 1
    ):
        raise ScenarioError(
            f"{where}: chunk_frames must be a positive integer, got {chunk_frames!r}"
        )
    return checked_params(definitions[scenario], params, where)


class Run(Protocol):
    """What ``Source.open`` returns: an iterator of Tracks with ``faults``, the simulator
    restarts it survived so far (0 for recordings), ``last_fault``, the cause of the latest
    (None before the first), and ``close()``, which releases the simulator or the files (call it
    once done, also after an error)."""

    faults: int
    last_fault: str | None

    def __iter__(self) -> Iterator[Tracks]: ...

    def __next__(self) -> Tracks: ...

    def close(self) -> None: ...


class RecordingRun:
    """The Run of a recorded source: its recordings one by one, never a fault."""

    faults = 0
    last_fault = None

    def __init__(self, recordings: Generator[Tracks, None, None]) -> None:
        self._recordings = recordings

    def __iter__(self) -> RecordingRun:
        return self

    def __next__(self) -> Tracks:
        return next(self._recordings)

    def close(self) -> None:
        self._recordings.close()


class Source(Protocol):
    """What every data source module provides (see scenarios/highway.py for an example).

    ``open`` yields Tracks: for a simulator an endless iterator of consecutive chunks of one
    continuous run (``chunk_frames`` frames each, track ids stable and never reused, frames
    counting on across episodes); for a recorded data set one Tracks per recording, then stops.
    Either is a ``Run`` (``faults`` and ``close()``). A recorded source may also offer
    ``fingerprint(scenario, options) -> str`` (its files' sizes and times), which
    the cache key includes so edited data is re-read.
    """

    name: str
    simulated: bool

    def scenarios(self, options: Mapping[str, str]) -> dict[str, ScenarioDef]: ...

    def open(
        self,
        scenario: str,
        params: Mapping[str, Value],
        seed: int,
        options: Mapping[str, str],
        chunk_frames: int,
    ) -> Run: ...


SOURCES: dict[str, str] = {
    "highway": "scenarios.highway",
    "sumo": "scenarios.sumo",
    "interaction": "scenarios.interaction",
}
"""Registry: source name -> module that holds its ``SOURCE`` object."""


def register_source(name: str, module: str) -> None:
    """Make the ``SOURCE`` object of ``module`` (a module name, e.g. ``"mypackage.ring"`` or, in
    a script, ``__name__``) available as source ``name`` in specs (``name:scenario``)."""
    if not name.isidentifier():
        raise ScenarioError(f"source name {quoted(name)}: want letters, digits and _")
    if name in SOURCES and SOURCES[name] != module:
        raise ScenarioError(f"source {quoted(name)} is already {SOURCES[name]}")
    if not hasattr(importlib.import_module(module), "SOURCE"):
        raise ScenarioError(f"source module {quoted(module)} has no SOURCE object")
    SOURCES[name] = module


def get_source(name: str) -> Source:
    """The source registered as ``name``; ScenarioError listing valid sources otherwise."""
    if name not in SOURCES:
        raise ScenarioError(f"unknown source {quoted(name)}; valid sources: {', '.join(SOURCES)}")
    return importlib.import_module(SOURCES[name]).SOURCE


@dataclass(frozen=True)
class Spec:
    """One scenario of a stream: ``source:name`` with the parameters the user set."""

    source: str
    name: str
    given: tuple[tuple[str, Value], ...] = field(default_factory=tuple)

    def __str__(self) -> str:
        query = "&".join(f"{k}={v}" for k, v in self.given)
        return f"{self.source}:{self.name}" + (f"?{query}" if query else "")

    @property
    def task(self) -> str:
        """This scenario's name for the learner and the metrics (``task_of``)."""
        return task_of(str(self))

    def mirrored(self) -> Spec:
        """This spec with ``mirror`` toggled: the same traffic on the other side of the road."""
        given = dict(self.given)
        given[MIRROR.name] = 1 - int(given.get(MIRROR.name, MIRROR.default))
        return Spec(self.source, self.name, tuple(given.items()))

    def resolve(self, seed: int, options: Mapping[str, str] | None = None) -> dict[str, Value]:
        """The source's parameter values of this spec's variant for ``seed``: given ones,
        others drawn (what ``Source.open`` takes; the stream's own are ``stream_params``)."""
        definition = scenario_def(self.source, self.name, options or {})
        given = dict(self.given)
        rng = seeds.rng(seed, seeds.VARIATION)
        return {
            p.name: given[p.name] if p.name in given else p.draw(rng)
            for p in definition.params
            if p.name not in STREAM_NAMES
        }

    def stream_params(self) -> dict[str, Value]:
        """The ``STREAM_PARAMS`` of this spec: given ones, others at their defaults (none of
        them varies by seed, so ``str(spec)``, in every cache key, tells them apart)."""
        given = dict(self.given)
        return {p.name: given.get(p.name, p.default) for p in STREAM_PARAMS}


MIRROR = Param(
    "mirror",
    0,
    "1: the scenario reflected across its x axis, traffic on the other side of the road "
    "(right-hand becomes left-hand: roundabouts turn clockwise, ramps join from the left)",
    low=0,
    high=1,
)
STREAM_PARAMS = (MIRROR,)
"""Parameters that every scenario of every source takes: the stream applies them to what the
source gives (``open_spec``), so a source never sees them."""
STREAM_NAMES = frozenset(param.name for param in STREAM_PARAMS)


MIRRORED_SUFFIX = "-mirrored"


def task_of(spec: str) -> str:
    """The scenario a spec's text names, for the learner and the metrics: ``source:name``, with
    ``MIRRORED_SUFFIX`` when mirrored (traffic on the other side of the road is another
    scenario); the source's own parameters make variants of one scenario, not new ones."""
    head, _, query = spec.strip().partition("?")
    given = dict(parse_qsl(query, keep_blank_values=True))
    mirrored = MIRROR.parse(given[MIRROR.name], spec) if MIRROR.name in given else MIRROR.default
    return head + (MIRRORED_SUFFIX if mirrored else "")


def scenario_defs(source: str, options: Mapping[str, str]) -> dict[str, ScenarioDef]:
    """Every scenario of ``source`` with its parameters, ``STREAM_PARAMS`` included."""
    return {
        name: ScenarioDef(definition.name, definition.help, (*definition.params, *STREAM_PARAMS))
        for name, definition in get_source(source).scenarios(options).items()
    }


def open_spec(
    spec: Spec,
    params: Mapping[str, Value],
    seed: int,
    options: Mapping[str, str],
    chunk_frames: int,
) -> Run:
    """The source's Run of ``spec`` with ``params`` (``spec.resolve(seed)`` or a variant of
    them), the spec's ``stream_params`` applied to every Tracks it yields."""
    run = get_source(spec.source).open(spec.name, params, seed, options, chunk_frames)
    return MirroredRun(run) if spec.stream_params()[MIRROR.name] else run


class MirroredRun:
    """A Run whose every Tracks is ``Tracks.mirrored``; faults and ``close`` are the run's."""

    def __init__(self, run: Run) -> None:
        self._run = run

    @property
    def faults(self) -> int:
        return self._run.faults

    @property
    def last_fault(self) -> str | None:
        return self._run.last_fault

    def __iter__(self) -> MirroredRun:
        return self

    def __next__(self) -> Tracks:
        return next(self._run).mirrored()

    def close(self) -> None:
        self._run.close()


def scenario_def(source: str, name: str, options: Mapping[str, str]) -> ScenarioDef:
    """The definition of ``source:name``; ScenarioError listing valid names otherwise."""
    defs = scenario_defs(source, options)
    if name not in defs:
        raise ScenarioError(
            f"unknown scenario {source}:{name}; valid names: {', '.join(sorted(defs)) or '(none)'}"
        )
    return defs[name]


def parse_spec(text: str, options: Mapping[str, str] | None = None) -> Spec:
    """Parse ``source:name[?key=value&...]``, checking source, name and every parameter."""
    where = f"spec '{shown(text)}'"
    head, _, query = text.strip().partition("?")
    source, sep, name = head.partition(":")
    if not sep or not source or not name:
        raise ScenarioError(f"{where}: expected source:name[?key=value&...]")
    definition = scenario_def(source, name, options or {})
    given: list[tuple[str, Value]] = []
    for key, raw in parse_qsl(query, keep_blank_values=True, strict_parsing=False):
        param = definition.param(key)
        if param is None:
            valid = ", ".join(p.name for p in definition.params) or "(none)"
            raise ScenarioError(
                f"{where}: unknown parameter {quoted(key)}; valid parameters: {valid}"
            )
        if any(key == seen for seen, _ in given):
            raise ScenarioError(f"{where}: parameter {quoted(key)} given twice")
        given.append((key, param.parse(raw, where)))
    if query and not given:
        raise ScenarioError(f"{where}: malformed parameters {quoted(query)}")
    return Spec(source, name, tuple(given))
