"""The online loop: realtime factor with D-GSM online and Rerun saving, Rerun's share of the
wall time, and resident-memory growth over an endless run (the recording file aside)."""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace
from pathlib import Path

import torch

from dgsm.online import OnlineConfig
from dgsm.trainer import TrainConfig
from scenarios.spec import parse_spec
from scenarios.stream import Stream, StreamItem, endless_variants
from simloop.loop import LoopConfig, run_online
from simloop.viz import VizConfig

SPECS = ("highway:merge", "sumo:roundabout")
SOAK_MEMORY = 500
"""Repository limit M of the soak, small so that the bounded stores (repository, window
buffers) fill early in the soak: growth after that is not the stores filling up."""
SOAK_REALTIME = 5.0
"""Simulated seconds per wall second assumed when sizing the soak from --soak-seconds."""
TRAIN = TrainConfig(strategy="dgsm", learning_rate=0.05, clip_norm=1.0)


def realtime(spec: str, seconds: float, out: Path) -> dict:
    """One online run of ``seconds`` simulated seconds: its metrics of interest."""
    stream = Stream((StreamItem(parse_spec(spec)),))
    variants = stream.variants(0)
    metrics, _ = run_online(
        variants,
        LoopConfig(seconds_per_scenario=seconds),
        TRAIN,
        OnlineConfig(),
        VizConfig(mode="save", out_dir=out),
        label=spec,
    )
    return metrics


def soak(seconds: float, out: Path) -> dict:
    """RSS over an endless cycle of the two scenarios for ``seconds`` of simulated time."""
    stream = Stream(tuple(StreamItem(parse_spec(s)) for s in SPECS))
    loop = LoopConfig(seconds_per_scenario=60.0, duration=seconds, eval_every=100)
    metrics, _ = run_online(
        endless_variants(stream, "cycle", 0),
        loop,
        replace(TRAIN, memory=SOAK_MEMORY),
        OnlineConfig(recent_windows=SOAK_MEMORY // 2, holdout_windows=SOAK_MEMORY // 5),
        VizConfig(mode="save", out_dir=out),
        label="soak",
    )
    rss = metrics["rss_mb"]
    warm = rss[min(len(rss) - 1, max(1, len(rss) // 5))]
    return {
        "soak_sim_seconds": metrics["sim_seconds"],
        "soak_wall_seconds": metrics["seconds"],
        "rss_start_mb": warm,
        "rss_end_mb": rss[-1],
        "rss_growth": round(rss[-1] / warm - 1, 4),
    }


def run(args: argparse.Namespace) -> dict:
    """``python -m bench loop``: realtime factors, Rerun share and the memory soak."""
    torch.set_num_threads(1)
    seconds = args.seconds if args.seconds is not None else 60.0
    figures: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        shares = []
        for spec in SPECS:
            metrics = realtime(spec, seconds, Path(tmp) / spec.replace(":", "_"))
            key = spec.split(":")[0]
            figures[f"{key}_realtime_factor"] = metrics["realtime_factor"]
            figures[f"{key}_rerun_share"] = metrics["rerun_share"]
            shares.append(metrics["rerun_share"])
        figures["realtime_factor"] = min(
            figures[f"{s.split(':')[0]}_realtime_factor"] for s in SPECS
        )
        figures["rerun_share"] = max(shares)
        soak_sim = (args.soak_seconds if args.soak_seconds is not None else 120.0) * SOAK_REALTIME
        figures.update(soak(soak_sim, Path(tmp) / "soak"))
    return figures
