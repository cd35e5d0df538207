"""Scenario repository (paper, Sec. III-A): bounded storage of past scenarios' data.

With a storage limit of M samples, after c scenarios each keeps ``m_i = M // c`` training
samples (all of them if it has fewer). Each scenario's rows are kept in a seeded random order
and it keeps a prefix of that order, so shrinking is truncation: what a scenario keeps after
a new scenario arrives is a subset of what it kept before, and ``memory(r, m)`` (the first m
rows) is a seeded uniform subset of it. Divergence cases (condition/future arrays, see
dgsm.divergence) are kept the same way under their own limit ``total_cases``.

A recurring scenario (a name already stored) merges into its slot rather than taking a new
one, so c counts distinct scenarios: its kept rows and the new rows form one pool, put in a
seeded random interleaving that keeps the old rows in their order (the old rows it keeps
afterwards are still a prefix of its old order, hence a subset of what it kept), then
truncated to ``M // c``; every row of the pool is equally likely to be kept.

Data are array trees: a mapping of names to numpy arrays that share the leading (row)
dimension, so any data layout can be stored. ``state_dict`` gives plain numpy arrays (no
pickling needed: ``np.savez(path, **repo.state_dict())`` and
``ScenarioRepository.from_state_dict(np.load(path))`` round-trip).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from dgsm.errors import DgsmError

ArrayTree = Mapping[str, np.ndarray]
KINDS = ("samples", "cases")
_KIND_CODE = {"samples": 0, "cases": 1}


@dataclass
class _Store:
    """Rows of one kind kept for one scenario, in keep order, with where each row came from."""

    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    origin: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))

    def __len__(self) -> int:
        return len(self.origin)

    def truncate(self, keep: int) -> None:
        self.arrays = {key: values[:keep] for key, values in self.arrays.items()}
        self.origin = self.origin[:keep]


@dataclass
class _Slot:
    name: str
    visits: int = 0
    stores: dict[str, _Store] = field(default_factory=lambda: {kind: _Store() for kind in KINDS})


def _rows_of(tree: ArrayTree, what: str) -> int:
    """Number of rows shared by every array of ``tree``; DgsmError naming the odd one out."""
    if not tree:
        raise DgsmError(f"{what}: no arrays given")
    counts = {}
    for key, values in tree.items():
        if not isinstance(key, str) or not key or "/" in key:
            raise DgsmError(f"{what}: array name {key!r} must be a non-empty string without '/'")
        if np.ndim(values) < 1:
            raise DgsmError(f"{what}[{key!r}]: need an array with a leading row dimension")
        counts[key] = len(values)
    if len(set(counts.values())) != 1:
        raise DgsmError(f"{what}: arrays have different row counts {counts}")
    return next(iter(counts.values()))


class ScenarioRepository:
    """Training samples and divergence cases of every scenario seen, within fixed limits."""

    def __init__(self, total_samples: int, seed: int, total_cases: int | None = None) -> None:
        for label, value in (("total_samples", total_samples), ("total_cases", total_cases)):
            if value is not None and (int(value) != value or value < 1):
                raise DgsmError(f"ScenarioRepository: {label}={value} must be an integer >= 1")
        self.total_samples = int(total_samples)
        self.total_cases = int(total_samples if total_cases is None else total_cases)
        self.seed = int(seed)
        self._slots: list[_Slot] = []

    def __len__(self) -> int:
        return len(self._slots)

    @property
    def names(self) -> list[str]:
        """Scenario names in order of first arrival."""
        return [slot.name for slot in self._slots]

    def capacity(self, kind: str = "samples") -> int:
        """Rows each scenario may keep now: ``M // c`` (or the cases limit // c)."""
        if kind not in KINDS:
            raise DgsmError(f"repository: kind {kind!r} not one of {', '.join(KINDS)}")
        total = self.total_samples if kind == "samples" else self.total_cases
        return total // max(len(self._slots), 1)

    def index(self, scenario: str | int) -> int:
        """Slot number of ``scenario`` (a name, or a slot number checked against the range)."""
        if isinstance(scenario, str):
            names = self.names
            if scenario not in names:
                raise DgsmError(
                    f"repository: unknown scenario {scenario!r}; stored: {', '.join(names)}"
                )
            return names.index(scenario)
        if not 0 <= int(scenario) < len(self._slots):
            raise DgsmError(f"repository: scenario index {scenario} outside 0..{len(self) - 1}")
        return int(scenario)

    def add(self, name: str, samples: ArrayTree, cases: ArrayTree | None = None) -> int:
        """Store a scenario's training samples (and divergence cases); returns its slot number."""
        if not isinstance(name, str) or not name:
            raise DgsmError(f"repository.add: scenario name {name!r} must be a non-empty string")
        slot_number = self.names.index(name) if name in self.names else len(self._slots)
        slot = self._slots[slot_number] if slot_number < len(self._slots) else _Slot(name)
        given = {"samples": samples} if cases is None else {"samples": samples, "cases": cases}
        trees = {}
        for kind, tree in given.items():
            where = f"repository.add({name!r}) {kind}"
            _rows_of(tree, where)
            trees[kind] = {key: np.asarray(values) for key, values in tree.items()}
            stored = slot.stores[kind].arrays
            if stored and (
                set(trees[kind]) != set(stored)
                or any(v.shape[1:] != stored[k].shape[1:] for k, v in trees[kind].items())
                or any(v.dtype != stored[k].dtype for k, v in trees[kind].items())
            ):
                raise DgsmError(
                    f"{where}: arrays differ in names, shapes or dtypes from the ones stored "
                    f"for this scenario"
                )
        if slot_number == len(self._slots):
            self._slots.append(slot)
        for kind, tree in trees.items():
            self._merge(slot_number, slot, kind, tree)
        slot.visits += 1
        for each in self._slots:
            for kind in KINDS:
                each.stores[kind].truncate(self.capacity(kind))
        return slot_number

    def _merge(self, slot_number: int, slot: _Slot, kind: str, new: dict[str, np.ndarray]) -> None:
        """Interleave the new rows (seeded order) with the slot's kept rows (in kept order)."""
        store = slot.stores[kind]
        n = len(next(iter(new.values())))
        kept = len(store)
        rng = np.random.default_rng([self.seed, slot_number, slot.visits, _KIND_CODE[kind]])
        is_old = np.zeros(kept + n, dtype=bool)
        is_old[rng.choice(kept + n, size=kept, replace=False)] = True
        position = np.empty(kept + n, dtype=np.int64)
        position[is_old] = np.arange(kept)
        position[~is_old] = kept + rng.permutation(n)
        origin_new = np.stack([np.full(n, slot.visits), np.arange(n)], axis=1)
        store.origin = np.concatenate([store.origin, origin_new])[position]
        store.arrays = {
            key: (np.concatenate([store.arrays[key], values]) if kept else values)[position]
            for key, values in new.items()
        }

    def kept(self, scenario: str | int, kind: str = "samples") -> int:
        """Number of rows of ``kind`` (samples or cases) kept for ``scenario``."""
        return len(self._store(scenario, kind))

    def _store(self, scenario: str | int, kind: str) -> _Store:
        if kind not in KINDS:
            raise DgsmError(f"repository: kind {kind!r} not one of {', '.join(KINDS)}")
        return self._slots[self.index(scenario)].stores[kind]

    def memory(self, scenario: str | int, m: int) -> dict[str, np.ndarray]:
        """``m`` seeded training samples of ``scenario`` (copies; the same m rows every call)."""
        store = self._store(scenario, "samples")
        if int(m) != m or not 0 <= m <= len(store):
            raise DgsmError(
                f"repository.memory: m={m} for scenario {self._slots[self.index(scenario)].name!r} "
                f"must be an integer in 0..{len(store)} (samples kept)"
            )
        return {key: values[: int(m)].copy() for key, values in store.arrays.items()}

    def samples(self, scenario: str | int) -> dict[str, np.ndarray]:
        """All training samples kept for ``scenario`` (copies, in keep order)."""
        return self.memory(scenario, self.kept(scenario))

    def cases(self, scenario: str | int) -> dict[str, np.ndarray]:
        """All divergence cases kept for ``scenario`` (copies, in keep order)."""
        store = self._store(scenario, "cases")
        return {key: values.copy() for key, values in store.arrays.items()}

    def origin(self, scenario: str | int, kind: str = "samples") -> np.ndarray:
        """Where each kept row came from: [n, 2] int64 (visit number, row in that add call)."""
        return self._store(scenario, kind).origin.copy()

    def state_dict(self) -> dict[str, np.ndarray]:
        """The whole repository as named numpy arrays (checkpointable without pickling)."""
        state = {
            "total_samples": np.array(self.total_samples),
            "total_cases": np.array(self.total_cases),
            "seed": np.array(self.seed),
            "names": np.array(self.names, dtype=str),
        }
        for number, slot in enumerate(self._slots):
            state[f"slot{number}/visits"] = np.array(slot.visits)
            for kind, store in slot.stores.items():
                state[f"slot{number}/{kind}/origin"] = store.origin
                for key, values in store.arrays.items():
                    state[f"slot{number}/{kind}/arrays/{key}"] = values
        return state

    @classmethod
    def from_state_dict(cls, state: Mapping[str, np.ndarray]) -> ScenarioRepository:
        """A repository rebuilt from ``state_dict()`` output (or an ``np.load`` of it)."""
        try:
            repo = cls(int(state["total_samples"]), int(state["seed"]), int(state["total_cases"]))
            for number, name in enumerate(np.asarray(state["names"]).reshape(-1).tolist()):
                slot = _Slot(str(name), visits=int(state[f"slot{number}/visits"]))
                for kind in KINDS:
                    prefix = f"slot{number}/{kind}/arrays/"
                    slot.stores[kind] = _Store(
                        arrays={
                            key[len(prefix) :]: np.asarray(state[key])
                            for key in state
                            if key.startswith(prefix)
                        },
                        origin=np.asarray(state[f"slot{number}/{kind}/origin"], dtype=np.int64),
                    )
                repo._slots.append(slot)
        except KeyError as missing:
            raise DgsmError(f"repository state: missing entry {missing}") from None
        return repo
