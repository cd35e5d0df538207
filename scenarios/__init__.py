"""scenarios: endless streams of divergent traffic scenarios in one trajectory format.

Its public names load on first use (``scenarios.NAME``), so importing one submodule stays light.
"""

import importlib

__all__ = [
    "Run",
    "SOURCES",
    "SampleSet",
    "ScenarioError",
    "SimulatorError",
    "Source",
    "Spec",
    "Stream",
    "Tracks",
    "WindowConfig",
    "build_samples",
    "endless_variants",
    "get_source",
    "make_samples",
    "parse_spec",
    "parse_stream",
    "register_source",
    "stream_sample_set",
    "stream_samples",
]
_HOMES = {
    "ScenarioError": "scenarios.errors",
    "SimulatorError": "scenarios.errors",
    "Spec": "scenarios.spec",
    "parse_spec": "scenarios.spec",
    "register_source": "scenarios.spec",
    "Source": "scenarios.spec",
    "Run": "scenarios.spec",
    "SOURCES": "scenarios.spec",
    "get_source": "scenarios.spec",
    "Stream": "scenarios.stream",
    "parse_stream": "scenarios.stream",
    "stream_samples": "scenarios.stream",
    "stream_sample_set": "scenarios.stream",
    "build_samples": "scenarios.stream",
    "endless_variants": "scenarios.stream",
    "SampleSet": "scenarios.samples",
    "WindowConfig": "scenarios.windows",
    "make_samples": "scenarios.windows",
    "Tracks": "scenarios.tracks",
}
"""Each public name and the module that defines it."""


def __getattr__(name: str):
    if name in _HOMES:
        return getattr(importlib.import_module(_HOMES[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
