"""GNMap's data model (SQLAlchemy 2 typed ORM). One ``Base``, one naming convention.

Geometries are stored as WKB in the region's metric CRS (``crs`` column on the row that owns
them), so SQLite and PostgreSQL share one schema without a spatial extension. A database holds
any number of regions (cities); tours, tiles and releases belong to one each (``region_id``).
"""

from __future__ import annotations

import enum
from datetime import UTC, datetime
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Enum,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
    false,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

# The widths of the columns that hold validated input are the validator's limits, so that both
# backends accept exactly what the validator accepts (SQLite does not enforce widths at all).
from pipeline.ingest.element_checks import MAX_ID_LENGTH, MAX_TIMESTAMP_LENGTH
from pipeline.ingest.regions import MAX_CRS_LENGTH, MAX_REGION_NAME_LENGTH
from pipeline.release.reviews import MAX_REVIEWER_LENGTH

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map: ClassVar[dict[Any, Any]] = {dict[str, Any]: JSON, datetime: DateTime(timezone=True)}


class TileState(enum.StrEnum):
    CLEAN = "clean"
    DIRTY = "dirty"


class ReleaseKind(enum.StrEnum):
    FULL = "full"
    INCREMENTAL = "incremental"


class ReleaseStatus(enum.StrEnum):
    BUILDING = "building"
    PUBLISHED = "published"
    FAILED = "failed"


def _enum(cls: type[enum.Enum], name: str) -> Enum:
    return Enum(cls, name=name, native_enum=False, length=16, values_callable=lambda e: [m.value for m in e])


class Region(Base):
    """A mapped region (a city): its metric CRS (chosen once, at its first tour or by
    configuration), its extent in lon/lat and its tile grid. Every geometry of the region is in
    ``crs``. ``auto_created``: made for a UTM zone by ingest (box: the CRS's area of use), else
    configured by an operator (``gnmap regions add``, an explicit box)."""

    __tablename__ = "regions"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(MAX_REGION_NAME_LENGTH), unique=True)
    crs: Mapped[str] = mapped_column(String(MAX_CRS_LENGTH))
    lon_min_deg: Mapped[float] = mapped_column(Float)
    lat_min_deg: Mapped[float] = mapped_column(Float)
    lon_max_deg: Mapped[float] = mapped_column(Float)
    lat_max_deg: Mapped[float] = mapped_column(Float)
    tile_size_m: Mapped[float] = mapped_column(Float)
    resolution_m: Mapped[float] = mapped_column(Float)
    halo_px: Mapped[int] = mapped_column(Integer)
    auto_created: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    #: the age rule of its fusion (pipeline.change.config.FreshnessConfig fields that differ from
    #: the defaults; NULL: the defaults), ``gnmap regions freshness`` (migration 0010)
    freshness: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)


class Setting(Base):
    """A database-wide setting of the service (e.g. ``auto_create_regions``), value as JSON."""

    __tablename__ = "settings"

    key: Mapped[str] = mapped_column(String(100), primary_key=True)
    value: Mapped[Any] = mapped_column(JSON)


class Tour(Base):
    """One ingested ``gnmap-tour/1`` record, kept verbatim."""

    __tablename__ = "tours"

    id: Mapped[int] = mapped_column(primary_key=True)
    tour_id: Mapped[str] = mapped_column(String(MAX_ID_LENGTH), unique=True)
    region_id: Mapped[int] = mapped_column(ForeignKey("regions.id"), index=True)
    vehicle_id: Mapped[str] = mapped_column(String(MAX_ID_LENGTH))
    started_at: Mapped[str] = mapped_column(String(MAX_TIMESTAMP_LENGTH))
    content_sha256: Mapped[str] = mapped_column(String(64), index=True)
    #: the record's hash without its tour id (pipeline.ingest.records.observation_sha256): a
    #: resubmission of the same tour under another id is a duplicate (migration 0012)
    observation_sha256: Mapped[str | None] = mapped_column(String(64), index=True, nullable=True)
    raw_record: Mapped[str] = mapped_column(Text)
    crs: Mapped[str] = mapped_column(String(MAX_CRS_LENGTH))
    n_frames: Mapped[int] = mapped_column(Integer)
    n_elements: Mapped[int] = mapped_column(Integer)
    source_file: Mapped[str] = mapped_column(Text, default="")
    #: the alignment's pose correction (pipeline.align.correction.PoseCorrection.as_dict()), if estimated
    pose_correction: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    ingested_at: Mapped[datetime] = mapped_column(default=utcnow)

    observations: Mapped[list[TourObservation]] = relationship(back_populates="tour", cascade="all, delete-orphan")


class Tile(Base):
    """A tile of the grid that has observations."""

    __tablename__ = "tiles"
    __table_args__ = (UniqueConstraint("region_id", "ix", "iy", name="uq_tiles_region_id_ix_iy"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    region_id: Mapped[int] = mapped_column(ForeignKey("regions.id"))
    crs: Mapped[str] = mapped_column(String(40))
    ix: Mapped[int] = mapped_column(Integer)
    iy: Mapped[int] = mapped_column(Integer)
    state: Mapped[TileState] = mapped_column(_enum(TileState, "tile_state"), default=TileState.DIRTY, index=True)
    #: hash of the sorted content hashes (and corrections) of the tours observing the tile
    input_fingerprint: Mapped[str] = mapped_column(String(64), default="")
    #: how many times the tile's inputs changed (every ``mark_dirty``): a release marks the tile
    #: clean only if it is still the version its plan saw, so a tour ingested meanwhile is kept
    input_version: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)

    observations: Mapped[list[TourObservation]] = relationship(back_populates="tile")


class TourObservation(Base):
    """What one tour saw of one tile: its elements and footprint there, region CRS metres."""

    __tablename__ = "tour_observations"
    __table_args__ = (UniqueConstraint("tour_pk", "tile_pk", name="uq_tour_observations_tour_pk_tile_pk"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    tour_pk: Mapped[int] = mapped_column(ForeignKey("tours.id", ondelete="CASCADE"), index=True)
    tile_pk: Mapped[int] = mapped_column(ForeignKey("tiles.id", ondelete="CASCADE"), index=True)
    n_elements: Mapped[int] = mapped_column(Integer)
    #: {"elements": [{"category", "xy_m", "score"}], "footprints_xy_m": [[[x, y], ...]]}
    payload: Mapped[dict[str, Any]] = mapped_column(JSON)

    tour: Mapped[Tour] = relationship(back_populates="observations")
    tile: Mapped[Tile] = relationship(back_populates="observations")


class ModelVersion(Base):
    """A fusion model (ONNX) known to the service, identified by its sha256."""

    __tablename__ = "model_versions"

    id: Mapped[int] = mapped_column(primary_key=True)
    sha256: Mapped[str] = mapped_column(String(64), unique=True)
    name: Mapped[str] = mapped_column(String(200))
    card: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    #: when an operator approved the model (``gnmap models approve``); shipped models are pinned
    #: in the package instead (pipeline.fusion.registry.PINNED_MODEL_SHA256)
    approved_at: Mapped[datetime | None] = mapped_column(nullable=True)
    #: the digest of the confidence model the approval covers (None: approved without one;
    #: migration 0013)
    confidence_digest: Mapped[str | None] = mapped_column(String(64), nullable=True)


class MapRelease(Base):
    """A version of one region's map; readers only ever see ``published`` releases. Its parent
    is the region's release published before it."""

    __tablename__ = "map_releases"

    id: Mapped[int] = mapped_column(primary_key=True)
    region_id: Mapped[int] = mapped_column(ForeignKey("regions.id"), index=True)
    kind: Mapped[ReleaseKind] = mapped_column(_enum(ReleaseKind, "release_kind"))
    parent_id: Mapped[int | None] = mapped_column(ForeignKey("map_releases.id"), nullable=True)
    model_version_id: Mapped[int | None] = mapped_column(ForeignKey("model_versions.id"), nullable=True)
    method: Mapped[str] = mapped_column(String(40))
    crs: Mapped[str] = mapped_column(String(40))
    status: Mapped[ReleaseStatus] = mapped_column(
        _enum(ReleaseStatus, "release_status"), default=ReleaseStatus.BUILDING, index=True
    )
    stats: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    published_at: Mapped[datetime | None] = mapped_column(nullable=True)


class TileFusion(Base):
    """Cached fusion output of one tile for one input fingerprint and one method/model."""

    __tablename__ = "tile_fusions"
    __table_args__ = (
        UniqueConstraint("tile_pk", "input_fingerprint", "method_key", name="uq_tile_fusions_tile_fp_method"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    tile_pk: Mapped[int] = mapped_column(ForeignKey("tiles.id", ondelete="CASCADE"), index=True)
    input_fingerprint: Mapped[str] = mapped_column(String(64))
    #: method name plus model sha256 for the neural method, confidence and age rule digests
    method_key: Mapped[str] = mapped_column(String(200))
    #: vectorised elements with halo, before stitching: {"elements": [...]}
    payload: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class MapFeature(Base):
    """One feature of one release, geometry as WKB in the release CRS."""

    __tablename__ = "map_features"
    __table_args__ = (
        Index("ix_map_features_release_category", "release_id", "category"),
        Index("ix_map_features_release_bbox", "release_id", "min_x_m", "max_x_m"),
        # concurrent publication areas rely on it (migration 0005)
        Index("uq_map_features_release_feature", "release_id", "feature_id", unique=True),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    release_id: Mapped[int] = mapped_column(ForeignKey("map_releases.id", ondelete="CASCADE"), index=True)
    feature_id: Mapped[str] = mapped_column(String(40), index=True)
    category: Mapped[str] = mapped_column(String(20))
    geometry_wkb: Mapped[bytes] = mapped_column(LargeBinary)
    tile_ix: Mapped[int] = mapped_column(Integer)
    tile_iy: Mapped[int] = mapped_column(Integer)
    n_tours: Mapped[int] = mapped_column(Integer)
    confidence: Mapped[float] = mapped_column(Float)
    #: Bounding box of the geometry, release CRS metres (NULL only if written before migration 0002).
    min_x_m: Mapped[float | None] = mapped_column(Float, nullable=True)
    min_y_m: Mapped[float | None] = mapped_column(Float, nullable=True)
    max_x_m: Mapped[float | None] = mapped_column(Float, nullable=True)
    max_y_m: Mapped[float | None] = mapped_column(Float, nullable=True)
    #: tours whose footprint covered it (0 in rows written before migration 0009)
    n_sensed: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    #: below its category's publish threshold: the provisional layer, not the map (migration 0009)
    provisional: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())


class MapChange(Base):
    """A change of the world that a release's tours show (pipeline.change.detect.TileChange), in
    the tile that reports it; ``first_release_id``: the release that first listed it (a change
    stays listed while its pre-change tours are in the tiles' window)."""

    __tablename__ = "map_changes"
    __table_args__ = (Index("ix_map_changes_release_tile", "release_id", "tile_ix", "tile_iy"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    release_id: Mapped[int] = mapped_column(ForeignKey("map_releases.id", ondelete="CASCADE"), index=True)
    first_release_id: Mapped[int] = mapped_column(Integer)
    category: Mapped[str] = mapped_column(String(20))
    #: added, removed or moved
    kind: Mapped[str] = mapped_column(String(16))
    tile_ix: Mapped[int] = mapped_column(Integer)
    tile_iy: Mapped[int] = mapped_column(Integer)
    #: the ring around the changed place, WKB polygon, release CRS metres
    outline_wkb: Mapped[bytes] = mapped_column(LargeBinary)
    #: the world changed between the start of the last tour before (``before_ns``) and of the
    #: first tour after (``since_ns``), UTC ns since the epoch
    since_ns: Mapped[int] = mapped_column(BigInteger)
    before_ns: Mapped[int] = mapped_column(BigInteger)
    n_before: Mapped[int] = mapped_column(Integer)
    n_after: Mapped[int] = mapped_column(Integer)
    evidence_nats: Mapped[float] = mapped_column(Float)
    area_m2: Mapped[float] = mapped_column(Float)


class ChangeReview(Base):
    """A mapper's decision on a detected change: confirmed (the world changed) or rejected (it
    did not), with who, when, on which release and why. A change is known across releases by its
    ``first_release_id``, tile, class and kind (``map_changes`` carries them over), so the decision
    follows it into every later release. The latest decision counts (earlier ones stay: history)."""

    __tablename__ = "change_reviews"
    __table_args__ = (Index("ix_change_reviews_change", "region_id", "first_release_id", "tile_ix", "tile_iy"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    region_id: Mapped[int] = mapped_column(ForeignKey("regions.id", ondelete="CASCADE"), index=True)
    #: the release the mapper reviewed the change on
    release_id: Mapped[int] = mapped_column(ForeignKey("map_releases.id", ondelete="CASCADE"))
    first_release_id: Mapped[int] = mapped_column(Integer)
    tile_ix: Mapped[int] = mapped_column(Integer)
    tile_iy: Mapped[int] = mapped_column(Integer)
    category: Mapped[str] = mapped_column(String(20))
    kind: Mapped[str] = mapped_column(String(16))
    #: the outline of the change decided on (WKB polygon, release CRS metres): which of a tile's
    #: changes of one class and kind it was
    outline_wkb: Mapped[bytes] = mapped_column(LargeBinary)
    #: confirmed or rejected
    decision: Mapped[str] = mapped_column(String(16))
    reviewer: Mapped[str] = mapped_column(String(MAX_REVIEWER_LENGTH))
    comment: Mapped[str] = mapped_column(Text, default="", server_default="")
    #: post-change tours the change had when decided: a rejected change is listed again only once
    #: as many new ones support it (evidence that arrived after the decision)
    n_after: Mapped[int] = mapped_column(Integer)
    decided_at: Mapped[datetime] = mapped_column(default=utcnow)


class RejectedInput(Base):
    """A tour (or file) that failed validation, with the reason."""

    __tablename__ = "rejected_inputs"

    id: Mapped[int] = mapped_column(primary_key=True)
    source_file: Mapped[str] = mapped_column(Text)
    tour_id: Mapped[str | None] = mapped_column(String(MAX_ID_LENGTH), nullable=True)
    frame_index: Mapped[int | None] = mapped_column(Integer, nullable=True)
    element_index: Mapped[int | None] = mapped_column(Integer, nullable=True)
    reason: Mapped[str] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


# ------------------------------------------------------------- distributed tour alignment


class AlignmentTour(Base):
    """A tour's fixed alignment model and gauge (pipeline.align.codec.encode_tour) for one
    alignment configuration, computed once per tour content: later runs reuse it."""

    __tablename__ = "alignment_tours"
    __table_args__ = (UniqueConstraint("tour_pk", "config_key", name="uq_alignment_tours_tour_pk_config_key"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    tour_pk: Mapped[int] = mapped_column(ForeignKey("tours.id", ondelete="CASCADE"), index=True)
    #: sha256 of the AlignmentConfig (blocks included)
    config_key: Mapped[str] = mapped_column(String(64))
    n_samples: Mapped[int] = mapped_column(Integer)
    payload: Mapped[bytes] = mapped_column(LargeBinary)


class AlignmentChunk(Base):
    """A tour's alignment samples whose reported position lies in chunk cell (cell_ix, cell_iy)
    (pipeline.align.codec.encode_chunk; cells of pipeline.align.blocks.chunk_size_m): a block's
    task reads only the cells of its block and its halo."""

    __tablename__ = "alignment_chunks"
    __table_args__ = (
        UniqueConstraint("tour_pk", "config_key", "cell_ix", "cell_iy", name="uq_alignment_chunks_tour_cell"),
        Index("ix_alignment_chunks_area", "config_key", "cell_ix", "cell_iy"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    tour_pk: Mapped[int] = mapped_column(ForeignKey("tours.id", ondelete="CASCADE"), index=True)
    config_key: Mapped[str] = mapped_column(String(64))
    cell_ix: Mapped[int] = mapped_column(Integer)
    cell_iy: Mapped[int] = mapped_column(Integer)
    n_samples: Mapped[int] = mapped_column(Integer)
    n_query: Mapped[int] = mapped_column(Integer)
    payload: Mapped[bytes] = mapped_column(LargeBinary)


class AlignmentRun(Base):
    """One alignment of a region: its tours (in parameter order), blocks and the estimator's
    state between rounds (pipeline.align.codec.encode_state). Tasks receive only its id."""

    __tablename__ = "alignment_runs"

    id: Mapped[int] = mapped_column(primary_key=True)
    region_id: Mapped[int] = mapped_column(ForeignKey("regions.id", ondelete="CASCADE"), index=True)
    config_key: Mapped[str] = mapped_column(String(64))
    #: the AlignmentConfig's fields
    config: Mapped[dict[str, Any]] = mapped_column(JSON)
    #: preparing, running, done or failed
    status: Mapped[str] = mapped_column(String(16))
    #: {"tour_pks": [...]} in parameter order, {"block_keys": [[ix, iy], ...]}
    tours: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    blocks: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    state: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    stats: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class AlignmentBlockSums(Base):
    """What one block contributed to one pass of a run (pipeline.align.codec.encode_sums);
    written again, not twice, when a task is retried."""

    __tablename__ = "alignment_block_sums"
    __table_args__ = (
        UniqueConstraint("run_id", "reduction", "block_ix", "block_iy", name="uq_alignment_block_sums_pass_block"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("alignment_runs.id", ondelete="CASCADE"), index=True)
    reduction: Mapped[int] = mapped_column(Integer)
    block_ix: Mapped[int] = mapped_column(Integer)
    block_iy: Mapped[int] = mapped_column(Integer)
    payload: Mapped[bytes] = mapped_column(LargeBinary)
