"""Prediction accuracy against constant velocity (CV, the last observed per-step displacement
extrapolated), measured in the same run, from the real commands: ``simloop demo`` (online) and
``simloop train`` with the ``cv-residual`` and ``paper`` model variants (offline).

Each command runs in-process through ``simloop.cli.main`` into a temporary folder (or
``--out DIR``); the figures are read back from the ``metrics.json`` it wrote. The commands'
stdout goes to stderr (nowhere with ``--quiet``), so ``--json`` prints one JSON object only.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from dgsm.trainer import CHECKPOINT
from simloop import cli, report
from simloop.errors import SimloopError

DEMO_COMMAND: tuple[str, ...] = ("demo",)
"""The online part's command, with the demo's own defaults (stream, length, starting point)."""
STREAM = "highway:merge,sumo:roundabout,highway:intersection"
"""The offline stream: one highway-env merge, one SUMO roundabout, one highway-env
intersection."""
VARIANTS: dict[str, tuple[str, ...]] = {
    "cv-residual": ("--optimizer", "adam", "--lr", "0.001", "--clip-norm", "1"),
    "paper": ("--optimizer", "sgd", "--lr", "0.001"),
}
"""``simloop train`` options of each model variant: cv-residual with Adam and clipping, paper
with the paper's SGD at lr 0.001 and no clipping."""
TARGET_VARIANT = "cv-residual"
"""The variant the offline accuracy targets apply to."""
ONLINE_ADE_OVER_CV = 1.0
"""Online ADE / CV ADE at most this in every scenario of the demo."""
HOLDOUT_ADE_OVER_CV = 0.9
"""Held-out ADE / CV ADE at the end of the demo at most this in the scenarios below."""
HOLDOUT_SCENARIOS = ("roundabout", "intersection")
"""Scenarios (by a part of their name) the held-out target applies to."""
FALLBACK_FREE_FROM = 3
"""Segments from this one on (1-based) must not take the divergence fallback."""
OFFLINE_ADE_OVER_CV = 0.8
"""Test ADE / CV ADE after the last scenario at most this in every scenario."""
OFFLINE_MIN_ADE_OVER_CV = 0.6
"""Test minADE@20 / CV ADE after the last scenario at most this in every scenario."""


def _variant_list(text: str) -> list[str]:
    """argparse type of ``--variants``: comma-separated names of VARIANTS, each once."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if not names or unknown or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(
            f"{text!r}: want distinct comma-separated names of {', '.join(VARIANTS)}"
        )
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``python -m bench accuracy``."""
    parser.add_argument("--skip-online", action="store_true", help="do not run the demo")
    parser.add_argument("--skip-offline", action="store_true", help="do not run `simloop train`")
    parser.add_argument(
        "--epochs",
        type=cli._positive_int,
        default=10,
        help="offline epochs per scenario (default 10)",
    )
    parser.add_argument(
        "--samples",
        type=cli._positive_int,
        default=10_000,
        help="offline samples per scenario (default 10000)",
    )
    parser.add_argument(
        "--seed", type=int, metavar="K", help="seed of every run (default: each command's own)"
    )
    parser.add_argument(
        "--variants",
        type=_variant_list,
        default=list(VARIANTS),
        metavar="NAMES",
        help=f"offline model variants, comma-separated (default {','.join(VARIANTS)})",
    )
    parser.add_argument(
        "--out", type=Path, metavar="DIR", help="keep the runs in DIR (default: a temporary folder)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def _progress(args: argparse.Namespace, message: str) -> None:
    """A progress line on stderr unless --quiet."""
    if not args.quiet:
        print(f"bench accuracy: {message}", file=sys.stderr, flush=True)


def simloop(argv: Sequence[str], quiet: bool) -> float:
    """Run ``simloop ARGV`` in-process (its stdout to stderr, or dropped when ``quiet``) with
    torch's thread count restored afterwards; its wall seconds. SimloopError if it fails."""
    threads = torch.get_num_threads()
    sink = io.StringIO() if quiet else sys.stderr
    started = time.perf_counter()
    try:
        with contextlib.redirect_stdout(sink):
            status = cli.main(list(argv))
    except SystemExit as exc:
        status = exc.code
    finally:
        torch.set_num_threads(threads)
    if status != 0:
        raise SimloopError(f"`simloop {' '.join(argv)}` failed with exit status {status}")
    return round(time.perf_counter() - started, 2)


def over(value: float | None, baseline: float | None) -> float | None:
    """``value / baseline`` rounded to 1e-4; None when either is null or the baseline is below
    the reports' ratio floor (CV exact)."""
    if value is None or baseline is None or baseline < report.DEFAULT_STYLE.ratio_floor:
        return None
    return round(value / baseline, 4)


def online_figures(metrics: Mapping) -> dict:
    """Per scenario online and final held-out ADE against CV, per segment memory, weighted
    CKLD and fallback, and the wall time of one online run's metrics."""
    holdout = metrics["forgetting_curve"][-1] if metrics["forgetting_curve"] else {}
    final_ade, final_cv = holdout.get("ade", {}), holdout.get("cv_ade", {})
    scenarios = {
        name: {
            "ade": score["ade"],
            "cv_ade": score["cv_ade"],
            "online_ade_over_cv": over(score["ade"], score["cv_ade"]),
            "holdout_ade": final_ade.get(name),
            "holdout_cv_ade": final_cv.get(name),
            "holdout_ade_over_cv": over(final_ade.get(name), final_cv.get(name)),
        }
        for name, score in metrics["online"].items()
    }
    segments = [
        {
            "segment": k + 1,
            "scenario": s["scenario"],
            "divergence_fallback": s["divergence_fallback"],
            "memory": s["memory"],
            "weighted_ckld": s["weighted_ckld"],
        }
        for k, s in enumerate(metrics["segments"])
    ]
    return {
        "stream": metrics["config"]["stream"],
        "seed": metrics["config"]["train"].get("seed"),
        "seconds_per_scenario": metrics["config"].get("loop", {}).get("seconds_per_scenario"),
        "scenarios": scenarios,
        "segments": segments,
        "seconds": metrics["seconds"],
        "realtime_factor": metrics["realtime_factor"],
    }


def offline_figures(metrics: Mapping) -> dict:
    """Per scenario test ADE/minADE against CV and per row the allocation against the weighted
    CKLD, from the metrics of one ``simloop train`` run (a recurring scenario: its last
    column)."""
    names = metrics["scenarios"]
    cv = metrics["cv_ade"]
    scenarios = {}
    for j, name in enumerate(names):
        ade_final, min_ade_final = metrics["ade"][-1][j], metrics["min_ade"][-1][j]
        scenarios[name] = {
            "ade_after_learning": metrics["ade"][j][j],
            "ade_final": ade_final,
            "min_ade_final": min_ade_final,
            "cv_ade": cv[j],
            "ade_over_cv_after_learning": over(metrics["ade"][j][j], cv[j]),
            "ade_over_cv": over(ade_final, cv[j]),
            "min_ade_over_cv": over(min_ade_final, cv[j]),
        }
    rows = []
    for c, name in enumerate(names):
        past = report.past_names(names, c)
        weighted, allocation = metrics["weighted_ckld"][c], metrics["allocation"][c]
        ranked = len(past) >= 2 and len(weighted) == len(allocation) == len(past)
        rows.append(
            {
                "after": name,
                "past": past,
                "weighted_ckld": weighted,
                "allocation": allocation,
                "divergence_fallback": metrics["divergence_fallback"][c],
                "spearman": report.spearman(allocation, weighted) if ranked else None,
                "largest_weighted_ckld_gets_most_memory": (
                    allocation[int(np.argmax(weighted))] == max(allocation) if ranked else None
                ),
            }
        )
    return {
        "seed": metrics["config"]["seed"],
        "epochs": metrics["config"]["epochs"],
        "scenarios": scenarios,
        "rows": rows,
        "train_seconds": round(sum(metrics["train_seconds"]), 2),
    }


def _target(value: object, target: str, met: bool) -> dict:
    """One entry of the flat target summary."""
    return {"value": value, "target": target, "met": bool(met)}


def _at_most(value: float | None, limit: float) -> dict:
    """A ratio target: ``value`` <= ``limit`` (not met when the value is null)."""
    return _target(value, f"<= {limit}", value is not None and value <= limit)


def online_targets(online: Mapping) -> dict[str, dict]:
    """The demo's targets: online ADE <= CV everywhere, held-out ADE <= 0.9 CV at the end on
    the roundabout and the intersection, no divergence fallback from the third segment on."""
    targets = {}
    for name, figures in online["scenarios"].items():
        targets[f"online {name} ADE/CV"] = _at_most(
            figures["online_ade_over_cv"], ONLINE_ADE_OVER_CV
        )
        if any(part in name for part in HOLDOUT_SCENARIOS):
            targets[f"online {name} held-out ADE/CV at the end"] = _at_most(
                figures["holdout_ade_over_cv"], HOLDOUT_ADE_OVER_CV
            )
    late = [s["divergence_fallback"] for s in online["segments"][FALLBACK_FREE_FROM - 1 :]]
    targets[f"online divergence_fallback from segment {FALLBACK_FREE_FROM}"] = _target(
        late, "all false", bool(late) and not any(late)
    )
    return targets


def offline_targets(variant: str, offline: Mapping) -> dict[str, dict]:
    """A variant's targets: D-GSM's allocation follows the weighted CKLD (without fallback);
    for TARGET_VARIANT also ADE <= 0.8 CV and minADE <= 0.6 CV on every scenario after the last
    one and no divergence fallback."""
    targets = {}
    if variant == TARGET_VARIANT:
        for name, figures in offline["scenarios"].items():
            targets[f"offline {variant} {name} ADE/CV"] = _at_most(
                figures["ade_over_cv"], OFFLINE_ADE_OVER_CV
            )
            targets[f"offline {variant} {name} minADE/CV"] = _at_most(
                figures["min_ade_over_cv"], OFFLINE_MIN_ADE_OVER_CV
            )
        fallback = [row["divergence_fallback"] for row in offline["rows"]]
        targets[f"offline {variant} divergence_fallback"] = _target(
            fallback, "all false", not any(fallback)
        )
    ranked = [row for row in offline["rows"] if len(row["past"]) >= 2]
    targets[f"offline {variant} allocation follows weighted CKLD"] = _target(
        [row["spearman"] for row in ranked],
        "Spearman > 0, largest weighted CKLD gets the most memory, no fallback",
        bool(ranked)
        and all(
            row["spearman"] is not None
            and row["spearman"] > 0
            and row["largest_weighted_ckld_gets_most_memory"]
            and not row["divergence_fallback"]
            for row in ranked
        ),
    )
    return targets


def _seed_args(args: argparse.Namespace) -> list[str]:
    """``--seed K`` when the bench was given one."""
    return [] if args.seed is None else ["--seed", str(args.seed)]


def run_online(args: argparse.Namespace, out: Path) -> dict:
    """``simloop demo`` (DEMO_COMMAND) into ``out/demo`` with its defaults: the online
    figures."""
    folder = out / "demo"
    argv = [*DEMO_COMMAND, "--out", str(folder), "--rerun", "off", "--quiet", *_seed_args(args)]
    _progress(args, f"simloop {' '.join(argv)}")
    simloop(argv, args.quiet)
    return online_figures(read_online_metrics(folder / report.METRICS_FILE))


def read_online_metrics(path: Path) -> dict:
    """The checked metrics of an online run; SimloopError if unreadable or malformed."""
    try:
        metrics = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise SimloopError(f"{path}: cannot read online metrics ({exc})") from None
    return report.check_online_metrics(metrics, str(path))


def run_offline(args: argparse.Namespace, out: Path, variant: str) -> dict:
    """``simloop train`` of one model variant with D-GSM over STREAM: the offline figures."""
    folder = out / variant
    options = [
        "--model",
        variant,
        *VARIANTS[variant],
        "--epochs",
        str(args.epochs),
        "--samples",
        str(args.samples),
        *_seed_args(args),
    ]
    argv = ["train", "--stream", STREAM, "--strategy", "dgsm", *options, "--out", str(folder)]
    _progress(args, f"simloop {' '.join(argv)}")
    seconds = simloop([*argv, *(["--quiet"] if args.quiet else [])], args.quiet)
    figures = offline_figures(report.load_metrics(folder / report.METRICS_FILE))
    return {"options": " ".join(options), "seconds": seconds} | figures


def run(args: argparse.Namespace) -> dict:
    """``python -m bench accuracy``: the online and offline figures and the targets."""
    if args.skip_online and args.skip_offline:
        raise SimloopError("--skip-online with --skip-offline: nothing to measure")
    if args.out is not None:
        for variant in [] if args.skip_offline else args.variants:
            if (args.out / variant / CHECKPOINT).exists():
                raise SimloopError(
                    f"--out {args.out}: {variant}/ holds an earlier run; choose another folder"
                )
    figures: dict = {}
    targets: dict[str, dict] = {}
    with contextlib.ExitStack() as stack:
        out = args.out or Path(stack.enter_context(tempfile.TemporaryDirectory()))
        if not args.skip_online:
            figures["online"] = run_online(args, out)
            targets |= online_targets(figures["online"])
        if not args.skip_offline:
            figures["offline"] = {"stream": STREAM}
            for variant in args.variants:
                figures["offline"][variant] = run_offline(args, out, variant)
                targets |= offline_targets(variant, figures["offline"][variant])
    if args.out is not None:
        figures["out"] = str(args.out)
    figures["targets"] = targets
    figures["all_met"] = all(t["met"] for t in targets.values())
    return figures


def _cell(value: object) -> str:
    """A target's value as short text."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float):
        return f"{value:.3f}"
    if isinstance(value, list):
        return ", ".join(_cell(v) for v in value) or "-"
    return "n/a" if value is None else str(value)


def render(figures: Mapping) -> str:
    """The target summary as a table, for the terminal."""
    rows = [
        [name, _cell(t["value"]), t["target"], "yes" if t["met"] else "NO"]
        for name, t in figures["targets"].items()
    ]
    table = report.format_table(["target", "value", "wanted", "met"], rows)
    return f"{table}\n\nall targets met: {'yes' if figures['all_met'] else 'no'}"
