"""Per-agent Rerun entities of many ticks, sent as one Arrow record batch.

Rerun's ``log`` costs about 0.4 ms a call on this machine, so one call per agent and entity
kind per tick (six kinds, 16 agents) would cost ~40 ms a tick. ``AgentColumns`` instead holds
the ticks since its last ``take`` and turns them into one ``pyarrow.RecordBatch`` whose rows
are ticks and whose columns are (entity, component) pairs, for ``rerun.send_record_batch``
(one call, one chunk per entity). A cell is null where the entity has no row at that tick
(it did not exist yet), an empty list where it exists with nothing to draw (an agent that was
not predicted this tick), so the viewer never shows a stale path.

Entities, for each track id ``<id>`` (positions in metres as logged, y negated: see
``simloop.viz.screen_xy``):

- ``world/agents/<id>``: LineStrips2D, the heading-turned footprint, and Points2D, an anchor
  just above the agent that carries its label (the track id), so the label does not cover it;
  class EGO or AGENT.
- ``world/agents/<id>/history``: the observed path.
- ``world/agents/<id>/prediction``: the mean predicted path.
- ``world/agents/<id>/prediction/uncertainty``: 1-sigma ellipses at the chosen horizons.
- ``world/agents/<id>/ground_truth``: the actual future, in the row of the tick the
  prediction was made; an empty placeholder until it is known.
- ``world/cv/<id>``: the constant-velocity path of the same prediction.

An agent that leaves gets a recursive ``Clear`` (of both subtrees) on the first tick it is
missing. Class ids, radii, labels and ``show_labels`` (off for the lines: the annotation context
would name every strip) do not change and go into a static batch, once per new entity.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

VEC2 = pa.list_(pa.field("item", pa.float32(), nullable=False), 2)
STRIP = pa.list_(pa.field("item", VEC2, nullable=False))
_STRIPS = pa.list_(STRIP)
_POINTS = pa.list_(VEC2)
_CLASS_IDS = pa.list_(pa.uint16())
_RADII = pa.list_(pa.float32())
_TEXT = pa.list_(pa.string())
_FLAGS = pa.list_(pa.bool_())
_VEC3 = pa.list_(pa.field("item", pa.float32(), nullable=False), 3)
_TRANSLATIONS = pa.list_(_VEC3)
_NANOS = 1_000_000_000

EGO, AGENT, HISTORY, PREDICTION, UNCERTAINTY, GROUND_TRUTH, CV, MAP = range(1, 9)
"""Class ids of the annotation context, one per kind of thing drawn."""

PATH_KINDS = (
    ("history", HISTORY),
    ("prediction", PREDICTION),
    ("prediction/uncertainty", UNCERTAINTY),
    ("ground_truth", GROUND_TRUTH),
    ("cv", CV),
)
"""(kind, class id) of each path entity of an agent."""


def agent_entity(track_id: int, kind: str = "") -> str:
    """The entity path of an agent (``kind`` empty) or of one of its ``PATH_KINDS``."""
    if kind == "cv":
        return f"/world/cv/{track_id}"
    return f"/world/agents/{track_id}" + (f"/{kind}" if kind else "")


@functools.lru_cache(maxsize=4096)
def _field(entity: str, archetype: str, component: str, type_name: str, arrow: pa.DataType):
    """An Arrow field of one component column, with the metadata Rerun reads it by (cached:
    the live agents' fields recur in every batch)."""
    return pa.field(
        f"{entity}:{archetype}:{component}",
        arrow,
        metadata={
            "rerun:kind": "data",
            "rerun:entity_path": entity,
            "rerun:archetype": f"rerun.archetypes.{archetype}",
            "rerun:component": f"{archetype}:{component}",
            "rerun:component_type": f"rerun.components.{type_name}",
        },
    )


@dataclass(eq=False)
class _Tick:
    """What one tick draws: ``ids`` live agents; per kind the ids it has data for and their
    paths [k, strips, points, 2] (NaN points left out)."""

    tick: int
    sim_time: float
    ids: np.ndarray
    is_ego: np.ndarray
    centres: np.ndarray
    outlines: np.ndarray
    anchors: np.ndarray
    paths: dict[str, tuple[np.ndarray, np.ndarray]]
    departed: np.ndarray


@dataclass(frozen=True)
class AgentLooks:
    """Radii (metres) of the per-agent entities: paths, outlines and ellipses, label anchors."""

    path_radius: float
    outline_radius: float
    anchor_radius: float


@dataclass(eq=False)
class AgentColumns:
    """Ticks of per-agent data since the last ``take``, and the record batches they make."""

    looks: AgentLooks
    _ticks: list[_Tick] = field(default_factory=list)
    _late_truth: list[tuple[int, float, np.ndarray, np.ndarray]] = field(default_factory=list)
    _known: set[int] = field(default_factory=set)
    _new: list[int] = field(default_factory=list)
    _live: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __len__(self) -> int:
        """Ticks held."""
        return len(self._ticks)

    def add_tick(
        self,
        tick: int,
        sim_time: float,
        ids: np.ndarray,
        is_ego: np.ndarray,
        centres: np.ndarray,
        outlines: np.ndarray,
        anchors: np.ndarray,
        paths: dict[str, tuple[np.ndarray, np.ndarray]],
    ) -> None:
        """Hold one tick: the live agents' centres [n, 2], outlines [n, 5, 2] and label anchors
        [n, 2] and, per kind of ``PATH_KINDS`` but ground truth, (ids, paths [k, strips,
        points, 2])."""
        ids = np.asarray(ids, dtype=np.int64)
        departed = np.setdiff1d(self._live, ids)
        self._live = ids
        for track_id in ids.tolist():
            if track_id not in self._known:
                self._known.add(track_id)
                self._new.append(track_id)
        self._ticks.append(
            _Tick(tick, sim_time, ids, is_ego, centres, outlines, anchors, paths, departed)
        )

    def add_truth(self, tick: int, sim_time: float, ids: np.ndarray, paths: np.ndarray) -> None:
        """The actual futures [k, T, 2] (NaN-padded) of the prediction made at ``tick``."""
        ids = np.asarray(ids, dtype=np.int64)
        for held in self._ticks:
            if held.tick == tick:
                held.paths["ground_truth"] = (ids, paths[:, None])
                return
        self._late_truth.append((tick, sim_time, ids, paths[:, None]))

    def take(self) -> tuple[pa.RecordBatch | None, ...]:
        """(static batch of the new entities, temporal batch of the held ticks, ``world``'s
        follow batch), each None when empty; the held ticks are let go."""
        batches = self._static_batch(), self._temporal_batch(), self._follow_batch()
        self._ticks, self._late_truth, self._new = [], [], []
        return batches

    def _static_batch(self) -> pa.RecordBatch | None:
        """Class ids, radii and labels of the entities seen first since the last take."""
        if not self._new:
            return None
        looks = self.looks
        fields, arrays = [], []

        def add(column: pa.Field, value: list) -> None:
            fields.append(column)
            arrays.append(pa.array([value], type=column.type))

        for track_id in self._new:
            agent = agent_entity(track_id)
            add(_field(agent, "LineStrips2D", "radii", "Radius", _RADII), [looks.outline_radius])
            add(_field(agent, "Points2D", "radii", "Radius", _RADII), [looks.anchor_radius])
            add(_field(agent, "Points2D", "labels", "Text", _TEXT), [str(track_id)])
            add(_field(agent, "LineStrips2D", "show_labels", "ShowLabels", _FLAGS), [False])
            for kind, class_id in PATH_KINDS:
                entity = agent_entity(track_id, kind)
                radius = looks.outline_radius if class_id == UNCERTAINTY else looks.path_radius
                add(_field(entity, "LineStrips2D", "class_ids", "ClassId", _CLASS_IDS), [class_id])
                add(_field(entity, "LineStrips2D", "radii", "Radius", _RADII), [radius])
                add(_field(entity, "LineStrips2D", "show_labels", "ShowLabels", _FLAGS), [False])
        return pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields))

    def _temporal_batch(self) -> pa.RecordBatch | None:
        """One row per held tick (and per earlier tick whose truth came late)."""
        if not any(len(t.ids) or len(t.departed) for t in self._ticks) and not self._late_truth:
            return None  # no entity has a row: nothing to send (Rerun refuses index-only batches)
        times = {tick: sim_time for tick, sim_time, _, _ in self._late_truth} | {
            t.tick: t.sim_time for t in self._ticks
        }
        rows = sorted(times)
        row_of = {tick: r for r, tick in enumerate(rows)}
        entities = np.unique(
            np.concatenate(
                [np.zeros(0, dtype=np.int64)]
                + [np.concatenate([t.ids, t.departed]) for t in self._ticks]
                + [ids for t in self._ticks for ids, _ in t.paths.values()]
                + [ids for _, _, ids, _ in self._late_truth]
            )
        )
        n_rows = len(rows)

        def slots(ids: np.ndarray, tick: int) -> np.ndarray:
            return np.searchsorted(entities, ids) * n_rows + row_of[tick]

        batch = _Batch(rows, [times[t] for t in rows])
        grid = len(entities) * n_rows
        starts = [(int(track_id), c * n_rows) for c, track_id in enumerate(entities)]
        live = [slots(t.ids, t.tick) for t in self._ticks]
        self._agent_columns(live, starts, grid, batch)
        for kind, _ in PATH_KINDS:
            cells = _Cells()
            for t, live_slots in zip(self._ticks, live, strict=True):
                cells.empty(live_slots)
                if kind in t.paths:
                    ids, paths = t.paths[kind]
                    cells.add(slots(ids, t.tick), paths)
            if kind == "ground_truth":
                for tick, _, ids, paths in self._late_truth:
                    cells.add(slots(ids, tick), paths)
            strips = cells.grid(grid)
            for track_id, start in starts:
                batch.strips(agent_entity(track_id, kind), strips, start)
        clears = np.zeros(grid, dtype=bool)
        for t in self._ticks:
            clears[slots(t.departed, t.tick)] = True
        flags = _singles(pa.array(np.ones(int(clears.sum()), dtype=bool)), clears, _FLAGS)
        for track_id, start in starts:
            if clears[start : start + n_rows].any():
                for entity in (agent_entity(track_id), agent_entity(track_id, "cv")):
                    batch.component(
                        entity, "Clear", "is_recursive", "ClearIsRecursive", flags, start
                    )
        return batch.record_batch()

    def _agent_columns(
        self,
        live: list[np.ndarray],
        starts: list[tuple[int, int]],
        grid: int,
        batch: _Batch,
    ) -> None:
        """The footprint strips, label anchors and class ids of ``world/agents/<id>``; ``live``
        the grid slots of each held tick's agents."""
        outlines = _Cells()
        anchors = np.zeros((grid, 2), dtype=np.float32)
        classes = np.zeros(grid, dtype=np.uint16)
        present = np.zeros(grid, dtype=bool)
        for t, slots in zip(self._ticks, live, strict=True):
            outlines.add(slots, t.outlines[:, None])
            anchors[slots] = t.anchors
            classes[slots] = np.where(t.is_ego, EGO, AGENT)
            present[slots] = True
        strips = outlines.grid(grid)
        values = pa.FixedSizeListArray.from_arrays(
            pa.array(anchors[present].reshape(-1)), type=VEC2
        )
        points = _singles(values, present, _POINTS)
        class_ids = _singles(pa.array(classes[present]), present, _CLASS_IDS)
        for track_id, start in starts:
            entity = agent_entity(track_id)
            batch.strips(entity, strips, start)
            batch.component(entity, "LineStrips2D", "class_ids", "ClassId", class_ids, start)
            batch.component(entity, "Points2D", "positions", "Position2D", points, start)
            batch.component(entity, "Points2D", "class_ids", "ClassId", class_ids, start)

    def _follow_batch(self) -> pa.RecordBatch | None:
        """``world``'s translation by minus the ego's position at each held tick with an ego,
        which keeps the ego at the origin of a view rooted above ``world`` (the blueprint's ego
        view). A batch of its own, so that no row of the transform is null."""
        followed = [t for t in self._ticks if t.is_ego.any()]
        if not followed:
            return None
        shift = np.zeros((len(followed), 3), dtype=np.float32)
        for row, t in enumerate(followed):
            shift[row, :2] = -t.centres[np.flatnonzero(t.is_ego)[0]]
        batch = _Batch([t.tick for t in followed], [t.sim_time for t in followed])
        values = pa.FixedSizeListArray.from_arrays(pa.array(shift.reshape(-1)), type=_VEC3)
        column = _singles(values, np.ones(len(followed), dtype=bool), _TRANSLATIONS)
        batch.component("/world", "Transform3D", "translation", "Translation3D", column, 0)
        return batch.record_batch()


class _Batch:
    """The columns of one record batch of ``rows`` rows; entity columns are slices of grids
    laid out entity-major (``rows`` cells per entity)."""

    def __init__(self, ticks: list[int], sim_times: list[float]) -> None:
        self.rows = len(ticks)
        self.fields: list[pa.Field] = []
        self.arrays: list[pa.Array] = []
        nanos = np.rint(np.asarray(sim_times, dtype=np.float64) * _NANOS).astype(np.int64)
        self.add("tick", pa.array(ticks, type=pa.int64()))
        self.add("sim_time", pa.array(nanos, type=pa.duration("ns")))

    def add(self, timeline: str, array: pa.Array) -> None:
        """An index column: the rows' times on ``timeline`` (the sender names it an index)."""
        self.fields.append(pa.field(timeline, array.type))
        self.arrays.append(array)

    def component(
        self,
        entity: str,
        archetype: str,
        component: str,
        type_name: str,
        grid: pa.Array,
        slot: int,
    ) -> None:
        """The column of ``entity``'s component: ``grid``'s cells from ``slot`` on."""
        column = _field(entity, archetype, component, type_name, grid.type)
        self.fields.append(column)
        self.arrays.append(grid.slice(slot, self.rows))

    def strips(self, entity: str, grid: pa.Array, slot: int) -> None:
        self.component(entity, "LineStrips2D", "strips", "LineStrip2D", grid, slot)

    def record_batch(self) -> pa.RecordBatch:
        return pa.RecordBatch.from_arrays(self.arrays, schema=pa.schema(self.fields))


def _singles(values: pa.Array, present: np.ndarray, list_type: pa.DataType) -> pa.Array:
    """A list array over the grid: one value (in order) where ``present``, null elsewhere."""
    return pa.ListArray.from_arrays(
        pa.array(list_offsets(present)), values, type=list_type, mask=pa.array(~present)
    )


class _Cells:
    """Cells of one strips column over the grid's slots: each a list of strips (maybe none)."""

    def __init__(self) -> None:
        self.empties: list[np.ndarray] = []
        self.filled: list[tuple[np.ndarray, np.ndarray]] = []

    def empty(self, slots: np.ndarray) -> None:
        """Empty cells (no strips) at ``slots``."""
        self.empties.append(slots)

    def add(self, slots: np.ndarray, paths: np.ndarray) -> None:
        """Cells at ``slots`` holding ``paths`` [k, strips, points, 2], the non-finite points
        left out; a cell added later at the same slot replaces an earlier or empty one."""
        self.filled.append((slots, paths))

    def grid(self, size: int) -> pa.ListArray:
        """The grid of ``size`` slots as one array of strip lists, null where no cell is."""
        cell_of = np.full(size, -1)
        for slots in self.empties:
            cell_of[slots] = 0
        strip_counts, point_counts, points = [np.zeros(1, dtype=np.int64)], [], []
        cells = 1
        for slots, paths in self.filled:
            k, strips = paths.shape[:2]
            valid = np.isfinite(paths).all(axis=-1)
            cell_of[slots] = cells + np.arange(k)
            cells += k
            strip_counts.append(np.full(k, strips))
            point_counts.append(valid.sum(axis=-1).reshape(-1))
            points.append(np.asarray(paths, dtype=np.float32)[valid])
        strip_counts = np.concatenate(strip_counts)
        point_counts = np.concatenate([np.zeros(0, dtype=np.int64), *point_counts])
        points = np.concatenate([np.zeros((0, 2), dtype=np.float32), *points])
        present = cell_of >= 0
        chosen = cell_of[present]
        strips = _ranges(list_offsets(strip_counts)[:-1][chosen], strip_counts[chosen])
        point_start = list_offsets(point_counts)[:-1]
        gathered = points[_ranges(point_start[strips], point_counts[strips])]
        per_slot = np.zeros(size, dtype=np.int64)
        per_slot[present] = strip_counts[chosen]
        values = pa.FixedSizeListArray.from_arrays(pa.array(gathered.reshape(-1)), type=VEC2)
        inner = pa.ListArray.from_arrays(
            pa.array(list_offsets(point_counts[strips])), values, type=STRIP
        )
        return pa.ListArray.from_arrays(
            pa.array(list_offsets(per_slot)), inner, type=_STRIPS, mask=pa.array(~present)
        )


def _ranges(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """The concatenated ranges ``starts[i] .. starts[i] + counts[i]``."""
    total = int(counts.sum())
    if not total:
        return np.zeros(0, dtype=np.int64)
    ends = np.cumsum(counts)
    return np.repeat(starts - (ends - counts), counts) + np.arange(total)


def list_offsets(counts: np.ndarray) -> np.ndarray:
    """List offsets (int32) of consecutive runs of ``counts`` items."""
    offsets = np.zeros(len(counts) + 1, dtype=np.int32)
    np.cumsum(counts, out=offsets[1:])
    return offsets
