"""The stats a release run reports, typed: an alignment run's, a fusion's, a publication's and
the release's, which holds them.

Why dataclasses: the flows hand these across tasks, processes and the benchmarks; a reader of a
dict that looked a renamed key up with ``.get(key, 0)`` reported 0 without a word. An attribute
that does not exist fails. What is stored in the database (``map_releases.stats`` and
``alignment_runs.stats``, JSON) keeps its flat keys: :meth:`ReleaseStats.record` writes them,
:meth:`AlignmentRunStats.from_record` reads them back.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from pipeline.core.timing import StageTimes


@dataclass(frozen=True)
class IngestStats:
    """One tour file's ingest: tours stored, found unchanged, replaced and rejected; tiles made
    dirty; regions created for tours that lay in none; per region whose tiles changed, the tours
    added or replaced there and its dirty tiles."""

    file: str
    ingested: int
    unchanged: int
    replaced: int
    rejected: int
    dirty_tiles: int
    regions_created: tuple[str, ...]
    regions: dict[str, RegionIngest]

    def row(self) -> dict[str, Any]:
        """The file's row of the run's ingest table."""
        return asdict(self) | {"regions": ", ".join(self.regions), "regions_created": ", ".join(self.regions_created)}

    def lines(self) -> list[str]:
        """What the file's ingest says to people (the run's log, the command's summary)."""
        counts = (
            f"{self.ingested} ingested, {self.unchanged} unchanged, {self.replaced} replaced, {self.rejected} rejected"
        )
        created = [f"created region {name!r} (auto: a tour lay in no region)" for name in self.regions_created]
        return [f"{self.file}: {counts}; regions {', '.join(self.regions) or '-'}", *created]


@dataclass(frozen=True)
class RegionIngest:
    """What one file changed in one region: tours added or replaced, tiles made dirty."""

    tours: int
    dirty_tiles: int


@dataclass(frozen=True)
class AlignmentRunStats:
    """What one alignment run stored (``alignment_runs.stats``): the tours it saw, the ones it
    estimated (``new_tours``; all of them unless ``incremental``), its blocks and passes, how many
    tours got a correction and whether the solver converged (None until the run is done).
    ``unchanged``: a warm-started run over the tours of the last full one, whose corrections stand."""

    tours: int = 0
    new_tours: int = 0
    blocks: int = 0
    passes: int = 0
    aligned: int = 0
    converged: bool | None = None
    warm_start: bool = False
    incremental: bool = False
    unchanged: bool = False
    seconds_reduce: float = 0.0  # summed over the run's reduce steps (serial, in the flow's process)

    def record(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_record(cls, record: Mapping[str, Any] | None) -> AlignmentRunStats:
        """The stats of a stored run; keys it does not know (a newer writer's) are ignored."""
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in (record or {}).items() if k in known})


@dataclass(frozen=True)
class AlignmentStep:
    """The state after one reduce: whether the run is done, how many passes were reduced."""

    done: bool
    reduction: int


@dataclass(frozen=True)
class BlockPass:
    """One alignment task's part of a pass: its blocks, the worker that ran it, its seconds and
    the decoded chunks that worker keeps (MB)."""

    blocks: int
    worker: str
    seconds: float
    cache_mb: float


@dataclass(frozen=True)
class AlignmentStats:
    """A flow's alignment of one region (None where the flow did not align)."""

    run_id: int
    run: AlignmentRunStats
    prepared: int  # tours whose samples were prepared by this run (new or changed ones)
    worker_processes: tuple[str, ...]
    seconds_align: float
    # wall time of the block passes, and the time spent inside the block tasks (summed over
    # workers): their difference is the task overhead and the waiting at each pass's end
    seconds_block_passes: float
    seconds_in_block_tasks: float
    cell_cache_mb: float  # the most any worker held


@dataclass(frozen=True)
class FusedBatch:
    """One fusion task: tiles fused and found cached, its worker and its stage times."""

    fused: int
    cached: int
    worker: str
    stages: StageTimes


@dataclass(frozen=True)
class AreaStats:
    """One publication area of a full release: its tiles, the rows near it it rebuilt, the
    features it wrote fresh."""

    tiles: int
    replaced: int
    fresh: int


@dataclass(frozen=True)
class FusionStats:
    """The fusion of one release's tiles on the runner."""

    tiles_fused: int
    tiles_cached: int
    seconds_plan: float
    seconds_fuse: float
    tile_workers: str  # the runner: a Dask address, "N local Dask workers" or "in process"
    tile_worker_processes: tuple[str, ...]
    # summed over the tile tasks (with several workers, more than the wall time)
    seconds_by_stage: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)  # tiles and tour rasters through the model

    def record(self) -> dict[str, Any]:
        return {
            "tiles_fused": self.tiles_fused,
            "tiles_cached": self.tiles_cached,
            "seconds_plan": self.seconds_plan,
            "seconds_fuse": self.seconds_fuse,
            "tile_workers": self.tile_workers,
            "tile_worker_processes": list(self.tile_worker_processes),
            "seconds_fuse_by_stage": dict(self.seconds_by_stage),
            "fuse_counts": dict(self.counts),
        }


@dataclass(frozen=True)
class PublicationStats:
    """A release's publication: its map features and provisional ones per category, the features
    copied from the parent (``features_copied_in_db`` of them without leaving the database), its
    tiles, its changes of the world per kind (``new_changes``: those no earlier release listed)
    and the seconds of stitching and publication. A full release also has its areas and waves
    and the serial finish."""

    features: dict[str, int]
    provisional: dict[str, int]
    features_copied: int
    features_copied_in_db: int
    tiles_changed: int
    tiles_fused_or_cached: int
    seconds_stitch_publish: float
    changes: dict[str, int] = field(default_factory=dict)
    new_changes: dict[str, int] = field(default_factory=dict)
    publication_areas: int = 0
    publication_waves: int = 0
    seconds_publish_finish: float = 0.0

    @property
    def n_features(self) -> int:
        return sum(self.features.values())

    @property
    def n_provisional(self) -> int:
        return sum(self.provisional.values())

    def record(self) -> dict[str, Any]:
        out = asdict(self)
        return out | {"n_features": self.n_features, "n_provisional": self.n_provisional}


@dataclass(frozen=True)
class ChangesReport:
    """The changes a release is the first to list, those still open, and their picture (if any)."""

    new_changes: int
    open_changes: int
    picture: str | None = None


@dataclass(frozen=True)
class ReleaseStats:
    """One region's release by a flow. ``release_id`` None: nothing to do (no tile had new
    observations), and then only ``alignment`` may be set."""

    region: str
    kind: str  # "full" or "incremental"
    method: str = ""
    release_id: int | None = None
    fusion: FusionStats | None = None
    publication: PublicationStats | None = None
    alignment: AlignmentStats | None = None
    preview: str | None = None
    changes_report: ChangesReport | None = None
    seconds_total: float = 0.0

    def record(self) -> dict[str, Any]:
        """The flat stats stored with the release and shown on its dashboard."""
        out: dict[str, Any] = {"region": self.region, "method": self.method, "kind": self.kind}
        if self.fusion is not None:
            out |= self.fusion.record()
        if self.publication is not None:
            out |= self.publication.record()
        return out

    def report(self) -> dict[str, Any]:
        """Everything, as plain JSON values (what ``gnmap rebuild`` and the demo print)."""
        return self.record() | {
            "release_id": self.release_id,
            "alignment": asdict(self.alignment) if self.alignment is not None else None,
            "preview": self.preview,
            "changes_report": asdict(self.changes_report) if self.changes_report is not None else None,
            "seconds_total": self.seconds_total,
        }
