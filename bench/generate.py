"""Data generation: harness vs raw simulator loops, INTERACTION parsing, windowing, soak RSS."""

from __future__ import annotations

import argparse
import gc
import time

import numpy as np
import psutil

from bench import raw_highway, raw_interaction, raw_sumo
from scenarios.spec import open_spec, parse_spec
from scenarios.stream import Stream, StreamItem, endless_variants
from scenarios.tracks import Tracks
from scenarios.windows import WindowConfig, make_samples
from tests.scenarios.synthetic import lane_traffic


def windows_per_s(seconds: float) -> float:
    """Samples per second that ``make_samples`` produces from a long synthetic recording."""
    tracks = lane_traffic(n_tracks=2_000, n_frames=40_000, seed=0)
    cfg = WindowConfig(samples_per_scenario=10_000)
    made, started = 0, time.perf_counter()
    while time.perf_counter() - started < seconds:
        made += len(make_samples([tracks], cfg, seed=made))
    return made / (time.perf_counter() - started)


def soak_rss(seconds: float) -> dict:
    """Resident memory over an endless cycle of highway and SUMO variants, windows made."""
    stream = Stream(tuple(StreamItem(parse_spec(s)) for s in ("highway:merge", "sumo:merge")))
    variants = endless_variants(stream, "cycle", seed=0)
    cfg = WindowConfig(samples_per_scenario=2_000)
    process = psutil.Process()
    samples: list[float] = []
    started = time.perf_counter()
    warmup_rss = None
    variants_done = 0
    while time.perf_counter() - started < seconds:
        spec, seed = next(variants)
        run = open_spec(spec, spec.resolve(seed), seed, {}, 200)
        try:
            chunks = [next(run) for _ in range(5)]
        finally:
            run.close()
        make_samples([Tracks.concat(chunks)], cfg, seed)
        del chunks
        gc.collect()
        variants_done += 1
        rss = process.memory_info().rss / 2**20
        if warmup_rss is None and time.perf_counter() - started > min(60.0, seconds / 5):
            warmup_rss = rss
        samples.append(rss)
    base = warmup_rss or samples[0]
    return {
        "soak_seconds": round(time.perf_counter() - started, 1),
        "soak_variants": variants_done,
        "soak_rss_start_mb": round(base, 1),
        "soak_rss_end_mb": round(samples[-1], 1),
        "soak_rss_growth": round(samples[-1] / base - 1, 4),
    }


def run(args: argparse.Namespace) -> dict:
    """All generation figures of the issue, measured in one run."""
    seconds = args.seconds or 5.0
    figures: dict = {}
    figures.update(raw_highway.measure(seconds))
    figures.update(raw_sumo.measure(seconds))
    figures.update(raw_interaction.measure(seconds))
    figures["windows_per_s"] = round(windows_per_s(seconds), 1)
    figures.update(soak_rss(args.soak_seconds or 120.0))
    return {k: round(v, 4) if isinstance(v, float) else v for k, v in figures.items()} | {
        "cpu_count": psutil.cpu_count(),
        "numpy": np.__version__,
    }
