"""Scenario specs (``source:name?key=value&...``), parameter definitions and the source registry."""

from __future__ import annotations

import importlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Protocol
from urllib.parse import parse_qsl

import numpy as np

from scenarios.errors import ScenarioError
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
                    f"{where}: parameter {self.name}={text!r} is not a number"
                ) from None
            if self.kind is int and float(text) != int(float(text)):
                raise ScenarioError(f"{where}: parameter {self.name}={text!r} must be an integer")
        self.check(value, where)
        return value

    def check(self, value: Value, where: str) -> None:
        """Raise ScenarioError if ``value`` is outside the allowed range or choices."""
        if self.choices and value not in self.choices:
            raise ScenarioError(
                f"{where}: parameter {self.name}={value!r} not one of {', '.join(self.choices)}"
            )
        if self.kind is not str:
            if not np.isfinite(value):
                raise ScenarioError(f"{where}: parameter {self.name}={value!r} is not finite")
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


class Source(Protocol):
    """What every data source module provides (see scenarios/highway.py for an example).

    ``open`` yields Tracks: for a simulator an endless iterator of consecutive chunks of one
    continuous run (``chunk_frames`` frames each, track ids stable and never reused, frames
    counting on across episodes); for a recorded data set one Tracks per recording, then stops.
    A simulator's iterator has ``faults`` (restarts so far) and ``close()``. A recorded source
    may also offer ``fingerprint(scenario, options) -> str`` (its files' sizes and times), which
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
    ) -> Iterator[Tracks]: ...


SOURCES: dict[str, str] = {
    "highway": "scenarios.highway",
    "sumo": "scenarios.sumo",
    "interaction": "scenarios.interaction",
}
"""Registry: source name -> module that holds its ``SOURCE`` object."""


def get_source(name: str) -> Source:
    """The source registered as ``name``; ScenarioError listing valid sources otherwise."""
    if name not in SOURCES:
        raise ScenarioError(f"unknown source {name!r}; valid sources: {', '.join(SOURCES)}")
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

    def resolve(self, seed: int, options: Mapping[str, str] | None = None) -> dict[str, Value]:
        """All parameter values of this spec's variant for ``seed``: given ones, others drawn."""
        definition = scenario_def(self.source, self.name, options or {})
        given = dict(self.given)
        rng = np.random.default_rng([seed, 0x5CE7])
        return {
            p.name: given[p.name] if p.name in given else p.draw(rng) for p in definition.params
        }


def scenario_def(source: str, name: str, options: Mapping[str, str]) -> ScenarioDef:
    """The definition of ``source:name``; ScenarioError listing valid names otherwise."""
    defs = get_source(source).scenarios(options)
    if name not in defs:
        raise ScenarioError(
            f"unknown scenario {source}:{name}; valid names: {', '.join(sorted(defs)) or '(none)'}"
        )
    return defs[name]


def parse_spec(text: str, options: Mapping[str, str] | None = None) -> Spec:
    """Parse ``source:name[?key=value&...]``, checking source, name and every parameter."""
    where = f"spec {text!r}"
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
            raise ScenarioError(f"{where}: unknown parameter {key!r}; valid parameters: {valid}")
        given.append((key, param.parse(raw, where)))
    if query and not given:
        raise ScenarioError(f"{where}: malformed parameters {query!r}")
    return Spec(source, name, tuple(given))
