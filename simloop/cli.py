"""The ``simloop`` command: scenarios, generate, data inspect."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from scenarios.errors import ScenarioError
from scenarios.samples import SPLITS, SampleSet
from scenarios.spec import SOURCES, get_source
from scenarios.stream import (
    ENDLESS_MODES,
    Stream,
    StreamItem,
    endless_variants,
    parse_stream,
    stream_samples,
)
from scenarios.windows import WindowConfig
from simloop.progress import progress_factory


class CliError(Exception):
    """A bad command line: the message is one line naming the option."""


def _positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text} must be at least 1")
    return value


def _add_data_options(parser: argparse.ArgumentParser) -> None:
    """Options shared by every command that reads scenarios."""
    parser.add_argument(
        "--interaction-root",
        metavar="DIR",
        help="INTERACTION data set folder (default: $INTERACTION_ROOT)",
    )
    parser.add_argument("--seed", type=int, default=0, help="stream seed (default 0)")
    parser.add_argument("--obs-frames", type=_positive_int, default=20, help="observed frames")
    parser.add_argument("--fut-frames", type=_positive_int, default=40, help="future frames")
    parser.add_argument("--stride", type=_positive_int, default=1, help="window stride, frames")
    parser.add_argument(
        "--max-agents", type=_positive_int, default=16, help="agents per scene at most"
    )
    parser.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")
    parser.add_argument("--rebuild", action="store_true", help="rebuild cached sample sets")
    parser.add_argument(
        "--endless",
        choices=ENDLESS_MODES,
        help="draw new variants of the stream forever (bounded by --scenarios)",
    )
    parser.add_argument(
        "--scenarios",
        type=_positive_int,
        default=4,
        dest="n_scenarios",
        help="with --endless: how many variants to take (default 4)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``simloop``."""
    parser = argparse.ArgumentParser(
        prog="simloop",
        description="Simulation-in-the-loop testbed for continual trajectory prediction.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    listing = commands.add_parser("scenarios", help="list sources, scenarios and parameters")
    listing.add_argument("--interaction-root", metavar="DIR", help="INTERACTION data set folder")
    listing.add_argument("--json", action="store_true", help="print one JSON object")

    generate = commands.add_parser(
        "generate", help="generate scene windows of a stream into a sample-set file"
    )
    generate.add_argument(
        "stream", metavar="SPEC", help="source:name[?k=v&...], a comma-separated list, or a .toml"
    )
    generate.add_argument(
        "--samples", type=_positive_int, default=10_000, help="samples per scenario (cap)"
    )
    generate.add_argument("--out", required=True, type=Path, help="output .npz file")
    _add_data_options(generate)

    data = commands.add_parser("data", help="inspect data")
    data_commands = data.add_subparsers(dest="data_command", required=True, metavar="COMMAND")
    inspect = data_commands.add_parser("inspect", help="summarise a stream or a sample-set file")
    inspect.add_argument("target", metavar="SPEC|FILE", help="a stream spec or an .npz file")
    inspect.add_argument(
        "--samples", type=_positive_int, default=10_000, help="samples per scenario (cap)"
    )
    _add_data_options(inspect)
    return parser


def _options(args: argparse.Namespace) -> dict[str, str]:
    """Source options from the command line (and the environment)."""
    root = args.interaction_root or os.environ.get("INTERACTION_ROOT", "")
    return {"interaction_root": root} if root else {}


def _window_config(args: argparse.Namespace) -> WindowConfig:
    """The windowing config the command line asks for."""
    return WindowConfig(
        obs_frames=args.obs_frames,
        fut_frames=args.fut_frames,
        stride=args.stride,
        max_agents=args.max_agents,
        samples_per_scenario=args.samples,
    )


def _resolve_stream(args: argparse.Namespace, text: str) -> Stream:
    """The stream the command line names, expanded to N variants with --endless."""
    stream = parse_stream(text, _options(args))
    mode = args.endless or stream.endless
    if mode is None:
        return stream
    variants = endless_variants(stream, mode, args.seed)
    return Stream(tuple(StreamItem(*next(variants)) for _ in range(args.n_scenarios)))


def _samples_of(args: argparse.Namespace, text: str) -> SampleSet:
    """One SampleSet for the whole stream named on the command line."""
    stream = _resolve_stream(args, text)
    parts = stream_samples(
        stream,
        args.seed,
        _window_config(args),
        _options(args),
        progress_factory(args.quiet),
        use_cache=not args.no_cache,
        rebuild=args.rebuild,
    )
    merged = SampleSet.concat(parts)
    merged.config = {
        "seed": args.seed,
        "windows": _window_config(args).as_dict(),
        "stream": [str(item.spec) for item in stream.items],
        "parts": [p.config for p in parts],
    }
    return merged


def summarise(samples: SampleSet) -> dict:
    """The summary ``data inspect --json`` prints (counts, shapes, splits, per scenario)."""
    parts = samples.config.get("parts") or [samples.config]
    stats = [p.get("stats", {}) for p in parts]
    agents = samples.agents_per_sample
    per_scenario = []
    for code, name in enumerate(samples.scenarios):
        mine = samples.sample_scenario == code
        per_scenario.append(
            {
                "scenario": name,
                "spec": samples.specs[code],
                "samples": int(mine.sum()),
                "splits": {
                    split: int((mine & (samples.sample_split == i)).sum())
                    for i, split in enumerate(SPLITS)
                },
                "agents_per_sample_mean": round(float(agents[mine].mean()), 3)
                if mine.any()
                else 0.0,
            }
        )
    return {
        "recordings": sum(s.get("recordings", 0) for s in stats),
        "tracks": sum(s.get("tracks", 0) for s in stats),
        "frames": sum(s.get("frames", 0) for s in stats),
        "samples": len(samples),
        "obs_frames": samples.obs_frames,
        "fut_frames": samples.fut_frames,
        "agents_per_sample_mean": round(float(agents.mean()), 3) if len(agents) else 0.0,
        "agents_per_sample_max": int(agents.max(initial=0)),
        "seconds": round(sum(s.get("seconds", 0.0) for s in stats), 3),
        "splits": {split: int((samples.sample_split == i).sum()) for i, split in enumerate(SPLITS)},
        "track_breaks": sum(s.get("track_breaks", 0) for s in stats),
        "faults": sum(p.get("faults", 0) for p in parts),
        "scenarios": per_scenario,
    }


def _print_summary(summary: dict, out=sys.stdout) -> None:
    """A human-readable table of a summary."""
    header = f"{'scenario':<34} {'samples':>8} {'train':>7} {'val':>6} {'test':>6} {'agents':>7}"
    print(header, file=out)
    print("-" * len(header), file=out)
    for row in summary["scenarios"]:
        s = row["splits"]
        print(
            f"{row['spec'] or row['scenario']:<34.34} {row['samples']:>8} {s['train']:>7} "
            f"{s['val']:>6} {s['test']:>6} {row['agents_per_sample_mean']:>7.2f}",
            file=out,
        )
    print(
        f"\n{summary['samples']} samples of {summary['obs_frames']}+{summary['fut_frames']} "
        f"frames from {summary['recordings']} recordings, {summary['tracks']} tracks, "
        f"{summary['seconds']:.1f} s of traffic; agents per sample mean "
        f"{summary['agents_per_sample_mean']:.2f}, max {summary['agents_per_sample_max']}; "
        f"track breaks {summary['track_breaks']}, simulator faults {summary['faults']}",
        file=out,
    )


def cmd_scenarios(args: argparse.Namespace) -> int:
    """List every source, scenario and parameter."""
    listing = {}
    notes = {}
    for name in SOURCES:
        try:
            defs = get_source(name).scenarios(_options(args))
        except ScenarioError as exc:
            notes[name] = str(exc)
            defs = {}
        listing[name] = {
            scen.name: {
                "help": scen.help,
                "params": {
                    p.name: {
                        "default": p.default,
                        "low": p.low,
                        "high": p.high,
                        "choices": list(p.choices),
                        "vary": list(p.vary),
                        "help": p.help,
                        "describe": p.describe(),
                    }
                    for p in scen.params
                },
            }
            for scen in defs.values()
        }
    if args.json:
        print(json.dumps({"sources": listing, "notes": notes}, indent=2))
        return 0
    for source, scenarios in listing.items():
        print(f"{source}:")
        if source in notes:
            print(f"  ({notes[source]})")
        for name, scen in scenarios.items():
            print(f"  {source}:{name}  {scen['help']}")
            for pname, param in scen["params"].items():
                print(f"      {pname:<22} {param['help']} ({param['describe']})")
    return 0


def cmd_generate(args: argparse.Namespace) -> int:
    """Generate a stream's samples into one file and summarise it."""
    if args.out.suffix != ".npz":
        raise CliError(f"--out {args.out}: the file name must end in .npz")
    samples = _samples_of(args, args.stream)
    samples.save(args.out)
    summary = summarise(samples) | {"out": str(args.out)}
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(summary)
        print(f"wrote {args.out}")
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    """Summarise a sample-set file or a stream."""
    target = Path(args.target)
    if target.suffix == ".npz":
        samples = SampleSet.load(target)
    else:
        samples = _samples_of(args, args.target)
    summary = summarise(samples)
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(summary)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: run one command; bad input gives one line on stderr and exit status 2."""
    args = build_parser().parse_args(argv)
    handlers = {"scenarios": cmd_scenarios, "generate": cmd_generate, "data": cmd_inspect}
    try:
        return handlers[args.command](args)
    except (ScenarioError, CliError) as exc:
        print(f"simloop: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("simloop: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
