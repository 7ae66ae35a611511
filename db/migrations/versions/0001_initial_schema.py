"""initial schema

Revision ID: 0001
Revises: (none)
Create Date: 2026-12-13 01:46:04.860626
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "model_versions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("card", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_model_versions")),
        sa.UniqueConstraint("sha256", name=op.f("uq_model_versions_sha256")),
    )
    op.create_table(
        "regions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=100), nullable=False),
        sa.Column("crs", sa.String(length=40), nullable=False),
        sa.Column("lon_min_deg", sa.Float(), nullable=False),
        sa.Column("lat_min_deg", sa.Float(), nullable=False),
        sa.Column("lon_max_deg", sa.Float(), nullable=False),
        sa.Column("lat_max_deg", sa.Float(), nullable=False),
        sa.Column("tile_size_m", sa.Float(), nullable=False),
        sa.Column("resolution_m", sa.Float(), nullable=False),
        sa.Column("halo_px", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_regions")),
        sa.UniqueConstraint("name", name=op.f("uq_regions_name")),
    )
    op.create_table(
        "rejected_inputs",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("source_file", sa.String(length=1000), nullable=False),
        sa.Column("tour_id", sa.String(length=200), nullable=True),
        sa.Column("frame_index", sa.Integer(), nullable=True),
        sa.Column("element_index", sa.Integer(), nullable=True),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_rejected_inputs")),
    )
    op.create_table(
        "tiles",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("crs", sa.String(length=40), nullable=False),
        sa.Column("ix", sa.Integer(), nullable=False),
        sa.Column("iy", sa.Integer(), nullable=False),
        sa.Column("state", sa.Enum("clean", "dirty", name="tile_state", native_enum=False, length=16), nullable=False),
        sa.Column("input_fingerprint", sa.String(length=64), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_tiles")),
        sa.UniqueConstraint("crs", "ix", "iy", name="uq_tiles_crs_ix_iy"),
    )
    with op.batch_alter_table("tiles", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_tiles_state"), ["state"], unique=False)

    op.create_table(
        "tours",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("tour_id", sa.String(length=200), nullable=False),
        sa.Column("vehicle_id", sa.String(length=200), nullable=False),
        sa.Column("started_at", sa.String(length=40), nullable=False),
        sa.Column("content_sha256", sa.String(length=64), nullable=False),
        sa.Column("raw_record", sa.Text(), nullable=False),
        sa.Column("crs", sa.String(length=40), nullable=False),
        sa.Column("n_frames", sa.Integer(), nullable=False),
        sa.Column("n_elements", sa.Integer(), nullable=False),
        sa.Column("source_file", sa.String(length=1000), nullable=False),
        sa.Column("pose_correction", sa.JSON(), nullable=True),
        sa.Column("ingested_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_tours")),
        sa.UniqueConstraint("tour_id", name=op.f("uq_tours_tour_id")),
    )
    with op.batch_alter_table("tours", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_tours_content_sha256"), ["content_sha256"], unique=False)

    op.create_table(
        "map_releases",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column(
            "kind", sa.Enum("full", "incremental", name="release_kind", native_enum=False, length=16), nullable=False
        ),
        sa.Column("parent_id", sa.Integer(), nullable=True),
        sa.Column("model_version_id", sa.Integer(), nullable=True),
        sa.Column("method", sa.String(length=40), nullable=False),
        sa.Column("crs", sa.String(length=40), nullable=False),
        sa.Column(
            "status",
            sa.Enum("building", "published", "failed", name="release_status", native_enum=False, length=16),
            nullable=False,
        ),
        sa.Column("stats", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("published_at", sa.DateTime(timezone=True), nullable=True),
        sa.ForeignKeyConstraint(
            ["model_version_id"], ["model_versions.id"], name=op.f("fk_map_releases_model_version_id_model_versions")
        ),
        sa.ForeignKeyConstraint(
            ["parent_id"], ["map_releases.id"], name=op.f("fk_map_releases_parent_id_map_releases")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_map_releases")),
    )
    with op.batch_alter_table("map_releases", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_map_releases_status"), ["status"], unique=False)

    op.create_table(
        "tile_fusions",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("tile_pk", sa.Integer(), nullable=False),
        sa.Column("input_fingerprint", sa.String(length=64), nullable=False),
        sa.Column("method_key", sa.String(length=120), nullable=False),
        sa.Column("payload", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["tile_pk"], ["tiles.id"], name=op.f("fk_tile_fusions_tile_pk_tiles"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_tile_fusions")),
        sa.UniqueConstraint("tile_pk", "input_fingerprint", "method_key", name="uq_tile_fusions_tile_fp_method"),
    )
    with op.batch_alter_table("tile_fusions", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_tile_fusions_tile_pk"), ["tile_pk"], unique=False)

    op.create_table(
        "tour_observations",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("tour_pk", sa.Integer(), nullable=False),
        sa.Column("tile_pk", sa.Integer(), nullable=False),
        sa.Column("n_elements", sa.Integer(), nullable=False),
        sa.Column("payload", sa.JSON(), nullable=False),
        sa.ForeignKeyConstraint(
            ["tile_pk"], ["tiles.id"], name=op.f("fk_tour_observations_tile_pk_tiles"), ondelete="CASCADE"
        ),
        sa.ForeignKeyConstraint(
            ["tour_pk"], ["tours.id"], name=op.f("fk_tour_observations_tour_pk_tours"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_tour_observations")),
        sa.UniqueConstraint("tour_pk", "tile_pk", name="uq_tour_observations_tour_pk_tile_pk"),
    )
    with op.batch_alter_table("tour_observations", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_tour_observations_tile_pk"), ["tile_pk"], unique=False)
        batch_op.create_index(batch_op.f("ix_tour_observations_tour_pk"), ["tour_pk"], unique=False)

    op.create_table(
        "map_features",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("release_id", sa.Integer(), nullable=False),
        sa.Column("feature_id", sa.String(length=40), nullable=False),
        sa.Column("category", sa.String(length=20), nullable=False),
        sa.Column("geometry_wkb", sa.LargeBinary(), nullable=False),
        sa.Column("tile_ix", sa.Integer(), nullable=False),
        sa.Column("tile_iy", sa.Integer(), nullable=False),
        sa.Column("n_tours", sa.Integer(), nullable=False),
        sa.Column("confidence", sa.Float(), nullable=False),
        sa.ForeignKeyConstraint(
            ["release_id"],
            ["map_releases.id"],
            name=op.f("fk_map_features_release_id_map_releases"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_map_features")),
    )
    with op.batch_alter_table("map_features", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_map_features_feature_id"), ["feature_id"], unique=False)
        batch_op.create_index("ix_map_features_release_category", ["release_id", "category"], unique=False)
        batch_op.create_index(batch_op.f("ix_map_features_release_id"), ["release_id"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("map_features", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_map_features_release_id"))
        batch_op.drop_index("ix_map_features_release_category")
        batch_op.drop_index(batch_op.f("ix_map_features_feature_id"))

    op.drop_table("map_features")
    with op.batch_alter_table("tour_observations", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_tour_observations_tour_pk"))
        batch_op.drop_index(batch_op.f("ix_tour_observations_tile_pk"))

    op.drop_table("tour_observations")
    with op.batch_alter_table("tile_fusions", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_tile_fusions_tile_pk"))

    op.drop_table("tile_fusions")
    with op.batch_alter_table("map_releases", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_map_releases_status"))

    op.drop_table("map_releases")
    with op.batch_alter_table("tours", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_tours_content_sha256"))

    op.drop_table("tours")
    with op.batch_alter_table("tiles", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_tiles_state"))

    op.drop_table("tiles")
    op.drop_table("rejected_inputs")
    op.drop_table("regions")
    op.drop_table("model_versions")
