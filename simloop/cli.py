"""The ``simloop`` command; each command's ``--help`` shows every option and its default.

Commands:
  scenarios   list every source, scenario and parameter (default, seeded variation, range)
  generate    generate scene windows of a stream into one .npz sample-set file
  data        ``data inspect``: summarise a stream or a sample-set file
  train       train a continual learner offline over a stream, scenario after scenario
  divergence  CKLD matrix and weighted CKLD between a stream's scenarios
  experiment  the paper's experiments I, II, III (forgetting, memory, compare)
  run         drive through a stream while the learner predicts and trains online
  demo        ``run`` on the embedded demo stream, from its pretrained weights
  stress      stream perturbations x strategies, online, compared in one report

Every option that sets a config field (``TrainConfig``, ``OnlineConfig``, ``LoopConfig``,
``DivergenceConfig``, ``WindowConfig``, ``VizConfig``, the demo's values in ``simloop.demo``)
takes its default from that field through ``_default``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import torch

from dgsm.divergence import DivergenceConfig, DivergenceWarning
from dgsm.errors import DgsmError
from dgsm.gem import OPTIMIZERS
from dgsm.model import MODEL_VARIANTS, ModelConfig, SocialSTGCNN
from dgsm.online import ONLINE_TRAINING, OnlineConfig
from dgsm.precision import PRECISIONS
from dgsm.predictor import PREDICTORS, load_model_weights, predictor_class
from dgsm.strategies import STRATEGIES, make_strategy
from dgsm.trainer import TrainConfig
from scenarios import shards
from scenarios.cache import cache_folder, write_atomic
from scenarios.errors import ScenarioError, SimulatorError
from scenarios.samples import SPLITS, SampleSet
from scenarios.spec import SOURCES, scenario_defs, task_of
from scenarios.stream import (
    ENDLESS_MODES,
    MAX_ENDLESS_VARIANTS,
    Stream,
    StreamItem,
    endless_variants,
    parse_stream,
    sample_job,
    sample_set_bytes,
    stream_sample_set,
    stream_samples,
)
from scenarios.sumo.source import OPTION_PREFIX as SUMO_OPTION_PREFIX
from scenarios.sumo.source import SumoConfig
from scenarios.windows import WindowConfig
from simloop import demo as demo_spec
from simloop import package_version, report
from simloop.errors import SimloopError, os_error_line, shown
from simloop.executor import (
    RAY_EXTRA,
    ExecutorConfig,
    connect_ray,
    run_jobs,
    sample_set_builder,
)
from simloop.interrupts import report_stop
from simloop.learn import (
    compare_sweep,
    divergence_between,
    forgetting_sweep,
    learner_stream,
    memory_sweep,
    run_experiment,
    train_stream,
)
from simloop.loop import TRAIN_AGENTS, LoopConfig, run_online
from simloop.outfolder import claim_output
from simloop.progress import ProgressBar, progress_factory
from simloop.runconfig import add_config_options
from simloop.runconfig import dump as dump_config
from simloop.runconfig import expand as expand_config
from simloop.stress import PERTURBATIONS, run_stress, stress_sweep
from simloop.sweep import SWEEP_FILE, Sweep
from simloop.viz import VizConfig, taken_ports, viewer_url


class CliError(Exception):
    """A bad command line: the message is one line naming the option."""


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Help that ends each option's line with its default, except where the default is None
    or False (an unset option, a flag): those would only say "(default: None)"."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line on stderr, exit status 2, and whose
    help shows each option's default."""

    def __init__(self, *args, formatter_class=_HelpFormatter, **kwargs):
        super().__init__(*args, formatter_class=formatter_class, **kwargs)

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _default(config, name: str):
    """The default of field ``name`` of ``config``: a config dataclass's declared default, or
    the field's value in a config instance (``ONLINE_TRAINING``). The one source of every
    option default that has a home in a config, so the command line follows the configs."""
    if name not in {f.name for f in dataclasses.fields(config)}:
        raise AttributeError(f"{config!r} has no field {name!r}")
    return getattr(config, name)


def _config_option(parser, flag: str, config, name: str, help: str, **kwargs) -> None:
    """Add ``flag`` whose default is field ``name`` of ``config`` (see ``_default``)."""
    parser.add_argument(flag, default=_default(config, name), help=help, **kwargs)


def _port(text: str) -> int:
    """argparse type: a TCP port, 1..65535."""
    value = _positive_int(text)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"{text} is not a port (1..65535)")
    return value


def _integer(text: str, low: int) -> int:
    """``text`` as an integer >= ``low``; argparse.ArgumentTypeError otherwise."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"{text} must be at least {low}")
    return value


def _seed(text: str) -> int:
    """argparse type: a seed, an integer >= 0."""
    return _integer(text, 0)


def _positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return _integer(text, 1)


def _count(text: str) -> int:
    """argparse type: an integer >= 0."""
    return _integer(text, 0)


def _positive_seconds(text: str) -> float:
    """argparse type: a finite number of seconds > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 < value < math.inf:
        raise argparse.ArgumentTypeError(f"{text} must be a positive number of seconds")
    return value


def _variants(text: str) -> int:
    """argparse type: variants of an endless stream, 1..MAX_ENDLESS_VARIANTS."""
    value = _positive_int(text)
    if value > MAX_ENDLESS_VARIANTS:
        raise argparse.ArgumentTypeError(f"{text} is above the bound of {MAX_ENDLESS_VARIANTS:,}")
    return value


def _samples(text: str) -> int:
    """argparse type: samples per scenario, 1..WindowConfig.MAX_SAMPLES_PER_SCENARIO."""
    value = _positive_int(text)
    if value > WindowConfig.MAX_SAMPLES_PER_SCENARIO:
        raise argparse.ArgumentTypeError(
            f"{text} is above the bound of {WindowConfig.MAX_SAMPLES_PER_SCENARIO:,} per scenario"
        )
    return value


def _add_sim_timeout(parser: argparse.ArgumentParser) -> None:
    _config_option(
        parser,
        "--sim-timeout",
        SumoConfig,
        "worker_timeout_s",
        "seconds a SUMO worker may go without an answer before it is killed, restarted and "
        "counted as a simulator fault",
        type=_positive_seconds,
        metavar="SECONDS",
    )


def _add_executor_options(parser: argparse.ArgumentParser) -> None:
    """Where a command's independent jobs run: worker processes or a Ray cluster."""
    parser.add_argument(
        "--workers",
        type=_positive_int,
        default=ExecutorConfig.workers,
        help="jobs (scenarios' sample sets, sweep runs) at once on this machine (default: its "
        "cores; 1: one after another in this process); with --ray local, Ray's CPUs",
    )
    _config_option(
        parser,
        "--retries",
        ExecutorConfig,
        "retries",
        "runs more of a job whose worker process died",
        type=_count,
    )
    parser.add_argument(
        "--ray",
        metavar="local|auto|ADDRESS",
        default=ExecutorConfig.ray,
        help="run the jobs as Ray tasks: local starts a Ray for this run, auto joins the "
        f"cluster this machine is part of, ADDRESS another (needs {RAY_EXTRA})",
    )


def _executor(args: argparse.Namespace) -> ExecutorConfig:
    """The executor the command line asks for; with --ray, connected before anything is
    written (a one-line error when Ray is missing or its cluster cannot be reached)."""
    executor = ExecutorConfig(args.workers, args.retries, args.ray)
    if executor.ray is not None:
        connect_ray(executor)
    return executor


def _add_data_options(parser: argparse.ArgumentParser) -> None:
    """Options shared by every command that reads scenarios."""
    parser.add_argument(
        "--interaction-root",
        metavar="DIR",
        help="INTERACTION data set folder (default: $INTERACTION_ROOT)",
    )
    _add_sim_timeout(parser)
    _config_option(parser, "--seed", TrainConfig, "seed", "stream seed", type=_seed)
    for option, help_text in (
        ("obs_frames", "observed frames"),
        ("fut_frames", "future frames"),
        ("stride", "window stride, frames"),
        ("max_agents", "agents per scene at most"),
    ):
        parser.add_argument(
            f"--{option.replace('_', '-')}",
            type=_positive_int,
            default=_default(WindowConfig, option),
            help=help_text,
        )
    _add_executor_options(parser)
    parser.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")
    parser.add_argument(
        "--rebuild",
        action="store_true",
        help="rebuild cached sample sets, SUMO networks and demand (these are also checked "
        "against their manifests on every use)",
    )
    parser.add_argument(
        "--endless",
        choices=ENDLESS_MODES,
        help="draw new variants of the stream forever (bounded by --scenarios)",
    )
    parser.add_argument(
        "--scenarios",
        type=_variants,
        default=4,
        dest="n_scenarios",
        help=f"with --endless: how many variants to take (at most {MAX_ENDLESS_VARIANTS:,})",
    )
    parser.add_argument(
        "--samples",
        "--samples-per-scenario",
        dest="samples",
        type=_samples,
        default=_default(WindowConfig, "samples_per_scenario"),
        help=f"samples per scenario, a seeded uniform subsample (at most "
        f"{WindowConfig.MAX_SAMPLES_PER_SCENARIO:,})",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def _checkpoint(text: str) -> Path | None:
    """argparse type of ``--init-from``: a path, or ``none`` for a fresh model."""
    return None if text == "none" else Path(text)


def _add_divergence_options(parser: argparse.ArgumentParser, min_cases: int) -> None:
    """``--min-cases`` (default ``min_cases``), ``--mdn-epochs``, ``--divergence-repeats`` and
    ``--mc-draws`` of the divergence measure."""
    parser.add_argument(
        "--min-cases",
        type=int,
        default=min_cases,
        help="divergence cases for a reliable CKLD (Appendix B); equal memory until then",
    )
    _config_option(
        parser,
        "--mdn-epochs",
        DivergenceConfig,
        "epochs",
        "most MDN epochs (early stopping on held-out cases ends most fits sooner)",
        type=_positive_int,
    )
    _config_option(
        parser,
        "--divergence-repeats",
        DivergenceConfig,
        "repeats",
        "MDN fits per scenario on bootstrap resamples: every CKLD's mean and 90%% interval",
        type=_positive_int,
    )
    _config_option(
        parser,
        "--mc-draws",
        DivergenceConfig,
        "n_mc",
        "Monte-Carlo draws per condition of each CKLD",
        type=_positive_int,
    )


def _add_learner_options(
    parser: argparse.ArgumentParser, learner: TrainConfig | type[TrainConfig], strategy: bool
) -> None:
    """Options of the learner, defaults from ``learner``: ``TrainConfig`` (the paper's) offline,
    ``ONLINE_TRAINING`` online; ``--strategy`` unless ``strategy`` is False."""
    if strategy:
        parser.add_argument(
            "--strategy",
            default=_default(learner, "strategy"),
            help=f"one of {', '.join(STRATEGIES)}, or a Strategy subclass of yours as "
            f"package.module:Class",
        )
    _config_option(
        parser,
        "--predictor",
        learner,
        "predictor",
        f"what predicts: {', '.join(PREDICTORS)} (constant velocity, the baseline: it never "
        f"learns), or a predictor class of yours as package.module:Class",
        metavar="NAME",
    )
    _config_option(
        parser,
        "--model",
        learner,
        "model",
        "base model of the social-stgcnn predictor: paper (the paper's Social-STGCNN) or "
        "cv-residual (a residual over constant velocity that starts at it)",
        choices=MODEL_VARIANTS,
    )
    _config_option(
        parser,
        "--init-from",
        learner,
        "init_from",
        "start from the model weights of a `simloop train` or `simloop run` checkpoint.pt "
        "(none: a fresh model)",
        type=_checkpoint,
        metavar="CHECKPOINT",
    )
    _config_option(parser, "--lr", learner, "learning_rate", "learning rate", type=float)
    _config_option(parser, "--clip-norm", learner, "clip_norm", "gradient norm limit", type=float)
    _config_option(
        parser,
        "--optimizer",
        learner,
        "optimizer",
        "sgd (the paper) or adam",
        choices=sorted(OPTIMIZERS),
    )
    _config_option(
        parser, "--memory", learner, "memory", "repository limit M, samples", type=_positive_int
    )
    _config_option(
        parser,
        "--memory-cl",
        learner,
        "memory_cl",
        "memory M_cl for the projection",
        type=_positive_int,
    )
    divergence = learner.divergence if isinstance(learner, TrainConfig) else DivergenceConfig
    _add_divergence_options(parser, _default(divergence, "min_cases"))
    _config_option(parser, "--solver", learner, "solver", "QP solver: daqp or quadprog")
    _config_option(parser, "--device", learner, "device", "torch device: cpu or cuda")
    parser.add_argument(
        "--compile",
        action="store_true",
        default=_default(learner, "compile"),
        help="compile the model with torch.compile: 1.4x faster steps, but every new batch "
        "shape compiles again (minutes per run): for long runs only",
    )
    _config_option(
        parser,
        "--precision",
        learner,
        "precision",
        "fp32, bf16 (matrix products in bf16 on the matrix units; weights, loss and the "
        "projection in fp32) or auto (bf16 where the CPU has AMX or AVX512-BF16, or on a GPU)",
        choices=PRECISIONS,
    )


def _add_train_options(
    parser: argparse.ArgumentParser, strategy: bool = True, resume: bool = True
) -> None:
    """Options of the offline learner (the paper's defaults, ``TrainConfig``)."""
    _add_learner_options(parser, TrainConfig, strategy)
    _config_option(
        parser, "--epochs", TrainConfig, "epochs", "epochs per scenario", type=_positive_int
    )
    _config_option(
        parser, "--batch-size", TrainConfig, "batch_size", "scenes per step", type=_positive_int
    )
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    _add_overwrite_option(parser)
    if resume:
        parser.add_argument("--resume", action="store_true", help="continue a killed run in --out")


def _add_overwrite_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the earlier run in --out (everything in that run folder is removed)",
    )


_LOOP_OPTIONS = (
    ("--train-every", _positive_int, LoopConfig, "train_every", "ticks per training tick"),
    (
        "--updates-per-tick",
        _positive_int,
        LoopConfig,
        "updates_per_tick",
        "optimiser steps at each training tick",
    ),
    (
        "--gate-agents",
        _positive_int,
        LoopConfig,
        "gate_agents",
        "scored agents the CV gate's recent ADEs average over (exponential averages)",
    ),
    ("--batch-size", _positive_int, OnlineConfig, "batch_size", "scenes per step"),
    (
        "--warmup-windows",
        _positive_int,
        OnlineConfig,
        "warmup_windows",
        "training windows a scenario holds before its first optimiser step",
    ),
    ("--perception-radius", float, LoopConfig, "perception_radius", "metres around the ego"),
    (
        "--reallocate-every",
        _positive_int,
        OnlineConfig,
        "reallocate_every",
        "new windows between divergence re-measurements",
    ),
    (
        "--divergence-delay",
        _count,
        OnlineConfig,
        "divergence_delay",
        "ticks from asking for a divergence measurement to the memory allocation it gives: "
        "the MDN fits run beside the loop meanwhile (0: the loop waits for them)",
    ),
    (
        "--eval-every",
        _positive_int,
        LoopConfig,
        "eval_every",
        "ticks between held-out tests, also at each scenario's end",
    ),
)
"""(flag, type, config, field, help) of the online loop's numeric options."""


def _add_run_options(parser: argparse.ArgumentParser, out_required: bool = True) -> None:
    """Options of the online loop (``run``, ``demo``, ``stress``): defaults from
    ``LoopConfig``, ``OnlineConfig``, ``ONLINE_TRAINING`` and ``VizConfig``."""
    parser.add_argument("--interaction-root", metavar="DIR", help="INTERACTION data set folder")
    _add_sim_timeout(parser)
    _config_option(parser, "--seed", ONLINE_TRAINING, "seed", "stream seed", type=_seed)
    parser.add_argument(
        "--endless", choices=ENDLESS_MODES, help="draw new variants of the stream forever"
    )
    _config_option(
        parser,
        "--duration",
        LoopConfig,
        "duration",
        "stop after this many simulated seconds",
        type=float,
    )
    _config_option(
        parser,
        "--seconds-per-scenario",
        LoopConfig,
        "seconds_per_scenario",
        "simulated seconds in each scenario",
        type=float,
    )
    _add_learner_options(parser, ONLINE_TRAINING, strategy=True)
    for flag, kind, config, name, text in _LOOP_OPTIONS:
        _config_option(parser, flag, config, name, text, type=kind)
    _config_option(
        parser,
        "--train-agents",
        LoopConfig,
        "train_agents",
        "all: train on every agent of the simulation whose future is known; perceived: on the "
        "ego's scene only (what is predicted and scored is the ego's scene either way)",
        choices=TRAIN_AGENTS,
    )
    _config_option(
        parser,
        "--cv-gate",
        LoopConfig,
        "cv_gate",
        "deliver a blend of the model's and constant velocity's paths weighted by their recent "
        "online ADEs in the scenario, so that a model that does not know the traffic yet gives "
        "way to CV (gated_ade scores what was delivered; the model's own figures are unchanged)",
        action=argparse.BooleanOptionalAction,
    )
    parser.add_argument(
        "--threads",
        type=_positive_int,
        default=1,
        help="torch CPU threads: per-tick work is tiny and shares the cores with the "
        "simulator, where more threads stall each other",
    )
    parser.add_argument(
        "--rerun",
        choices=("off", "save", "spawn", "connect", "serve"),
        default="save",
        help="off, save (DIR/recording.rrd), spawn a viewer, connect, serve the web viewer",
    )
    _config_option(
        parser,
        "--connect-url",
        VizConfig,
        "connect_url",
        "with --rerun connect: the viewer's gRPC URL",
    )
    _config_option(
        parser,
        "--rerun-port",
        VizConfig,
        "grpc_port",
        "with --rerun serve: the gRPC server's port (spawn: the viewer's)",
        type=_port,
    )
    _config_option(
        parser,
        "--rerun-web-port",
        VizConfig,
        "web_port",
        "with --rerun serve: the web viewer's port",
        type=_port,
    )
    _config_option(
        parser,
        "--rerun-bind",
        VizConfig,
        "bind",
        "with --rerun serve: the IPv4 address the gRPC server listens on (0.0.0.0: all)",
    )
    parser.add_argument(
        "--keep-serving",
        action="store_true",
        help="with --rerun serve: keep the viewer up after the run until Ctrl-C",
    )
    parser.add_argument("--out", type=Path, required=out_required, help="output folder")
    _add_overwrite_option(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


DEMO_DEFAULTS = {
    "seconds_per_scenario": demo_spec.SECONDS_PER_SCENARIO,
    "init_from": demo_spec.PRETRAINED,
    "train_every": demo_spec.TRAIN_EVERY,
    "lr": demo_spec.LEARNING_RATE,
    "optimizer": demo_spec.OPTIMIZER,
    "memory_cl": demo_spec.MEMORY_CL,
    "out": Path("runs/demo"),
}
"""Where ``simloop demo`` departs from ``run`` (the reasons are in ``simloop.demo``)."""


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``simloop``."""
    parser = _Parser(
        prog="simloop",
        description="Simulation-in-the-loop testbed for continual trajectory prediction.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    commands = parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND", parser_class=_Parser
    )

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
        "--out",
        required=True,
        type=Path,
        help="output .npz file, or a folder: one .npz shard per variant and a manifest.json",
    )
    generate.add_argument(
        "--resume",
        action="store_true",
        help="with a folder: keep the shards already there (hash checked), build the rest",
    )
    _add_data_options(generate)

    data = commands.add_parser("data", help="inspect data")
    data_commands = data.add_subparsers(
        dest="data_command", required=True, metavar="COMMAND", parser_class=_Parser
    )
    inspect = data_commands.add_parser("inspect", help="summarise a stream or a sample-set file")
    inspect.add_argument(
        "target", metavar="SPEC|FILE|DIR", help="a stream spec, an .npz file or a shard folder"
    )
    _add_data_options(inspect)

    train = commands.add_parser("train", help="train a continual learner over a stream")
    train.add_argument("--stream", required=True, help="specs, comma-separated, or a .toml")
    _add_data_options(train)
    _add_train_options(train)
    add_config_options(train)

    divergence = commands.add_parser(
        "divergence", help="CKLD matrix and weighted CKLD between a stream's scenarios"
    )
    divergence.add_argument("--stream", required=True, help="specs, comma-separated, or a .toml")
    _add_data_options(divergence)
    _add_divergence_options(divergence, _default(DivergenceConfig, "min_cases"))

    run = commands.add_parser(
        "run", help="drive through a stream while the learner predicts and trains online"
    )
    run.add_argument("--stream", required=True, help="specs, comma-separated, or a .toml")
    _add_run_options(run)
    add_config_options(run)

    demo = commands.add_parser(
        "demo", help="the embedded demo: D-GSM online through merge, roundabout, intersection"
    )
    _add_run_options(demo, out_required=False)
    demo.set_defaults(**DEMO_DEFAULTS)

    stress = commands.add_parser(
        "stress", help="stress-test forgetting: stream perturbations x strategies, online"
    )
    stress.add_argument("--stream", required=True, help="specs, comma-separated, or a .toml")
    stress.add_argument(
        "--perturbations",
        default=",".join(PERTURBATIONS),
        help=f"comma-separated, of {', '.join(PERTURBATIONS)}",
    )
    stress.add_argument(
        "--strategies", default="vanilla,gsm,dgsm", help="strategies on each perturbation"
    )
    _add_run_options(stress)
    _add_executor_options(stress)
    stress.add_argument(
        "--no-cache",
        action="store_true",
        help="run every run again, even those a sweep with the same arguments finished",
    )
    add_config_options(stress)
    stress.set_defaults(rerun=_default(VizConfig, "mode"), seconds_per_scenario=30.0)

    experiment = commands.add_parser("experiment", help="the paper's experiments I, II, III")
    experiment.add_argument(
        "which", choices=("forgetting", "memory", "compare"), help="I, II or III"
    )
    experiment.add_argument("--stream", required=True, help="specs, comma-separated, or a .toml")
    experiment.add_argument(
        "--strategies",
        default="vanilla,joint,gsm,dgsm",
        help="compare: strategies side by side",
    )
    experiment.add_argument(
        "--memory-sizes", default="0,100,500,1000", help="memory: samples per past scenario"
    )
    _add_data_options(experiment)
    _add_train_options(experiment, strategy=False, resume=False)
    add_config_options(experiment)
    return parser


def _options(args: argparse.Namespace) -> dict[str, str]:
    """Source options from the command line (and the environment)."""
    root = args.interaction_root or os.environ.get("INTERACTION_ROOT", "")
    options = {"interaction_root": root} if root else {}
    timeout = getattr(args, "sim_timeout", _default(SumoConfig, "worker_timeout_s"))
    if timeout != _default(SumoConfig, "worker_timeout_s"):
        options[f"{SUMO_OPTION_PREFIX}worker_timeout_s"] = repr(timeout)
    if getattr(args, "rebuild", False):
        options[f"{SUMO_OPTION_PREFIX}rebuild"] = "1"
    return options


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
    return _built(stream_sample_set, args, _resolve_stream(args, text))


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
            defs = scenario_defs(name, _options(args))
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
    """Generate a stream's samples into one file, or a folder of shards, and summarise it."""
    if args.out.suffix != ".npz":
        return _generate_shards(args)
    if args.resume:
        raise CliError("--resume: only with a folder of shards as --out")
    samples = _samples_of(args, args.stream)
    samples.save(args.out)
    summary = summarise(samples) | {"out": str(args.out)}
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(summary)
        print(f"wrote {args.out}")
    return 0


def _shards_kept(args: argparse.Namespace, made: dict, items: list) -> dict[int, dict]:
    """The manifest entries of the shards already in ``--out`` that ``--resume`` keeps (index
    -> entry); a one-line CliError for a folder that cannot be continued."""
    out = args.out
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {shown(out)}: exists and is not a folder (a shard folder is meant)")
    if not out.is_dir() or not any(out.iterdir()):
        return {}
    if not shards.is_shard_folder(out):
        raise CliError(
            f"--out {shown(out)}: is not empty and holds no {shards.MANIFEST}; choose a new or "
            f"empty folder"
        )
    if not args.resume:
        raise CliError(
            f"--out {shown(out)}: holds shards already; pass --resume to continue them, or "
            f"choose a new folder"
        )
    manifest = shards.read_manifest(out)
    differs = shards.differences(manifest, made)
    if differs:
        raise CliError(
            f"--resume: {shown(out)} holds shards made with another {', '.join(differs)}; "
            f"choose a new folder"
        )
    return {
        entry["index"]: entry
        for entry in manifest["shards"]
        if entry["index"] < len(items)
        and [entry["spec"], entry["seed"]]
        == [str(items[entry["index"]][0]), items[entry["index"]][1]]
        and shards.intact(out, entry) is not None
    }


def _generate_shards(args: argparse.Namespace) -> int:
    """``generate --out DIR``: one shard per variant and a manifest (``scenarios.shards``)."""
    stream = _resolve_stream(args, args.stream)
    seeds = stream.seeds(args.seed)
    items = [(item.spec, seed) for item, seed in zip(stream.items, seeds, strict=True)]
    cfg, options = _window_config(args), _options(args)
    made = shards.header(args.stream, args.seed, args.endless or stream.endless, cfg, options)
    kept = _shards_kept(args, made, items)
    executor = _executor(args)
    entries = dict(kept)
    todo = [i for i in range(len(items)) if i not in kept]
    args.out.mkdir(parents=True, exist_ok=True)

    def arrived(position: int, data: bytes) -> None:
        index = todo[position]
        spec, seed = items[index]
        entry = shards.shard_entry(index, spec, seed, options, data)
        write_atomic(args.out / entry["file"], data)
        entries[index] = entry
        shards.write_manifest(args.out, made, entries, len(items))

    shards.write_manifest(args.out, made, entries, len(items))
    jobs = [sample_job(*items[i], cfg, options) for i in todo]
    names = [f"{shards.shard_file(i, items[i][0])} (seed {items[i][1]})" for i in todo]
    run_jobs(
        sample_set_bytes, jobs, names, executor, _log(args), arrived, _task_bar(args, "shards")
    )
    summary = {
        "out": str(args.out),
        "variants": len(items),
        "built": len(todo),
        "kept": len(kept),
        "samples": sum(entry["samples"] for entry in entries.values()),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        by_spec: dict[str, list[int]] = {}
        for entry in entries.values():
            counts = by_spec.setdefault(task_of(entry["spec"]), [0, 0])
            counts[0] += 1
            counts[1] += entry["samples"]
        for name, (count, samples) in sorted(by_spec.items()):
            print(f"  {name:<28} {count:>6} shards {samples:>10,} samples")
        print(
            f"{summary['variants']} shards ({summary['built']} built, {summary['kept']} kept "
            f"from before), {summary['samples']:,} samples"
        )
        print(f"wrote {args.out / shards.MANIFEST}")
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    """Summarise a sample-set file, a folder of shards or a stream."""
    target = Path(args.target)
    if shards.is_shard_folder(target):
        samples = SampleSet.concat(shards.load_shards(target))
    elif target.suffix == ".npz":
        samples = SampleSet.load(target)
    else:
        samples = _samples_of(args, args.target)
    summary = summarise(samples)
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(summary)
    return 0


def _check_stream(args: argparse.Namespace) -> None:
    """Refuse a bad ``--stream`` (one line) before a command claims its output folder."""
    if not shards.is_shard_folder(Path(args.stream)):
        _resolve_stream(args, args.stream)


def _stream_parts(args: argparse.Namespace) -> list[SampleSet]:
    """One SampleSet per item of the ``--stream`` the command line names: a stream, or a
    folder of shards (``generate --out DIR``), one part per shard."""
    if shards.is_shard_folder(Path(args.stream)):
        return shards.load_shards(Path(args.stream))
    return _parts_of(args, _resolve_stream(args, args.stream))


def _parts_of(args: argparse.Namespace, stream: Stream) -> list[SampleSet]:
    """One SampleSet per item of ``stream``, through the cache unless --no-cache."""
    return _built(stream_samples, args, stream)


def _built(build, args: argparse.Namespace, stream: Stream):
    """``build`` (stream_samples or stream_sample_set) of ``stream`` with the command line's
    seed, windows, source options, progress bars, cache flags and workers."""
    executor = _executor(args)
    return build(
        stream,
        args.seed,
        _window_config(args),
        _options(args),
        progress_factory(args.quiet),
        use_cache=not args.no_cache,
        rebuild=args.rebuild,
        build_many=sample_set_builder(executor, _log(args)),
    )


def _train_config(
    args: argparse.Namespace, strategy: str, epochs: int | None = None
) -> TrainConfig:
    """The learner's config from the command line."""
    if not args.lr > 0:
        raise CliError(f"--lr {args.lr}: must be positive")
    predictor_class(args.predictor)  # a user's class that does not import fails here, early
    cfg = TrainConfig(
        compile=args.compile,
        precision=args.precision,
        strategy=strategy,
        predictor=args.predictor,
        model=args.model,
        epochs=epochs or args.epochs,
        batch_size=args.batch_size,
        learning_rate=args.lr,
        memory=args.memory,
        memory_cl=args.memory_cl,
        seed=args.seed,
        device=args.device,
        solver=args.solver,
        optimizer=args.optimizer,
        clip_norm=args.clip_norm,
        divergence=_divergence_config(args),
        init_from=str(args.init_from) if args.init_from else None,
    )
    return cfg


def _divergence_config(args: argparse.Namespace) -> DivergenceConfig:
    """The divergence measure of ``--min-cases``, ``--mdn-epochs``, ``--divergence-repeats`` and
    ``--mc-draws``."""
    if args.min_cases < 0:
        raise CliError(f"--min-cases {args.min_cases}: must be at least 0")
    return DivergenceConfig(
        min_cases=args.min_cases,
        epochs=args.mdn_epochs,
        repeats=args.divergence_repeats,
        n_mc=args.mc_draws,
    )


def _check_init_from(cfg: TrainConfig, obs_frames: int, fut_frames: int) -> None:
    """Refuse a bad ``--init-from`` before anything is written to --out: load its weights into
    a throwaway model of the run's variant and shapes (the global RNG is left untouched)."""
    if cfg.init_from is None:
        return
    with torch.random.fork_rng(devices=[]):
        model = SocialSTGCNN(
            ModelConfig(obs_frames=obs_frames, fut_frames=fut_frames, variant=cfg.model)
        )
    load_model_weights(cfg.init_from, model)


def _log(args: argparse.Namespace):
    """A logger printing progress lines on stderr unless --quiet."""
    return (
        (lambda message: None)
        if args.quiet
        else (lambda message: print(message, file=sys.stderr, flush=True))
    )


def _epoch_bars(args: argparse.Namespace):
    """Epoch progress bars for the learner: label -> (epoch, epochs, val_loss) callback."""
    factory = progress_factory(args.quiet)

    def make(label: str):
        bar = factory(f"  training {label}")
        return lambda done, total, loss: bar(done, total)

    return make


def cmd_train(args: argparse.Namespace) -> int:
    """Train one strategy over the stream and write metrics.json and report.md."""
    cfg = _train_config(args, args.strategy)
    _check_init_from(cfg, args.obs_frames, args.fut_frames)
    _check_stream(args)
    with claim_output(args.out, overwrite=args.overwrite, resume=args.resume):
        scenarios = learner_stream(_stream_parts(args), args.device)
        metrics = train_stream(
            scenarios,
            cfg,
            args.out,
            resume=args.resume,
            log=_log(args),
            epoch_progress=_epoch_bars(args),
            extra={"stream": args.stream, "windows": _window_config(args).as_dict()},
        )
    print(report.summary_table(metrics))
    print(f"wrote {args.out / 'metrics.json'} and {args.out / 'report.md'}")
    return 0


def cmd_divergence(args: argparse.Namespace) -> int:
    """Print the CKLD matrix and weighted CKLD between the stream's scenarios."""
    scenarios = learner_stream(_stream_parts(args))
    first = scenarios[0].train
    cfg = _divergence_config(args).for_windows(first.obs_frames, first.fut_frames)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", DivergenceWarning)
        measured = divergence_between(scenarios, cfg, args.seed, _log(args))
    measured["warnings"] = sorted({str(w.message) for w in caught})
    if args.json:
        print(json.dumps(measured))
        return 0
    names = measured["scenarios"]
    share = f"{measured['interval']:.0%}"
    for title, key in (
        ("CKLD(p_row || p_col), nats", "ckld"),
        ("weighted CKLD (row current), nats", "weighted_ckld"),
    ):
        rows = [
            [
                name,
                *(
                    "-" if i == j else report.DEFAULT_STYLE.nats_interval(value, span)
                    for j, (value, span) in enumerate(zip(row, spans, strict=True))
                ),
            ]
            for i, (name, row, spans) in enumerate(
                zip(names, measured[key], measured[f"{key}_interval"], strict=True)
            )
        ]
        print(f"{title}: mean ({share} interval) over {measured['repeats']} MDN repeats")
        print(report.format_table(["", *names], rows))
        print()
    fits = [
        [name, str(cases), f"{nll:.2f}", "yes" if ok else "NO"]
        for name, cases, nll, ok in zip(
            names, measured["cases"], measured["heldout_nll"], measured["converged"], strict=True
        )
    ]
    print(report.format_table(["scenario", "cases", "MDN held-out NLL (nats)", "converged"], fits))
    print(
        f"Monte-Carlo: {args.mc_draws} draws per condition; the weighted CKLDs move by at most "
        f"{measured['mc_change']:.1%} between half and all of them"
        + ("" if measured["mc_converged"] else " (not converged: raise --mc-draws)")
    )
    for message in measured["warnings"]:
        print(f"warning: {message}")
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    """Run one of the paper's experiments on the stream."""
    cfg = _train_config(args, "dgsm")
    _check_init_from(cfg, args.obs_frames, args.fut_frames)
    if args.which == "memory":
        sizes = _int_list(args.memory_sizes, "--memory-sizes")
    elif args.which == "compare":
        names = [n.strip() for n in args.strategies.split(",") if n.strip()]
        for name in names:
            make_strategy(name)
    log = _log(args)
    executor = _executor(args)
    _check_stream(args)
    with _sweep_folder(args):
        scenarios = learner_stream(_stream_parts(args), args.device)
        if args.which == "forgetting":
            sweep = forgetting_sweep(scenarios, cfg, log)
        elif args.which == "memory":
            sweep = memory_sweep(scenarios, cfg, sizes)
        else:
            sweep = compare_sweep(scenarios, cfg, names)
        _check_continued(args, sweep)
        try:
            path = run_experiment(
                args.which, sweep, args.out, executor, log, _task_bar(args, "runs")
            )
        except KeyboardInterrupt:
            return report_stop()
    print(f"wrote {path}")
    return 0


def _online_configs(args: argparse.Namespace) -> tuple[LoopConfig, TrainConfig, OnlineConfig]:
    """The loop, learner and online configs of ``run``, ``demo`` and ``stress``."""
    loop_cfg = LoopConfig(
        perception_radius=args.perception_radius,
        train_every=args.train_every,
        updates_per_tick=args.updates_per_tick,
        train_agents=args.train_agents,
        cv_gate=args.cv_gate,
        gate_agents=args.gate_agents,
        eval_every=args.eval_every,
        seconds_per_scenario=args.seconds_per_scenario,
        duration=args.duration,
    )
    train_cfg = _train_config(args, args.strategy, epochs=1)
    _check_init_from(train_cfg, loop_cfg.obs_frames, loop_cfg.fut_frames)
    online_cfg = OnlineConfig(
        batch_size=args.batch_size,
        warmup_windows=args.warmup_windows,
        reallocate_every=args.reallocate_every,
        divergence_delay=args.divergence_delay,
    )
    torch.set_num_threads(args.threads)
    return loop_cfg, train_cfg, online_cfg


def _warn(message: str) -> None:
    print(f"simloop: warning: {message}", file=sys.stderr)


def _online_run(args: argparse.Namespace, stream_text: str) -> int:
    """Run the online loop over a stream and write metrics, report and recording."""
    stream = parse_stream(stream_text, _options(args))
    mode = args.endless or stream.endless
    variants = stream.variants(args.seed, args.endless)
    if mode and args.duration is None:
        _warn("endless stream without --duration: stop it with Ctrl-C")
    loop_cfg, train_cfg, online_cfg = _online_configs(args)
    viz_cfg = _viz_config(args, stream_text)
    with claim_output(args.out, overwrite=args.overwrite):
        metrics, sink = run_online(
            variants,
            loop_cfg,
            train_cfg,
            online_cfg,
            viz_cfg,
            _options(args),
            _log(args),
            stream_text,
            _warn,
        )
    print(report.online_summary(metrics))
    print(f"wrote {args.out / 'metrics.json'}, {args.out / 'report.md'}")
    if sink.path is not None:
        print(f"open the recording with: {Path(sys.executable).parent / 'rerun'} {sink.path}")
    if viz_cfg.keep_serving and sink.viewer_url:
        with contextlib.suppress(KeyboardInterrupt):  # a Ctrl-C right after the line, too
            print(f"serving {sink.viewer_url} until Ctrl-C", flush=True)
            sink.serve_until_interrupted()
    if metrics["interrupted"]:
        return report_stop()
    return 0


def _viz_config(args: argparse.Namespace, stream_text: str) -> VizConfig:
    """The Rerun settings of an online run; one line (CliError) on a taken serve port, before
    anything is written. Prints the live viewer's URL in serve mode."""
    if args.keep_serving and args.rerun != "serve":
        raise CliError("--keep-serving: only with --rerun serve")
    viz_cfg = VizConfig(
        mode=args.rerun,
        out_dir=args.out,
        connect_url=args.connect_url,
        grpc_port=args.rerun_port,
        web_port=args.rerun_web_port,
        bind=args.rerun_bind,
        keep_serving=args.keep_serving,
        seed=args.seed,
        recording_name=stream_text,
    )
    taken = taken_ports(viz_cfg)
    if taken:
        raise CliError(f"{taken[0]} (another viewer or run?); choose another port")
    if viz_cfg.mode == "serve":
        print(f"watch the run live at {viewer_url(viz_cfg)}", flush=True)
    return viz_cfg


def cmd_stress(args: argparse.Namespace) -> int:
    """``simloop stress``: perturbations of the stream, each with several strategies."""
    strategies = [n.strip() for n in args.strategies.split(",") if n.strip()]
    for name in strategies:
        make_strategy(name)
    perturbations = [n.strip() for n in args.perturbations.split(",") if n.strip()]
    stream = parse_stream(args.stream, _options(args))
    loop_cfg, train_cfg, online_cfg = _online_configs(args)
    executor = _executor(args)
    log = _log(args)
    with _sweep_folder(args):
        sweep = stress_sweep(
            stream,
            perturbations,
            strategies,
            args.seed,
            loop_cfg,
            train_cfg,
            online_cfg,
            _options(args),
            args.rerun,
            args.threads,
            log,
        )
        _check_continued(args, sweep)
        try:
            path = run_stress(
                sweep,
                args.out,
                executor,
                args.rerun,
                not args.no_cache,
                log,
                _task_bar(args, "runs"),
            )
        except KeyboardInterrupt:
            return report_stop()
    print(f"wrote {path} and {args.out / 'stress.json'}")
    return 0


@contextlib.contextmanager
def _sweep_folder(args: argparse.Namespace) -> Iterator[None]:
    """``--out`` claimed for a sweep (``stress``, ``experiment``): a folder holding an earlier
    sweep is taken as it is (no --overwrite), to be continued if it holds the same sweep
    (``_check_continued``, once the sweep is known)."""
    earlier = not args.overwrite and (args.out / SWEEP_FILE).exists()
    with claim_output(args.out, overwrite=args.overwrite, resume=earlier or None):
        yield


def _check_continued(args: argparse.Namespace, sweep: Sweep) -> None:
    """A one-line CliError when ``--out`` holds another sweep than ``sweep`` (without
    --overwrite); the folder is left as it was."""
    if not args.overwrite and (args.out / SWEEP_FILE).exists() and not sweep.held_by(args.out):
        raise CliError(
            f"--out {shown(args.out)}: holds an earlier run of other options; pass --overwrite "
            f"to replace it or choose another folder"
        )


def _task_bar(args: argparse.Namespace, label: str) -> ProgressBar:
    """The progress bar over a command's jobs (on a terminal, without --quiet)."""
    return progress_factory(args.quiet)(label)


def cmd_run(args: argparse.Namespace) -> int:
    """``simloop run``: the online loop over the given stream."""
    return _online_run(args, args.stream)


def cmd_demo(args: argparse.Namespace) -> int:
    """``simloop demo``: the online loop over the embedded demo stream (its pretrained weights
    are the Social-STGCNN's: another predictor starts without them)."""
    if args.predictor != TrainConfig.predictor and args.init_from == demo_spec.PRETRAINED:
        args.init_from = None
    if args.init_from == demo_spec.PRETRAINED and not args.quiet:
        print(
            f"starting from {args.init_from}: cv-residual weights pretrained offline on other "
            f"variants of the demo's scenarios (stream seed {demo_spec.PRETRAIN_SEED}; "
            f"`make pretrained` rebuilds it); --init-from none starts from constant velocity",
            file=sys.stderr,
        )
    return _online_run(args, demo_spec.STREAM)


def _int_list(text: str, option: str) -> list[int]:
    """Comma-separated non-negative integers of an option."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise CliError(f"{option} {text!r}: want comma-separated integers") from None
    if not values or min(values) < 0:
        raise CliError(f"{option} {text!r}: want non-negative integers")
    return values


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: run one command; bad input gives one line on stderr and exit status 2. A
    reader that closes stdout early (``simloop scenarios --json | head -1``) ends the command
    quietly with status 141, as a shell reports a process that SIGPIPE ended."""
    try:
        try:
            with warnings.catch_warnings():
                warnings.showwarning = _one_line_warning
                return _dispatch(argv)
        finally:
            sys.stdout.flush()
    except BrokenPipeError:
        # What stdout still buffers goes to devnull: the flush at exit would fail again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except KeyboardInterrupt:
        return report_stop()


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """How a warning shows while a command runs: ``simloop: warning: MESSAGE``, one line."""
    _warn(str(message))


def _dispatch(argv: Sequence[str] | None) -> int:
    """Parse the command line (with its ``--config`` file) and run its command."""
    parser = build_parser()
    try:
        argv = expand_config(parser, sys.argv[1:] if argv is None else argv)
    except SimloopError as exc:
        print(f"simloop: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(os_error_line(exc, {}), file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    if getattr(args, "dump_config", False):
        print(dump_config(parser, args))
        return 0
    handlers = {
        "scenarios": cmd_scenarios,
        "generate": cmd_generate,
        "data": cmd_inspect,
        "train": cmd_train,
        "divergence": cmd_divergence,
        "experiment": cmd_experiment,
        "run": cmd_run,
        "demo": cmd_demo,
        "stress": cmd_stress,
    }
    return reported(lambda: handlers[args.command](args), getattr(args, "out", None))


def reported(work: Callable[[], int], out: Path | None = None, program: str = "simloop") -> int:
    """``work()``'s exit status, or that of the error that ended it, with its one line on
    stderr (``PROGRAM: error: ...``): 1 for a simulator that keeps failing, 2 for bad input and
    for a file-system fault (named as the output ``out``, the cache or a file). A broken pipe
    and a stop signal are left to the caller. The commands and the benchmarks (``python -m
    bench``) report alike."""
    try:
        return work()
    except SimulatorError as exc:  # not bad input: the simulator itself keeps failing
        print(f"{program}: error: {exc}", file=sys.stderr)
        return 1
    except (ScenarioError, DgsmError, SimloopError, CliError) as exc:
        print(f"{program}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        raise
    except OSError as exc:
        roles = {"output": out, "cache": cache_folder()}
        print(os_error_line(exc, roles, program), file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
