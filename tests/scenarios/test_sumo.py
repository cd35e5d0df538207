"""The sumo source: geometry of the rows, determinism, caching, faults and parallel streams."""

from __future__ import annotations

import dataclasses
import gc
import importlib.util
import os
import signal
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import psutil
import pytest

from scenarios.errors import ScenarioError
from scenarios.spec import ScenarioDef, Spec
from scenarios.sumo import SOURCE, SumoSource, SumoStream, networks
from scenarios.sumo.networks import Edge, Flow, Layout, Node, PlainNetwork
from scenarios.sumo.source import DRIVER_PARAMS, Recipe
from scenarios.sumo.worker import import_libsumo, sumo_command
from scenarios.tracks import COLUMNS, Tracks
from tests.command import run_script

CHUNK = 40


@pytest.fixture(scope="module", autouse=True)
def shared_cache(tmp_path_factory: pytest.TempPathFactory):
    """One cache folder for the module, so each network is built once."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("SIMLOOP_CACHE", str(tmp_path_factory.mktemp("simloop-cache")))
        yield


def _straight_road(values, config) -> Layout:
    road = PlainNetwork(
        nodes=(Node("west", 0.0, 0.0), Node("east", 1500.0, 0.0)),
        edges=(Edge("road", "west", "east", lanes=1, speed=20.0),),
    )
    return Layout(road, flows=(Flow("eastbound", "road", "road", 900.0),))


STRAIGHT = SumoSource(
    recipes={
        "straight": Recipe(ScenarioDef("straight", "eastbound road", DRIVER_PARAMS), _straight_road)
    }
)


def _take(stream, n: int) -> list[Tracks]:
    return [next(stream) for _ in range(n)]


def _bytes(chunks: list[Tracks]) -> bytes:
    return b"".join(getattr(c, name).tobytes() for c in chunks for name in COLUMNS)


def test_straight_road_gives_heading_zero_and_centres_behind_the_front_bumper():
    params = {"truck_share": 0.5}
    plan = STRAIGHT.plan("straight", params, 5, {}, CHUNK)
    with STRAIGHT.open("straight", params, 5, {}, CHUNK) as stream:
        chunk = next(stream)
    assert len(chunk) > 0
    np.testing.assert_allclose(chunk.heading, 0.0, atol=1e-9)
    np.testing.assert_allclose(chunk.vy, 0.0, atol=1e-9)
    assert (chunk.vx >= 0).all() and (chunk.vx > 1).any()
    assert set(np.unique(chunk.length)) == {4.5, 12.0}

    libsumo = import_libsumo()
    request = plan.request(0, 0, 0)
    libsumo.start(sumo_command(request))
    try:
        for _ in range(request.warmup_steps):
            libsumo.simulationStep()
        for frame in range(CHUNK):
            libsumo.simulationStep()
            ids = libsumo.vehicle.getIDList()
            front = np.array([libsumo.vehicle.getPosition(v) for v in ids]).reshape(-1, 2)
            length = np.array([libsumo.vehicle.getLength(v) for v in ids])
            expected = np.stack([front[:, 0] - length / 2, front[:, 1], length], axis=1)
            rows = chunk.frame == frame
            got = np.stack([chunk.x[rows], chunk.y[rows], chunk.length[rows]], axis=1)
            np.testing.assert_allclose(
                got[np.argsort(got[:, 0])], expected[np.argsort(expected[:, 0])], atol=1e-9
            )
    finally:
        libsumo.close()


@pytest.mark.parametrize(
    ("scenario", "given"),
    [
        ("roundabout", ()),
        ("merge", (("flow", 1200.0),)),
        ("intersection", (("control", "priority"),)),
        ("intersection", (("control", "allway_stop"),)),
        ("intersection", (("control", "traffic_light"),)),
        ("grid", ()),
    ],
)
def test_each_scenario_yields_moving_vehicles_with_one_ego(scenario, given):
    params = Spec("sumo", scenario, given).resolve(11)
    with SOURCE.open(scenario, params, 11, {}, CHUNK) as stream:
        first, second = _take(stream, 2)
    for chunk in (first, second):
        assert chunk.source == "sumo" and chunk.scenario == scenario and chunk.dt == 0.1
        assert len(chunk) > 0 and chunk.n_tracks > 1
        assert np.hypot(chunk.vx, chunk.vy).max() > 1.0
        assert (np.bincount(chunk.frame[chunk.ego] - chunk.frame.min()) == 1).all()
        assert set(chunk.agent_type) <= {0, 3}
    assert np.array_equal(np.unique(first.frame), np.arange(CHUNK))
    assert np.array_equal(np.unique(second.frame), np.arange(CHUNK, 2 * CHUNK))
    assert len(first.map_lines) > 0 and second.map_lines == ()
    assert all(line.ndim == 2 and line.shape[1] == 2 for line in first.map_lines)
    _assert_headings_follow_the_motion(Tracks.concat([first, second]))


def _assert_headings_follow_the_motion(tracks: Tracks) -> None:
    """Where a vehicle moves, its next-frame displacement points along its heading."""
    same = (np.diff(tracks.track_id) == 0) & (np.diff(tracks.frame) == 1)
    dx, dy = np.diff(tracks.x)[same], np.diff(tracks.y)[same]
    heading = tracks.heading[:-1][same]
    distance = np.hypot(dx, dy)
    moving = distance > 0.3
    cosine = (dx * np.cos(heading) + dy * np.sin(heading))[moving] / distance[moving]
    assert moving.sum() > 20
    assert np.median(cosine) > 0.99 and np.quantile(cosine, 0.02) > 0.9


def test_demand_never_runs_out():
    params = Spec("sumo", "grid").resolve(2)
    plan = SOURCE.plan("grid", params, 2, {}, CHUNK)
    flows = ET.parse(plan.routes_file).getroot().findall("flow")
    assert flows and all(float(f.get("end")) >= plan.config.demand_end_s for f in flows)


def test_same_seed_same_bytes_other_seed_differs():
    params = Spec("sumo", "roundabout").resolve(3)
    runs = []
    for seed, start_method in ((3, "forkserver"), (3, "spawn"), (4, "forkserver")):
        options = {"sumo.start_method": start_method}
        with SOURCE.open("roundabout", params, seed, options, CHUNK) as stream:
            runs.append(_bytes(_take(stream, 3)))
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


def counted_tools(monkeypatch) -> list[str]:
    """The names of the SUMO programs networks.py runs from now on, in order."""
    calls = []
    real_run = networks.subprocess.run

    def counting_run(command, *args, **kwargs):
        calls.append(os.path.basename(command[0]))
        return real_run(command, *args, **kwargs)

    monkeypatch.setattr(networks.subprocess, "run", counting_run)
    return calls


def test_network_cache_is_reused(tmp_path, monkeypatch):
    monkeypatch.setenv("SIMLOOP_CACHE", str(tmp_path))
    calls = counted_tools(monkeypatch)
    layout = networks.roundabout(20.0, 4, 1, 1, 100.0, 8.0, 13.9, 400.0, arc_points=8)
    first = networks.build_network(layout.network)
    second = networks.build_network(layout.network)
    assert calls == ["netconvert"]
    assert first == second and first.is_file()
    assert first.parent.parent == tmp_path / "sumo-nets"
    assert [p.name for p in first.parent.parent.iterdir()] == [first.parent.name]


def unstamped(net: Path) -> str:
    """A netconvert output without its header comment (a time stamp and the build folder)."""
    return net.read_text().split("-->", 1)[1]


@pytest.mark.parametrize(
    "damage",
    [
        lambda net: net.write_bytes(net.read_bytes()[: len(net.read_bytes()) // 2]),
        lambda net: net.unlink(),
        lambda net: (net.parent / networks.MANIFEST).unlink(),
        lambda net: (net.parent / networks.MANIFEST).write_text("{not json"),
    ],
    ids=["truncated", "missing", "no-manifest", "bad-manifest"],
)
def test_a_damaged_network_in_the_cache_is_built_again(tmp_path, monkeypatch, damage):
    monkeypatch.setenv("SIMLOOP_CACHE", str(tmp_path))
    layout = networks.roundabout(20.0, 4, 1, 1, 100.0, 8.0, 13.9, 400.0, arc_points=8)
    net = networks.build_network(layout.network)
    built = unstamped(net)
    damage(net)
    calls = counted_tools(monkeypatch)
    assert networks.build_network(layout.network) == net
    assert calls == ["netconvert"] and unstamped(net) == built
    assert networks.build_network(layout.network) == net and calls == ["netconvert"]
    assert [p.name for p in net.parent.parent.iterdir()] == [net.parent.name]


def test_killed_worker_is_restarted_and_the_stream_goes_on():
    params = Spec("sumo", "roundabout").resolve(8)
    with SOURCE.open("roundabout", params, 8, {}, CHUNK) as stream:
        before = _take(stream, 2)
        dead_pid = stream.worker_pid
        os.kill(dead_pid, signal.SIGKILL)
        after = _take(stream, 4)
        assert stream.faults == 1
        assert stream.worker_pid != dead_pid
    frames = np.concatenate([np.unique(c.frame) for c in before + after])
    assert np.array_equal(frames, np.arange(6 * CHUNK))
    old_ids = np.concatenate([c.track_id for c in before])
    new_ids = np.concatenate([c.track_id for c in after[-2:]])
    assert new_ids.min() > old_ids.max()
    assert len(after[-1]) > 0


def test_a_run_that_keeps_failing_raises_with_its_reason(tmp_path):
    plan = SOURCE.plan("merge", {}, 1, {}, CHUNK)
    broken = dataclasses.replace(plan, routes_file=tmp_path / "missing.rou.xml")
    meta = {"scenario": "merge", "source": "sumo", "recording": "broken", "dt": 0.1}
    stream = SumoStream(broken.request, CHUNK, "forkserver", 60.0, 3, meta)
    with pytest.raises(ScenarioError, match="3 SUMO runs in a row failed.*missing.rou.xml"):
        next(stream)
    assert stream.faults == 3


def test_two_streams_side_by_side_match_each_alone():
    params = Spec("sumo", "merge").resolve(1)
    alone = []
    for seed in (1, 2):
        with SOURCE.open("merge", params, seed, {}, CHUNK) as stream:
            alone.append(_bytes(_take(stream, 3)))
    with (
        SOURCE.open("merge", params, 1, {}, CHUNK) as a,
        SOURCE.open("merge", params, 2, {}, CHUNK) as b,
    ):
        interleaved = [[], []]
        for _ in range(3):
            interleaved[0].append(next(a))
            interleaved[1].append(next(b))
    assert [_bytes(chunks) for chunks in interleaved] == alone


def test_closed_or_dropped_stream_ends_its_worker():
    params = Spec("sumo", "merge").resolve(1)
    stream = SOURCE.open("merge", params, 1, {}, CHUNK)
    next(stream)
    closed_pid = stream.worker_pid
    stream.close()
    with pytest.raises(StopIteration):
        next(stream)
    dropped = SOURCE.open("merge", params, 1, {}, CHUNK)
    next(dropped)
    dropped_pid = dropped.worker_pid
    del dropped
    gc.collect()
    for pid in (closed_pid, dropped_pid):
        assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE


def test_missing_netconvert_names_the_package(tmp_path, monkeypatch):
    monkeypatch.setattr(networks, "sumo_home", lambda: tmp_path)
    params = Spec("sumo", "merge").resolve(1)
    with pytest.raises(ScenarioError, match="netconvert.*install eclipse-sumo"):
        SOURCE.open("merge", params, 1, {}, CHUNK)


def test_missing_libsumo_names_the_package(monkeypatch):
    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *args: None if name == "libsumo" else real_find_spec(name, *args),
    )
    with pytest.raises(ScenarioError, match="install libsumo"):
        SOURCE.open("merge", {}, 1, {}, CHUNK)


@pytest.mark.parametrize(
    ("scenario", "params", "options", "message"),
    [
        ("ring", {}, {}, "unknown scenario sumo:ring"),
        ("merge", {"lanes": 9}, {}, "lanes=9 out of range"),
        ("merge", {"wings": 2}, {}, "unknown parameter 'wings'"),
        ("intersection", {"control": "yield"}, {}, "control='yield' not one of"),
        ("merge", {}, {"sumo.warmup": "1"}, "option sumo.warmup: unknown SUMO setting"),
        ("merge", {}, {"sumo.warmup_s": "soon"}, "option sumo.warmup_s='soon'"),
        ("merge", {}, {"sumo.start_method": "fork"}, "option sumo.start_method: use spawn"),
    ],
)
def test_bad_input_is_a_one_line_scenario_error(scenario, params, options, message):
    with pytest.raises(ScenarioError, match=message) as caught:
        SOURCE.open(scenario, params, 1, options, CHUNK)
    assert "\n" not in str(caught.value)


def test_building_grid_demand_writes_nothing_outside_the_cache(tmp_path, monkeypatch):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.setenv("SIMLOOP_CACHE", str(tmp_path / "cache"))
    SOURCE.plan("grid", Spec("sumo", "grid", (("size", 3),)).resolve(0), 0, {}, 10)
    assert list(work.iterdir()) == []


@pytest.mark.parametrize("start_method", ["forkserver", "spawn"])
def test_a_script_without_a_main_guard_runs_sumo(tmp_path, start_method):
    """The workers never re-import the caller's script: a notebook-style script works."""
    script = tmp_path / "unguarded.py"
    script.write_text(
        "from scenarios.spec import parse_spec\n"
        "from scenarios.stream import build_samples\n"
        "from scenarios.windows import WindowConfig\n"
        f"options = {{'sumo.start_method': {start_method!r}}}\n"
        "config = WindowConfig(samples_per_scenario=20)\n"
        "samples = build_samples(parse_spec('sumo:merge'), 1, config, options)\n"
        "print('samples', len(samples))\n"
    )
    done = run_script(script, tmp_path / "cache")
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.splitlines() == ["samples 20"]


def test_rebuild_builds_an_intact_network_again(tmp_path, monkeypatch):
    monkeypatch.setenv("SIMLOOP_CACHE", str(tmp_path))
    layout = networks.roundabout(20.0, 4, 1, 1, 100.0, 8.0, 13.9, 400.0, arc_points=8)
    net = networks.build_network(layout.network)
    calls = counted_tools(monkeypatch)
    assert networks.build_network(layout.network) == net and calls == []
    assert networks.build_network(layout.network, rebuild=True) == net
    assert calls == ["netconvert"] and [p.name for p in net.parent.parent.iterdir()] == [
        net.parent.name
    ]
    assert SOURCE.config.with_options({"sumo.rebuild": "1"}).rebuild
    assert not SOURCE.config.with_options({}).rebuild
