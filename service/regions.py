"""Regions (cities) of the service: configuring one, listing them, its tile grid and its age rule.

Each function is one transaction over :mod:`db.queries`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from sqlalchemy.orm import Session, sessionmaker

from db import queries as q
from db.models import Region
from pipeline.change.config import FreshnessConfig
from pipeline.core.tiles import TileGrid
from pipeline.ingest.regions import RegionSpec, configured_region

#: The name of a database's first region when ingest creates it (as every database before
#: migration 0004 named its only region); later auto-created regions are named after their UTM
#: zone (:func:`pipeline.ingest.regions.utm_zone_name`).
DEFAULT_REGION = "default"


#: The settings key of :func:`auto_create_regions` (default: on, today's behaviour).
AUTO_CREATE_REGIONS = "auto_create_regions"


def grid_of(region: Region) -> TileGrid:
    return TileGrid(region.crs, region.tile_size_m, region.resolution_m, region.halo_px)


def region_spec(region: Region) -> RegionSpec:
    return RegionSpec(
        region.name,
        region.crs,
        (region.lon_min_deg, region.lat_min_deg, region.lon_max_deg, region.lat_max_deg),
        region.auto_created,
    )


def add_region(
    sessions: sessionmaker[Session],
    name: str,
    lonlat_bounds_deg: tuple[float, float, float, float],
    crs: str | None = None,
    grid: TileGrid | None = None,
) -> Region:
    """Configure a city: a region with an explicit lon/lat box (CRS default: its UTM zone).
    Raises ``ValueError`` for a bad box or CRS, or a name already taken."""
    spec = configured_region(name, lonlat_bounds_deg, crs)
    g = grid or TileGrid(spec.crs)
    with sessions.begin() as session:
        if q.get_region(session, name) is not None:
            raise ValueError(f"region {name!r} already exists")
        return q.create_region(
            session, spec.name, spec.crs, spec.lonlat_bounds_deg, g.tile_size_m, g.resolution_m, g.halo_px
        )


def list_regions(sessions: sessionmaker[Session]) -> list[Region]:
    with sessions() as session:
        return q.list_regions(session)


def region_names(sessions: sessionmaker[Session], only: str | None = None) -> list[str]:
    """The regions a release command works on: ``only`` (``ValueError`` if unknown), else all,
    in creation order."""
    names = [r.name for r in list_regions(sessions)]
    if only is None:
        return names
    if only not in names:
        raise ValueError(f"no region {only!r} (regions: {', '.join(names) or 'none yet'})")
    return [only]


def auto_create_regions(sessions: sessionmaker[Session]) -> bool:
    """Whether ingest creates a region for a tour that lies in none (else rejects the tour)."""
    with sessions() as session:
        return bool(q.get_setting(session, AUTO_CREATE_REGIONS, True))


def set_auto_create_regions(sessions: sessionmaker[Session], enabled: bool) -> None:
    with sessions.begin() as session:
        q.set_setting(session, AUTO_CREATE_REGIONS, enabled)


def set_region_freshness(
    sessions: sessionmaker[Session], name: str, overrides: Sequence[str], reset: bool = False
) -> FreshnessConfig:
    """Change a region's age rule by ``NAME=VALUE`` overrides (none: only show it; ``reset``: back
    to the defaults first). Stores the fields that differ from the defaults; returns the rule."""
    with sessions.begin() as session:
        region = q.get_region(session, name, lock=True)
        if region is None:
            raise ValueError(f"no region {name!r}")
        config = FreshnessConfig() if reset else freshness_of(region)
        config = config.with_overrides(list(overrides))
        if overrides or reset:
            defaults = FreshnessConfig().to_json()
            q.set_region_freshness(session, region, {k: v for k, v in config.to_json().items() if defaults[k] != v})
        return config


def freshness_of(region: Region) -> FreshnessConfig:
    """The region's age rule (its stored settings over the defaults)."""
    return FreshnessConfig.from_json(region.freshness)


@dataclass(frozen=True, slots=True)
class RegionSummary:
    """One region as ``gnmap regions`` lists it: its box (WGS84 degrees), tours and releases."""

    name: str
    crs: str
    auto_created: bool
    lonlat_bounds_deg: tuple[float, float, float, float]
    n_tours: int
    n_releases: int


def region_summaries(sessions: sessionmaker[Session]) -> list[RegionSummary]:
    """Every region, in creation order."""
    with sessions() as session:
        return [
            RegionSummary(
                r.name,
                r.crs,
                r.auto_created,
                (r.lon_min_deg, r.lat_min_deg, r.lon_max_deg, r.lat_max_deg),
                q.count_tours(session, r.id),
                len(q.list_releases(session, r.id)),
            )
            for r in q.list_regions(session)
        ]
