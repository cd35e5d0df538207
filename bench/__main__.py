"""``python -m bench NAME [--json]``: run one benchmark and print its figures."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys

BENCHES = {
    "generate": "bench.generate",
    "train": "bench.train",
    "gem": "bench.gem",
    "divergence": "bench.divergence",
    "loop": "bench.loop",
    "rerun": "bench.rerun_log",
}


def main() -> int:
    """Run the named benchmark; its module's ``run(args)`` returns a dict of figures."""
    parser = argparse.ArgumentParser(prog="python -m bench")
    parser.add_argument("name", choices=sorted(BENCHES))
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--seconds", type=float, default=None, help="time budget per measurement")
    parser.add_argument(
        "--soak-seconds", type=float, default=None, help="length of the memory soak (10 min: 600)"
    )
    args = parser.parse_args()
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    try:
        module = importlib.import_module(BENCHES[args.name])
    except ModuleNotFoundError as exc:
        print(f"bench {args.name}: not available ({exc})", file=sys.stderr)
        return 2
    figures = module.run(args)
    if args.json:
        print(json.dumps(figures, indent=2))
    else:
        for key, value in figures.items():
            print(f"{key:>36}: {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
