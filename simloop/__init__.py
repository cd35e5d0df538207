"""simloop: a simulation-in-the-loop testbed for continual trajectory prediction.

The Python API (``simloop.api``; names load on first use, so ``import simloop`` stays light):

- ``simloop.stream(specs_or_toml)``: a stream of scenarios;
- ``simloop.generate(stream, samples=..., seed=...)``: its scene windows, a ``SampleSet``;
- ``simloop.train(stream, strategy=..., **settings)``: ``simloop train``, as ``Results``;
- ``simloop.run(stream, predictor=..., strategy=..., rerun=..., **settings)``: ``simloop run``,
  as ``Results``; ``predictor`` a name (``"cv"``) or your own ``Predictor`` (``predict`` and
  ``update``: ``dgsm.predictor``), ``strategy`` a name or ``package.module:Class``;
- ``simloop.TorchDataset`` and ``simloop.collate``: a SampleSet for a torch ``DataLoader``.
"""

import importlib
import importlib.metadata
import tomllib
from pathlib import Path

__all__ = [
    "Constraints",
    "Prediction",
    "Predictor",
    "PredictorSetup",
    "Results",
    "TorchDataset",
    "__version__",
    "collate",
    "generate",
    "package_version",
    "run",
    "stream",
    "train",
]
_LAZY = {
    "Results": "simloop.api",
    "generate": "simloop.api",
    "run": "simloop.api",
    "stream": "simloop.api",
    "train": "simloop.api",
    "TorchDataset": "simloop.data",
    "collate": "simloop.data",
    "Constraints": "dgsm.predictor",
    "Prediction": "dgsm.model",
    "Predictor": "dgsm.predictor",
    "PredictorSetup": "dgsm.predictor",
}


def package_version() -> str:
    """The installed package's version, else the one in the source tree's pyproject.toml."""
    try:
        return importlib.metadata.version("simloop")
    except importlib.metadata.PackageNotFoundError:
        pyproject = Path(__file__).resolve().parents[1] / "pyproject.toml"
        try:
            with pyproject.open("rb") as file:
                return tomllib.load(file)["project"]["version"]
        except (OSError, KeyError, tomllib.TOMLDecodeError):
            return "unknown"


def __getattr__(name: str):
    if name == "__version__":
        return package_version()
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'simloop' has no attribute {name!r}")
