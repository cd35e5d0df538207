"""Streams of scenarios: parsing, endless variants, and SampleSets built through the cache.

A stream is a comma-separated list of specs (``highway:merge,sumo:roundabout?flow=900``) or a
TOML file::

    endless = "cycle"            # optional: cycle | random | drift
    [[scenario]]
    spec = "highway:merge?vehicles_count=20"
    seed = 3                     # optional: fixes this scenario's seed
    [[scenario]]
    spec = "sumo:roundabout"

Scenario i of a stream gets the seed derived from (stream seed, i) unless it sets its own, so a
scenario that recurs is a fresh variant of the same task.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import tomllib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scenarios import seeds
from scenarios.cache import cache_root, uncached
from scenarios.errors import ScenarioError
from scenarios.samples import FORMAT_VERSION, SampleSet
from scenarios.seeds import derive_seed
from scenarios.spec import (
    SOURCES,
    STREAM_NAMES,
    Spec,
    Value,
    get_source,
    open_spec,
    parse_spec,
    scenario_def,
)
from scenarios.tracks import Tracks
from scenarios.windows import WindowConfig, make_samples, split_counts

ENDLESS_MODES = ("cycle", "random", "drift")
MAX_ENDLESS_VARIANTS = 10_000
"""Most variants of an endless stream a command takes at once (``--scenarios``): each is a
whole scenario to simulate, minutes apiece."""
Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class StreamItem:
    """One scenario of a stream: its spec and, when the stream fixes it, its seed."""

    spec: Spec
    seed: int | None = None


@dataclass(frozen=True)
class Stream:
    """A parsed stream: its scenarios in order and the endless mode a TOML file may set."""

    items: tuple[StreamItem, ...]
    endless: str | None = None

    def seeds(self, seed: int) -> list[int]:
        """The seed of each item for stream seed ``seed``."""
        return [
            item.seed if item.seed is not None else derive_seed(seed, i)
            for i, item in enumerate(self.items)
        ]

    def variants(self, seed: int, endless: str | None = None) -> Iterator[tuple[Spec, int]]:
        """(spec, seed) of each scenario to drive: the items once, or forever in the endless
        mode given (else the file's own, ``self.endless``; see ``endless_variants``)."""
        mode = endless or self.endless
        if mode:
            return endless_variants(self, mode, seed)
        return iter(list(zip((i.spec for i in self.items), self.seeds(seed), strict=True)))


def parse_stream(text: str, options: Mapping[str, str] | None = None) -> Stream:
    """A Stream from a comma-separated spec list or a ``.toml`` file path."""
    options = options or {}
    if text.endswith(".toml"):
        return _parse_toml(Path(text), options)
    specs = [part for part in (p.strip() for p in text.split(",")) if part]
    if not specs:
        raise ScenarioError("stream is empty: give source:name specs separated by commas")
    return Stream(tuple(StreamItem(parse_spec(s, options)) for s in specs))


def _parse_toml(path: Path, options: Mapping[str, str]) -> Stream:
    """A Stream from a TOML file (schema in the module docstring)."""
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(f"{path}: stream file not found") from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: {exc}") from None
    unknown = sorted(set(doc) - {"endless", "scenario"})
    if unknown:
        raise ScenarioError(f"{path}: unknown keys {', '.join(unknown)}; valid: endless, scenario")
    endless = doc.get("endless")
    if endless is not None and endless not in ENDLESS_MODES:
        raise ScenarioError(f"{path}: endless = {endless!r} not one of {', '.join(ENDLESS_MODES)}")
    items = []
    for i, entry in enumerate(doc.get("scenario", [])):
        where = f"{path}: scenario {i + 1}"
        if not isinstance(entry, dict) or "spec" not in entry:
            raise ScenarioError(f'{where}: needs a spec = "source:name" key')
        extra = sorted(set(entry) - {"spec", "seed"})
        if extra:
            raise ScenarioError(f"{where}: unknown keys {', '.join(extra)}; valid: spec, seed")
        seed = entry.get("seed")
        if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool) or seed < 0):
            raise ScenarioError(f"{where}: seed must be an integer >= 0, got {seed!r}")
        try:
            spec = parse_spec(str(entry["spec"]), options)
        except ScenarioError as exc:
            raise ScenarioError(f"{where}: {exc}") from None
        items.append(StreamItem(spec, seed))
    if not items:
        raise ScenarioError(f"{path}: no [[scenario]] entries")
    return Stream(tuple(items), endless)


def endless_variants(
    stream: Stream, mode: str, seed: int, drift_steps: int = 10
) -> Iterator[tuple[Spec, int]]:
    """Yield (spec, seed) forever, in bounded memory.

    ``cycle`` repeats the stream with fresh seeds each pass; ``random`` picks a seeded random
    scenario each time; ``drift`` moves in ``drift_steps`` steps from the first scenario's
    variant to the second's (same source and name, numeric parameters interpolated), then back.
    """
    if mode not in ENDLESS_MODES:
        raise ScenarioError(f"endless mode {mode!r} not one of {', '.join(ENDLESS_MODES)}")
    rng = seeds.rng(seed, seeds.ENDLESS_CHOICE)
    items = stream.items
    if mode == "drift":
        yield from _drift(stream, seed, drift_steps)
        return
    count = 0
    while True:
        index = count % len(items) if mode == "cycle" else int(rng.integers(len(items)))
        yield items[index].spec, derive_seed(seed, count)
        count += 1


def _drift(stream: Stream, seed: int, steps: int) -> Iterator[tuple[Spec, int]]:
    """Gradual drift between the first two scenarios' variants, back and forth forever."""
    if len(stream.items) < 2:
        raise ScenarioError("drift needs a stream of two variants (e.g. two specs of one scenario)")
    (a, seed_a), (b, seed_b) = zip(
        [i.spec for i in stream.items[:2]], stream.seeds(seed)[:2], strict=False
    )
    if (a.source, a.name) != (b.source, b.name):
        raise ScenarioError(f"drift needs two variants of one scenario, got {a} and {b}")
    start, end = a.resolve(seed_a), b.resolve(seed_b)
    for name in {*dict(a.given), *dict(b.given)} & STREAM_NAMES:  # only where an end sets one
        start[name], end[name] = a.stream_params()[name], b.stream_params()[name]
    definition = scenario_def(a.source, a.name, {})
    count = 0
    while True:
        phase = count % (2 * steps)
        t = phase / steps if phase <= steps else 2 - phase / steps
        values: dict[str, Value] = {}
        for param in definition.params:
            if param.name not in start:
                continue
            lo, hi = start[param.name], end[param.name]
            if param.kind is str:
                values[param.name] = lo if t < 0.5 else hi
            else:
                mixed = lo + t * (hi - lo)
                values[param.name] = int(round(mixed)) if param.kind is int else round(mixed, 4)
        yield Spec(a.source, a.name, tuple(values.items())), derive_seed(seed, count)
        count += 1


def cache_key(
    spec: Spec,
    params: Mapping[str, Value],
    seed: int,
    cfg: WindowConfig,
    options: Mapping[str, str],
) -> str:
    """The cache key of a SampleSet: spec, resolved parameters, seed, windows, format, data."""
    source = get_source(spec.source)
    fingerprint = getattr(source, "fingerprint", None)
    payload = {
        "spec": str(spec),
        "params": dict(params),
        "seed": seed,
        "windows": cfg.as_dict(),
        "format": FORMAT_VERSION,
        "data": fingerprint(spec.name, options) if fingerprint else "",
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:32]


def build_samples(
    spec: Spec,
    seed: int,
    cfg: WindowConfig,
    options: Mapping[str, str] | None = None,
    progress: Progress | None = None,
    chunk_frames: int = 300,
) -> SampleSet:
    """The SampleSet of one scenario, simulated or parsed, without the cache."""
    options = options or {}
    source = get_source(spec.source)
    params = spec.resolve(seed, options)
    run = open_spec(spec, params, seed, options, chunk_frames)
    try:
        if source.simulated:
            recordings = [_simulate_enough(run, cfg, progress)]
        else:
            recordings = list(run)
    finally:
        run.close()
    samples = make_samples(recordings, cfg, seed, str(spec))
    samples.config.update(
        params=dict(params),
        faults=run.faults,
        stats=_stats(recordings),
    )
    if progress:
        progress(len(samples), len(samples))
    return samples


def _simulate_enough(run: Iterator[Tracks], cfg: WindowConfig, progress: Progress | None) -> Tracks:
    """Chunks of a simulated run, concatenated once every split holds its share of the cap."""
    target = cfg.samples_per_scenario
    chunks: list[Tracks] = []
    next_check = 1
    while True:
        chunks.append(next(run))
        if len(chunks) < next_check:
            continue
        tracks = Tracks.concat(chunks)
        counts = split_counts(tracks, cfg)
        have = int(counts.sum())
        if progress:
            progress(min(have, target), target)
        if (counts >= np.ceil(np.asarray(cfg.split) * target)).all():
            return tracks
        per_chunk = max(have / len(chunks), 1e-3)
        needed = int(np.ceil(target / per_chunk * 1.05))
        next_check = min(max(needed, len(chunks) + 1), 2 * len(chunks) + 8)
        if len(chunks) > 50 and have == 0:
            raise ScenarioError(
                f"{tracks.source}:{tracks.scenario}: {len(chunks)} chunks simulated without one "
                f"usable window; raise the traffic (vehicles, flow) or lower min_agents"
            )


def _stats(recordings: list[Tracks]) -> dict:
    """Counts over the recordings a SampleSet was built from."""
    frames = sum(t.n_frames for t in recordings)
    return {
        "recordings": len(recordings),
        "tracks": sum(t.n_tracks for t in recordings),
        "rows": sum(len(t) for t in recordings),
        "frames": frames,
        "seconds": round(sum(t.n_frames * t.dt for t in recordings), 3),
        "track_breaks": sum(t.track_breaks for t in recordings),
    }


def _cache_path(spec: Spec, seed: int, cfg: WindowConfig, options: Mapping[str, str]) -> Path:
    return (
        cache_root()
        / "samples"
        / f"{cache_key(spec, spec.resolve(seed, options), seed, cfg, options)}.npz"
    )


def _store(samples: SampleSet, path: Path) -> None:
    """Write ``samples`` to the cache entry ``path``; an unwritable cache is one warning."""
    try:
        samples.save(path)
    except OSError as exc:
        uncached(exc)


def cached_samples(
    spec: Spec,
    seed: int,
    cfg: WindowConfig,
    options: Mapping[str, str] | None = None,
    progress: Progress | None = None,
    use_cache: bool = True,
    rebuild: bool = False,
) -> tuple[SampleSet, str]:
    """The SampleSet of one scenario from the cache, built and stored if missing or corrupt.

    Returns the set and where it came from: 'cache', 'built' or 'rebuilt' (corrupt entry).
    """
    options = options or {}
    if not use_cache:
        return build_samples(spec, seed, cfg, options, progress), "built"
    path = _cache_path(spec, seed, cfg, options)
    origin = "built"
    if path.exists() and not rebuild:
        try:
            return SampleSet.load(path), "cache"
        except ScenarioError:
            origin = "rebuilt"
    samples = build_samples(spec, seed, cfg, options, progress)
    _store(samples, path)
    return samples, origin


def sample_set_bytes(
    spec: Spec, seed: int, cfg: WindowConfig, options: Mapping[str, str], source_module: str
) -> bytes:
    """``build_samples`` of one scenario as file bytes: a job for a worker process, which
    learns the spec's source from ``source_module`` (a source registered in the driver)."""
    SOURCES[spec.source] = source_module
    return build_samples(spec, seed, cfg, dict(options)).to_bytes()


SampleJob = tuple[Spec, int, WindowConfig, dict[str, str], str]
"""The arguments of one ``sample_set_bytes`` job."""


def sample_job(spec: Spec, seed: int, cfg: WindowConfig, options: Mapping[str, str]) -> SampleJob:
    """The ``sample_set_bytes`` job of one scenario, its source as registered here."""
    return spec, seed, cfg, dict(options), SOURCES[spec.source]


BuildMany = Callable[[list[SampleJob]], list[bytes]]
"""Runs ``sample_set_bytes`` on each of a list of jobs, results in order."""


def stream_samples(
    stream: Stream,
    seed: int,
    cfg: WindowConfig,
    options: Mapping[str, str] | None = None,
    progress: Callable[[str], Progress | None] | None = None,
    use_cache: bool = True,
    rebuild: bool = False,
    build_many: BuildMany | None = None,
) -> list[SampleSet]:
    """One SampleSet per stream item, in order (a recurring scenario gives its own set).
    ``build_many``: how the sets missing from the cache are built (several at once, in worker
    processes); None: one after another here, each with its progress bar."""
    jobs = list(zip((item.spec for item in stream.items), stream.seeds(seed), strict=True))
    if build_many is None:
        result = []
        for spec, item_seed in jobs:
            bar = progress(str(spec)) if progress else None
            samples, _ = cached_samples(spec, item_seed, cfg, options, bar, use_cache, rebuild)
            result.append(samples)
        return result
    options = dict(options or {})
    paths = [_cache_path(spec, s, cfg, options) for spec, s in jobs] if use_cache else []
    found: dict[int, SampleSet] = {}
    for i, path in enumerate(paths if not rebuild else []):
        if path.exists():
            with contextlib.suppress(ScenarioError):  # a corrupt entry is built again
                found[i] = SampleSet.load(path)
    missing = [i for i in range(len(jobs)) if i not in found]
    built = build_many([sample_job(*jobs[i], cfg, options) for i in missing])
    for i, data in zip(missing, built, strict=True):
        found[i] = SampleSet.from_bytes(data, str(jobs[i][0]))
        if paths:
            _store(found[i], paths[i])
    return [found[i] for i in range(len(jobs))]


def stream_sample_set(
    stream: Stream,
    seed: int,
    cfg: WindowConfig,
    options: Mapping[str, str] | None = None,
    progress: Callable[[str], Progress | None] | None = None,
    use_cache: bool = True,
    rebuild: bool = False,
    build_many: BuildMany | None = None,
) -> SampleSet:
    """The whole stream as one SampleSet (``stream_samples`` concatenated), its ``config``
    saying how it was made: stream seed, windowing, the stream's specs and each part's own."""
    parts = stream_samples(stream, seed, cfg, options, progress, use_cache, rebuild, build_many)
    merged = SampleSet.concat(parts)
    merged.config = {
        "seed": seed,
        "windows": cfg.as_dict(),
        "stream": [str(item.spec) for item in stream.items],
        "parts": [part.config for part in parts],
    }
    return merged
