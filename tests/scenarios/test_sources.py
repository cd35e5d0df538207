"""Every source checks an ``open`` request by the same rules, before it starts anything."""

from __future__ import annotations

import pytest

from scenarios import highway, interaction, sumo
from scenarios.errors import ScenarioError
from tests.scenarios.interaction_fixtures import write_v10

MA = "DR_USA_Intersection_MA"


@pytest.fixture(params=["highway", "sumo", "interaction"])
def request_of(request, tmp_path):
    """(source, scenario, options, one of its parameters) of each source."""
    if request.param == "interaction":
        write_v10(tmp_path, MA, n_recordings=1)
        return interaction.SOURCE, MA, {"interaction_root": str(tmp_path)}, "agents"
    if request.param == "sumo":
        return sumo.SOURCE, "roundabout", {}, "radius"
    return highway.SOURCE, "merge", {}, "lanes_count"


def _message(source, scenario, options, params, seed=0, chunk_frames=10) -> str:
    with pytest.raises(ScenarioError) as caught:
        source.open(scenario, params, seed, options, chunk_frames)
    return str(caught.value)


def test_an_unknown_scenario_lists_the_valid_names(request_of):
    source, _, options, _ = request_of
    names = ", ".join(sorted(source.scenarios(options)))
    assert _message(source, "nosuch", options, {}) == (
        f"unknown scenario {source.name}:nosuch; valid names: {names}"
    )


@pytest.mark.parametrize("seed", [-1, 1.5, True])
def test_a_bad_seed_is_refused(request_of, seed):
    source, scenario, options, _ = request_of
    assert _message(source, scenario, options, {}, seed=seed) == (
        f"{source.name}:{scenario}: seed must be a non-negative integer, got {seed!r}"
    )


def test_an_unknown_parameter_lists_the_valid_ones(request_of):
    source, scenario, options, _ = request_of
    valid = ", ".join(p.name for p in source.scenarios(options)[scenario].params)
    assert _message(source, scenario, options, {"wings": 2}) == (
        f"{source.name}:{scenario}: unknown parameter 'wings'; valid parameters: {valid}"
    )


def test_a_parameter_of_the_wrong_type_is_refused(request_of):
    source, scenario, options, name = request_of
    param = source.scenarios(options)[scenario].param(name)
    wrong = 3 if param.kind is str else "three"
    message = _message(source, scenario, options, {name: wrong})
    assert message.startswith(f"{source.name}:{scenario}: ")
    assert name in message
