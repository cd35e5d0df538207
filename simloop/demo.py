"""The demo (``simloop demo``): its stream, its length and its pretrained starting point.

The stream mixes both simulators and three kinds of traffic, dense enough that every scenario
gives the paper's 6,000 divergence cases (one per simulated agent per tick) within its 50 s,
so D-GSM allocates memory from a reliable weighted CKLD from the third segment on (with one
past scenario the allocation is all of M_cl whatever the divergence).

The model starts from ``PRETRAINED``: cv-residual weights trained offline (``simloop train``,
Joint) on other variants of the same three scenarios (stream seed ``PRETRAIN_SEED``, not the
demo's: other drivers and demand on the same maps), so the online run shows a predictor ahead
of constant velocity from its first tick and what continual learning then does to it.
``python -m simloop.demo`` (``make pretrained``) rebuilds the file from ``PRETRAIN_ARGS``; the
same command gives the same weights.
"""

from __future__ import annotations

import io
import sys
import tempfile
from pathlib import Path

import torch

from dgsm.trainer import CHECKPOINT
from scenarios.cache import write_atomic

STREAM = (
    "highway:merge?vehicles_count=20&lanes_count=2,"
    "sumo:roundabout?flow=900&radius=25&arms=4&ring_lanes=1&arm_length=60,"
    "sumo:intersection?flow=900&control=priority&lanes=1&arm_length=80"
)
"""Dense traffic on fixed maps: a seed varies only the drivers and the demand, so the weights
pretrained on other seeds (``PRETRAIN_SEED``) know the roads; across map variants (another
roundabout radius or arm count) they did not beat constant velocity. The junctions' arms are
short (roundabout 60 m, default 150 m; intersection 80 m, default 200 m) so that the ego's 50 m
neighbourhood holds the junction: with the default arms the ego (the oldest vehicle) spent its
first 20 s on a straight arm, and the held-out block (10-20 s) was free flow, where constant
velocity errs 0.2 m on the roundabout and a model that has learned junction traffic can only
lose (held-out ADE 2.4x CV there)."""
SECONDS_PER_SCENARIO = 50.0
OPTIMIZER = "sgd"
LEARNING_RATE = 0.01
"""Fine-tuning a pretrained model with SGD, not the online default (Adam at 1e-3): Adam moves
every weight by about its learning rate per step whatever the gradient's size, and its few
hundred steps per scenario pulled the pretrained model off what it knew. Measured on this
stream (seed 0; online ADE / CV merge, roundabout, intersection): no training 0.81 / 0.94 /
0.97, Adam 1e-4 0.73 / 0.96 / 1.06, Adam 2e-5 0.76 / 0.94 / 1.02, SGD 0.01 0.78 / 0.94 / 0.96,
which also gives the lowest held-out ADE at the end on the intersection (0.68 x CV)."""
TRAIN_EVERY = 4
"""Ticks per optimiser step: half the online default, whose constrained steps on 16-agent
scenes would take half of the demo's time on two cores."""
MEMORY_CL = 300
"""M_cl for the demo's 50 s scenarios, which keep about 200 training windows each: at the
default 3,500 every past scenario's allocation exceeds what it holds, so D-GSM would keep all
of each and allocate nothing; 300 gives the most divergent past scenario 150 windows and the
others their share by weighted CKLD."""
PRETRAINED = Path(__file__).parent / "assets" / "demo-pretrained.pt"
PRETRAIN_SEED = 1000
PRETRAIN_ARGS = [  # 45 min on 2 shared CPU cores, most of it training
    "train",
    "--stream",
    ",".join(dict.fromkeys(STREAM.split(","))),
    "--seed",
    str(PRETRAIN_SEED),
    "--samples",
    "10000",
    "--strategy",
    "joint",
    "--model",
    "cv-residual",
    "--optimizer",
    "adam",
    "--lr",
    "0.001",
    "--clip-norm",
    "1",
    "--batch-size",
    "64",
    "--epochs",
    "10",
]
"""Joint training on 10,000 windows per scenario for 10 epochs: test ADE / CV after the third
scenario merge 0.19, roundabout 0.43, intersection 0.66 (3,000 windows for 4 epochs, with 200 m
intersection arms: 0.40, 0.93, 1.06, and the demo's roundabout then stayed at 0.95 x CV
online)."""


def export_weights(checkpoint: Path, out: Path) -> None:
    """Write the model weights (and variant) of a ``simloop train`` checkpoint to ``out``."""
    raw = torch.load(checkpoint, map_location="cpu", weights_only=False)
    buffer = io.BytesIO()
    torch.save(
        {
            "model": raw["model"],
            "variant": raw["results"]["config"]["model"],
            "recipe": "simloop " + " ".join(PRETRAIN_ARGS),
        },
        buffer,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, buffer.getvalue())


def main() -> int:
    """Rebuild ``PRETRAINED``: train with ``PRETRAIN_ARGS``, keep only the model weights."""
    from simloop.cli import main as simloop_main

    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "pretrain"
        status = simloop_main([*PRETRAIN_ARGS, "--out", str(out)])
        if status != 0:
            return status
        export_weights(out / CHECKPOINT, PRETRAINED)
    print(f"wrote {PRETRAINED}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
