"""Specs, streams, endless variants and the cache."""

import numpy as np
import pytest

from scenarios import spec as spec_module
from scenarios import stream as stream_module
from scenarios.errors import ScenarioError
from scenarios.spec import parse_spec
from scenarios.stream import cached_samples, endless_variants, parse_stream
from scenarios.windows import WindowConfig
from tests.scenarios import fake_source as fake_module

CFG = WindowConfig(samples_per_scenario=200)


def test_spec_parses_parameters(fake_source):
    spec = parse_spec("fake:lanes?rate=0.2&mode=b")
    assert dict(spec.given) == {"rate": 0.2, "mode": "b"}
    assert str(spec) == "fake:lanes?rate=0.2&mode=b"


@pytest.mark.parametrize(
    "text, message",
    [
        ("nosuch:lanes", "unknown source 'nosuch'; valid sources: highway, sumo, interaction"),
        ("fake:circle", "unknown scenario fake:circle; valid names: lanes, weave"),
        (
            "fake:lanes?speeed=3",
            "unknown parameter 'speeed'; valid parameters: rate, speed, mode, fail_after",
        ),
        ("fake:lanes?speed=99", "speed=99.0 out of range [1.0, 40.0]"),
        ("fake:lanes?speed=fast", "speed='fast' is not a number"),
        ("fake:lanes?mode=c", "mode='c' not one of a, b"),
        ("fake:lanes?speed=nan", "not finite"),
        ("lanes", "expected source:name"),
        (
            "fake:lanes?speed=5&speed=6",
            "spec 'fake:lanes?speed=5&speed=6': parameter 'speed' given",
        ),
        (
            "fake:lanes?mode=\x1b[2J",
            "spec 'fake:lanes?mode=\\x1b[2J': parameter mode='\\x1b[2J' not one",
        ),
    ],
)
def test_bad_specs_name_what_is_wrong(fake_source, text, message):
    with pytest.raises(ScenarioError) as info:
        parse_spec(text)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_a_huge_spec_is_echoed_shortened(fake_source):
    text = "fake:lanes?rate=0.2&" + "x" * 100_000 + "=1"
    with pytest.raises(ScenarioError) as info:
        parse_spec(text)
    message = str(info.value)
    assert message.startswith(f"spec '{text[:38]}...{text[-38:]}': unknown parameter")
    assert len(message) < 1000


def test_unset_parameters_vary_by_seed_and_set_ones_hold(fake_source):
    spec = parse_spec("fake:lanes")
    assert spec.resolve(1) == spec.resolve(1)
    assert spec.resolve(1)["rate"] != spec.resolve(2)["rate"]
    assert 0.05 <= spec.resolve(3)["rate"] <= 0.1
    assert spec.resolve(1)["speed"] == 10.0
    assert parse_spec("fake:lanes?rate=0.3").resolve(7)["rate"] == 0.3


def test_stream_from_list_and_toml(fake_source, tmp_path):
    stream = parse_stream("fake:lanes, fake:lanes?speed=5")
    assert [str(i.spec) for i in stream.items] == ["fake:lanes", "fake:lanes?speed=5.0"]
    seeds = stream.seeds(0)
    assert seeds[0] != seeds[1] and seeds == stream.seeds(0)
    toml = tmp_path / "s.toml"
    toml.write_text(
        'endless = "cycle"\n[[scenario]]\nspec = "fake:lanes"\nseed = 4\n'
        '[[scenario]]\nspec = "fake:lanes?speed=3"\n'
    )
    parsed = parse_stream(str(toml))
    assert parsed.endless == "cycle" and parsed.items[0].seed == 4
    assert parsed.seeds(9)[0] == 4


def test_toml_errors_name_file_and_entry(fake_source, tmp_path):
    toml = tmp_path / "bad.toml"
    toml.write_text('[[scenario]]\nspec = "fake:lanes?speed=100"\n')
    with pytest.raises(ScenarioError, match=r"bad.toml: scenario 1: .*out of range"):
        parse_stream(str(toml))
    toml.write_text('[[scenario]]\nspecs = "fake:lanes"\n')
    with pytest.raises(ScenarioError, match="scenario 1: needs a spec"):
        parse_stream(str(toml))
    with pytest.raises(ScenarioError, match="stream file not found"):
        parse_stream(str(tmp_path / "none.toml"))


def test_endless_cycle_and_random_give_fresh_seeds(fake_source):
    stream = parse_stream("fake:lanes,fake:lanes?speed=20")
    cycle = endless_variants(stream, "cycle", 0)
    first = [next(cycle) for _ in range(6)]
    assert [str(s) for s, _ in first] == ["fake:lanes", "fake:lanes?speed=20.0"] * 3
    assert len({seed for _, seed in first}) == 6
    rand = [str(s) for s, _ in (next(endless_variants(stream, "random", k)) for k in range(20))]
    assert set(rand) == {"fake:lanes", "fake:lanes?speed=20.0"}


def test_drift_interpolates_between_two_variants(fake_source):
    stream = parse_stream("fake:lanes?speed=5&rate=0.1,fake:lanes?speed=25&rate=0.1")
    drift = endless_variants(stream, "drift", 0, drift_steps=4)
    speeds = [dict(next(drift)[0].given)["speed"] for _ in range(9)]
    assert speeds == [5.0, 10.0, 15.0, 20.0, 25.0, 20.0, 15.0, 10.0, 5.0]
    with pytest.raises(ScenarioError, match="drift needs a stream of two variants"):
        next(endless_variants(parse_stream("fake:lanes"), "drift", 0))


def test_cache_hit_rebuild_and_corruption(fake_source, tmp_path):
    spec = parse_spec("fake:lanes")
    first, origin = cached_samples(spec, 3, CFG)
    assert origin == "built" and len(first) == 200
    again, origin = cached_samples(spec, 3, CFG)
    assert origin == "cache" and again.to_bytes() == first.to_bytes()
    entry = next((tmp_path / "cache" / "samples").glob("*.npz"))
    entry.write_bytes(entry.read_bytes()[:1000])
    rebuilt, origin = cached_samples(spec, 3, CFG)
    assert origin == "rebuilt" and rebuilt.to_bytes() == first.to_bytes()
    _, origin = cached_samples(spec, 3, CFG, rebuild=True)
    assert origin == "built"
    other, _ = cached_samples(spec, 4, CFG)
    assert not np.array_equal(other.dense().positions, first.dense().positions)


def test_simulated_run_is_closed_after_building(fake_source, monkeypatch):
    from tests.scenarios import fake_source as module

    runs = []
    original = module.FakeSource.open
    monkeypatch.setattr(
        module.FakeSource, "open", lambda self, *a: runs.append(original(self, *a)) or runs[-1]
    )
    cached_samples(parse_spec("fake:lanes"), 0, CFG, use_cache=False)
    assert runs and runs[0].closed


def test_the_stream_file_example_in_the_docs_parses(tmp_path):
    """The TOML example of ``scenarios.stream``'s docstring is a valid stream file."""
    text = stream_module.__doc__.split("TOML file::", 1)[1].split("\n\n")[1]
    example = tmp_path / "stream.toml"
    example.write_text("\n".join(line.strip() for line in text.splitlines()))
    stream = parse_stream(str(example))
    assert [str(item.spec) for item in stream.items] == [
        "highway:merge?vehicles_count=20",
        "sumo:roundabout",
    ]
    assert stream.endless == "cycle" and stream.items[0].seed == 3


def test_a_registered_source_is_usable_in_specs_and_bad_registrations_are_refused(monkeypatch):
    monkeypatch.setattr(spec_module, "SOURCES", dict(spec_module.SOURCES))
    spec_module.register_source("mine", "tests.scenarios.fake_source")
    assert str(parse_spec("mine:lanes?speed=5")) == "mine:lanes?speed=5.0"
    for name, module, message in [
        ("my source", "tests.scenarios.fake_source", "want letters, digits and _"),
        ("sumo", "tests.scenarios.fake_source", "source 'sumo' is already scenarios.sumo"),
        ("other", "tests.scenarios.synthetic", "has no SOURCE object"),
    ]:
        with pytest.raises(ScenarioError, match=message):
            spec_module.register_source(name, module)


def test_mirror_reflects_what_the_source_gives_for_every_scenario(fake_source, monkeypatch):
    spec, twin = parse_spec("fake:weave?rate=0.3"), parse_spec("fake:weave?rate=0.3&mirror=1")
    assert spec.mirrored() == twin and twin.mirrored() == parse_spec("fake:weave?rate=0.3&mirror=0")
    # another scenario for the learner and the metrics, not a variant of the first
    assert (spec.task, twin.task, twin.mirrored().task) == (
        "fake:weave",
        "fake:weave-mirrored",
        "fake:weave",
    )
    opened, source_open = [], fake_module.FakeSource.open  # (parameters given, run) per open

    def open_run(self, scenario, params, *rest):
        opened.append((sorted(params), source_open(self, scenario, params, *rest)))
        return opened[-1][1]

    monkeypatch.setattr(fake_module.FakeSource, "open", open_run)
    runs = [spec_module.open_spec(s, s.resolve(4), 4, {}, 50) for s in (spec, twin)]
    plain, mirrored = (next(run) for run in runs)
    assert [names for names, _ in opened] == [["fail_after", "mode", "rate", "speed"]] * 2
    assert len(plain) > 50 and (plain.y > 0).any()
    np.testing.assert_array_equal(mirrored.x, plain.x)
    np.testing.assert_array_equal(mirrored.y, -plain.y)  # the same seed, the same traffic
    np.testing.assert_array_equal(mirrored.map_lines[1][:, 1], -plain.map_lines[1][:, 1])
    runs[1].close()
    assert opened[1][1].closed and not opened[0][1].closed  # the mirror closes its source's run
    with pytest.raises(ScenarioError, match=r"^spec 'fake:lanes\?mirror=2': parameter mirror=2"):
        parse_spec("fake:lanes?mirror=2")
