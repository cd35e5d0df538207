"""``python -m bench NAME [--json]``: run one benchmark and print its figures; bad input and
faults end it with the commands' one-line errors, a stop signal as it ends a command."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from collections.abc import Sequence

from simloop.cli import reported
from simloop.interrupts import report_stop, stop_on_signals

BENCHES = {
    "generate": "bench.generate",
    "train": "bench.train",
    "gem": "bench.gem",
    "divergence": "bench.divergence",
    "loop": "bench.loop",
    "rerun": "bench.rerun_log",
    "accuracy": "bench.accuracy",
    "mutants": "bench.mutants",
    "faults": "bench.faults",
    "scale": "bench.scale",
}


def main(argv: Sequence[str] | None = None) -> int:
    """Run the named benchmark; its module's ``run(args)`` returns a dict of figures.

    A module may also define ``add_arguments(parser)`` (its own options) and
    ``render(figures)`` (the text printed before the JSON without ``--json``).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="python -m bench")
    parser.add_argument("name", choices=sorted(BENCHES))
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--seconds", type=float, default=None, help="time budget per measurement")
    parser.add_argument(
        "--soak-seconds", type=float, default=None, help="length of the memory soak (10 min: 600)"
    )
    name = next((arg for arg in argv if arg in BENCHES), None)
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    module = None
    if name is not None:
        try:
            module = importlib.import_module(BENCHES[name])
        except ModuleNotFoundError as exc:
            print(f"bench {name}: not available ({exc})", file=sys.stderr)
            return 2
        if hasattr(module, "add_arguments"):
            module.add_arguments(parser)
    args = parser.parse_args(argv)
    stop_on_signals()
    try:
        return reported(lambda: _show(module, args, module.run(args)), None, f"bench {args.name}")
    except KeyboardInterrupt:
        return report_stop()


def _show(module, args: argparse.Namespace, figures: dict) -> int:
    """Print a benchmark's figures as ``--json`` and its ``render`` say."""
    if args.json:
        print(json.dumps(figures, indent=2))
    elif hasattr(module, "render"):
        print(module.render(figures))
        print(json.dumps(figures, indent=2))
    else:
        for key, value in figures.items():
            print(f"{key:>36}: {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
