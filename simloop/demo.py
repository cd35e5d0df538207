"""The demo (``simloop demo``): its stream, its length and its pretrained starting point.

The stream mixes both simulators and three kinds of traffic, dense enough that every scenario
gives the paper's 6,000 divergence cases (one per simulated agent per tick) within its 50 s,
so D-GSM allocates memory from a reliable weighted CKLD in every segment from the third on.

The model starts from ``PRETRAINED``: cv-residual weights trained offline (``simloop train``,
Joint) on other variants of the same three scenarios (stream seed ``PRETRAIN_SEED``, not the
demo's), so the online run shows a predictor ahead of constant velocity from its first tick
and what continual learning then does to it. ``python -m simloop.demo`` (``make pretrained``)
rebuilds the file from ``PRETRAIN_ARGS``; the same command gives the same weights.
"""

from __future__ import annotations

import io
import sys
import tempfile
from pathlib import Path

import torch

from scenarios.cache import write_atomic

STREAM = (
    "highway:merge?vehicles_count=20,sumo:roundabout?flow=900,"
    "sumo:intersection?flow=900,highway:merge?vehicles_count=20"
)
SECONDS_PER_SCENARIO = 50.0
PRETRAINED = Path(__file__).parent / "assets" / "demo-pretrained.pt"
PRETRAIN_SEED = 1000
PRETRAIN_ARGS = [
    "train",
    "--stream",
    ",".join(dict.fromkeys(STREAM.split(","))),
    "--seed",
    str(PRETRAIN_SEED),
    "--samples",
    "3000",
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
    "4",
]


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
        export_weights(out / "checkpoint.pt", PRETRAINED)
    print(f"wrote {PRETRAINED}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
