"""The Python API: what the ``simloop`` command does, callable from a script or a notebook.

::

    import simloop

    stream = simloop.stream("highway:merge,sumo:roundabout")
    samples = simloop.generate(stream, samples=2000, seed=0)       # a SampleSet
    offline = simloop.train(stream, strategy="dgsm", samples=2000)  # simloop.Results
    online = simloop.run(stream, strategy="dgsm", seconds_per_scenario=60)
    baseline = simloop.run(stream, predictor="cv")                 # constant velocity
    print(offline["ade"], online["online"], online.to_json()[:80])

Each call takes the command's defaults from the same config dataclasses (``WindowConfig``,
``TrainConfig``, ``LoopConfig``, ``OnlineConfig``, ``VizConfig``), writes what the command
writes into ``out`` (claimed as the command claims ``--out``; a temporary folder, removed
afterwards, when ``out`` is None) and returns the content of its ``metrics.json``. SUMO
scenarios work in a script without an ``if __name__ == "__main__":`` guard. Errors are the
command's one-line exceptions (``ScenarioError``, ``DgsmError``, ``SimloopError``).
"""

from __future__ import annotations

import contextlib
import json
import tempfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from dgsm.online import ONLINE_TRAINING, OnlineConfig
from dgsm.predictor import Predictor, PredictorSetup, checked_predictor
from dgsm.trainer import TrainConfig
from scenarios.samples import SampleSet
from scenarios.stream import Stream, parse_stream, stream_sample_set, stream_samples
from scenarios.windows import WindowConfig
from simloop.errors import SimloopError
from simloop.executor import ExecutorConfig, sample_set_builder
from simloop.learn import learner_stream, train_stream
from simloop.loop import LoopConfig, run_online
from simloop.outfolder import claim_output
from simloop.viz import VizConfig


@dataclass(frozen=True)
class Results(Mapping):
    """What a run measured: the content of its ``metrics.json`` (read it like a dict), and the
    folder it wrote (None when it was a temporary one, gone by now)."""

    metrics: Mapping[str, Any]
    out: Path | None

    def __getitem__(self, key: str) -> Any:
        return self.metrics[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.metrics)

    def __len__(self) -> int:
        return len(self.metrics)

    def to_json(self) -> str:
        """The metrics as the JSON text ``metrics.json`` holds."""
        return json.dumps(self.metrics, indent=2)


def stream(spec_or_toml: str | Path, options: Mapping[str, str] | None = None) -> Stream:
    """A stream from specs, comma-separated (``"highway:merge,sumo:roundabout?flow=900"``), or
    a stream TOML file; ``options`` are source options (``{"interaction_root": ...}``)."""
    return parse_stream(str(spec_or_toml), options)


def _stream_of(value: Stream | str | Path) -> Stream:
    return value if isinstance(value, Stream) else stream(value)


def _split(settings: Mapping[str, Any], *configs: type) -> list[dict[str, Any]]:
    """``settings`` split by the config dataclass each names a field of; SimloopError naming the
    first that is a field of none of them."""
    parts: list[dict[str, Any]] = [{} for _ in configs]
    for key, value in settings.items():
        owner = next((i for i, c in enumerate(configs) if key in {f.name for f in fields(c)}), None)
        if owner is None:
            names = ", ".join(c.__name__ for c in configs)
            raise SimloopError(f"unknown setting {key!r}: not a field of {names}")
        parts[owner][key] = value
    return parts


def generate(
    stream_or_specs: Stream | str | Path,
    samples: int = WindowConfig.samples_per_scenario,
    seed: int = TrainConfig.seed,
    options: Mapping[str, str] | None = None,
    use_cache: bool = True,
    workers: int | None = ExecutorConfig.workers,
    **window: Any,
) -> SampleSet:
    """The stream's scene windows, ``samples`` per scenario, as one SampleSet (through the
    cache unless ``use_cache`` is False), built on ``workers`` processes (None: the machine's
    cores, as the command); ``window``: further ``WindowConfig`` fields."""
    (window_settings,) = _split(window, WindowConfig)
    cfg = WindowConfig(samples_per_scenario=samples, **window_settings)
    build_many = sample_set_builder(ExecutorConfig(workers))
    return stream_sample_set(
        _stream_of(stream_or_specs), seed, cfg, options, use_cache=use_cache, build_many=build_many
    )


def _class_name(cls: type) -> str:
    """The ``module:Class`` name a config records for a user's class."""
    return f"{cls.__module__}:{cls.__qualname__}"


def _strategy_name(strategy: str | type) -> str:
    """A strategy's name: as given, or that of the Strategy subclass given itself."""
    return strategy if isinstance(strategy, str) else _class_name(strategy)


def train(
    stream_or_specs: Stream | str | Path,
    strategy: str | type = TrainConfig.strategy,
    predictor: str | type = TrainConfig.predictor,
    samples: int = WindowConfig.samples_per_scenario,
    seed: int = TrainConfig.seed,
    out: Path | None = None,
    options: Mapping[str, str] | None = None,
    workers: int | None = ExecutorConfig.workers,
    **settings: Any,
) -> Results:
    """``simloop train``: the strategy over the stream's scenarios one after another; the
    results of ``metrics.json``. ``predictor``: a name or a predictor class (see ``run``);
    ``workers``: processes building the sample sets (see ``generate``).
    ``settings``: ``TrainConfig`` and ``WindowConfig`` fields
    (``epochs=3``, ``model="cv-residual"``, ``stride=5``)."""
    train_settings, window_settings = _split(settings, TrainConfig, WindowConfig)
    cfg = TrainConfig(
        strategy=_strategy_name(strategy),
        predictor=predictor if isinstance(predictor, str) else _class_name(predictor),
        seed=seed,
        **train_settings,
    )
    window = WindowConfig(samples_per_scenario=samples, **window_settings)
    built = sample_set_builder(ExecutorConfig(workers))
    parts = stream_samples(_stream_of(stream_or_specs), seed, window, options, build_many=built)
    scenarios = learner_stream(parts, cfg.device)
    with _folder(out) as folder:
        metrics = train_stream(scenarios, cfg, folder)
    return Results(metrics, out)


def run(
    stream_or_specs: Stream | str | Path,
    strategy: str | type = ONLINE_TRAINING.strategy,
    predictor: str | type | Predictor = TrainConfig.predictor,
    seed: int = ONLINE_TRAINING.seed,
    rerun: str = "off",
    out: Path | None = None,
    options: Mapping[str, str] | None = None,
    **settings: Any,
) -> Results:
    """``simloop run``: drive through the stream's scenarios, predicting and learning online;
    the results of ``metrics.json``. ``predictor``: a name (``"social-stgcnn"``, ``"cv"``,
    ``"package.module:Class"``), a predictor class (made as ``Class(PredictorSetup)``) or a
    predictor object (``dgsm.predictor``). ``rerun``: a ``VizConfig.mode`` (``"save"`` writes
    ``out/recording.rrd``). ``settings``: ``LoopConfig``, ``OnlineConfig`` and ``TrainConfig``
    fields (``seconds_per_scenario=60``, ``batch_size=32``, ``model="paper"``)."""
    parsed = _stream_of(stream_or_specs)
    loop_settings, online_settings, train_settings = _split(
        settings, LoopConfig, OnlineConfig, TrainConfig
    )
    loop_cfg = LoopConfig(**loop_settings)
    made = None
    if not isinstance(predictor, str):
        if isinstance(predictor, type):
            settings = replace(ONLINE_TRAINING, seed=seed, **train_settings)
            frames = (loop_cfg.obs_frames, loop_cfg.fut_frames)
            predictor = predictor(PredictorSetup(*frames, seed, settings.device, settings))
        made = checked_predictor(predictor, type(predictor).__name__)
        predictor = _class_name(type(made))
    train_cfg = replace(
        ONLINE_TRAINING,
        strategy=_strategy_name(strategy),
        predictor=predictor,
        seed=seed,
        **train_settings,
    )
    online_cfg = OnlineConfig(**online_settings)
    variants = parsed.variants(seed)
    with _folder(out) as folder:
        viz_cfg = VizConfig(mode=rerun, out_dir=folder, seed=seed)
        metrics, _ = run_online(
            variants, loop_cfg, train_cfg, online_cfg, viz_cfg, options, predictor=made
        )
    return Results(metrics, out)


@contextlib.contextmanager
def _folder(out: Path | None) -> Iterator[Path]:
    """``out``, claimed as the command claims its ``--out`` (an earlier run there is refused),
    or a temporary folder removed at the end of the block."""
    if out is None:
        with tempfile.TemporaryDirectory(prefix="simloop-") as scratch:
            yield Path(scratch)
        return
    with claim_output(Path(out)):
        yield Path(out)
