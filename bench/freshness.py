"""The freshness benchmark (``gnmap bench freshness``): does the map follow the world when roads change?

A procedural city gets a set of changes of every kind (:mod:`pipeline.sim.changes`) at one time;
tours arrive before (about ``tours_per_tile`` per tile) and after it, one an hour, each simulated
from the world at its start. Three questions, each with its own numbers:

* **Detection and latency**, per change kind: after each post-change tour that passed the changed
  place, the change test (:mod:`pipeline.change.detect`) runs on the tiles around it with the
  tours so far; a change is detected once a reported change of its class meets its place (2 m).
  The latency is the number of post-change tours over the place by then. Against it stands the
  bound ``ln(N) / I`` (Lorden 1971): ``ln(N)`` the threshold the tile's test used (its false-change
  budget), ``I`` the Kullback-Leibler divergence of the post- from the pre-change law per tour, from
  the rates the test estimated there (a move: both places; a closure: all its elements). A change
  is correctly dated when its true time lies between the reported ``before`` and ``since``.
* **False changes**, on the same city unchanged with the same tours: nights of 24 tours; at each
  of the last ``false_nights`` nights the test runs on the tiles that night's tours touched, and a
  change that the night before did not list is a false change (an operator would get an event).
  Reported per km^2 and night.
* **The map after the change**: the changed tiles (those whose proper area meets a changed place)
  fused from every tour by today's fusion (every tour counts the same) and by time-aware fusion,
  against the map fused from the post-change tours only, scored against the new world; and the
  unchanged tiles by both, against the same ground truth.
* **Stability**, on the unchanged city: each of the last nights published as a full release on
  the previous night's; the features that keep their id and geometry, and the diff's noise.

Frames: CRS metres of the city. Everything is seeded.

About 640 lines: the four measurements share one simulated scenario and one report (a table per
measurement and a summary per tour source); apart, each would re-simulate or re-read the others'.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from pipeline.align.correction import apply_corrections
from pipeline.align.estimator import align_tours
from pipeline.change.config import FreshnessConfig
from pipeline.change.detect import Rates, TileChange, detect_tile_changes, tile_statistics
from pipeline.core.elements import VectorMap, element_geometry
from pipeline.core.projection import Projector, project_to_world
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.core.tours import WorldTour
from pipeline.eval.evaluate import EvaluationResult, evaluate_maps, percent_cell
from pipeline.fusion.base import FusionMethod
from pipeline.ingest.gnmap_tour import parse_tour, tour_to_json
from pipeline.raster.observations import TileObservations, observe_tile, tours_by_tile
from pipeline.release.builder import build_full_release, tile_inputs
from pipeline.release.changes import ChangeRow
from pipeline.release.diff import diff_releases
from pipeline.release.publish import FeatureRow
from pipeline.sim.changes import (
    ALL_KINDS,
    ChangeKind,
    WorldChange,
    apply_changes,
    change_time_between,
    plan_changes,
    simulate_tours_over_time,
)
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.families import FAMILIES
from pipeline.sim.maps.loading import load_road_map
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.maps.road_map import RoadMap
from pipeline.sim.routes import routes_covering

#: A reported change matches a true one when its outline is this close to the changed place, metres.
MATCH_M = 2.0
#: Post-change tours over a place the detection is followed for.
MAX_LATENCY = 40
#: Tours per night (one an hour).
TOURS_PER_NIGHT = 24
#: Seeds of the benchmark cities: seeds no training run and no other benchmark draws.
FRESHNESS_CITY_SEEDS: tuple[int, ...] = (31337, 27182)


@dataclass(frozen=True, slots=True)
class FreshnessScenario:
    """A city, its changes and its tours.

    Attributes:
        name: label for reports.
        road_map: the world before the changes.
        seed: seeds the changes' placement and the tours.
        tours_per_tile: tours per tile before the change (a mean): enough for the test to know the
            state before (its threshold ``h`` needs about ``h`` misses or ``h / 2.6`` hits).
        after_factor: tours after the change, as a multiple of the tours before.
        per_kind: changes of each kind.
        simulator: the tours' noise (the default).
    """

    name: str
    road_map: RoadMap
    seed: int
    tours_per_tile: float = 15.0
    after_factor: float = 2.0
    per_kind: int = 2
    simulator: SimulatorConfig = field(default_factory=SimulatorConfig)


@dataclass(frozen=True, slots=True)
class ChangeOutcome:
    """What the test made of one true change.

    Attributes:
        kind: the change's kind.
        passes_after: post-change tours that passed the place (up to the benchmark's maximum).
        latency: post-change tours over the place when first detected (None: not detected).
        reported_kinds: the kinds of the reported changes that matched it then.
        bound: the least mean latency a test at the tile's threshold can have, ``ln(N) / I``, in
            post-change tours (None: not detected, or no rates to compute it from).
        dated: the true change time lies within a matching report's [before, since].
    """

    kind: ChangeKind
    passes_after: int
    latency: int | None
    reported_kinds: tuple[str, ...] = ()
    bound: float | None = None
    dated: bool | None = None


@dataclass(slots=True)
class FreshnessResult:
    """One scenario's numbers (see the module docstring)."""

    scenario: str
    area_km2: float
    n_tours_before: int
    n_tours_after: int
    outcomes: list[ChangeOutcome]
    false_changes: int
    false_nights: int
    listed_at_end: int
    maps_changed: dict[str, EvaluationResult]
    maps_unchanged: dict[str, EvaluationResult]
    n_changed_tiles: int
    seconds: dict[str, float]
    stability: list[NightStability] = field(default_factory=list)
    drawn_old: dict[str, int] = field(default_factory=dict)
    #: (of the changes the time-aware release lists, those its map still draws the old way; how
    #: many it lists): the issue's "after detection, 0 changed places drawn the old way"
    listed_drawn_old: tuple[int, int] = (0, 0)

    @property
    def false_per_10km2_night(self) -> float:
        return 10.0 * self.false_changes / max(self.area_km2 * self.false_nights, 1e-12)

    def as_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "area_km2": self.area_km2,
            "n_tours_before": self.n_tours_before,
            "n_tours_after": self.n_tours_after,
            "outcomes": [
                {
                    "kind": o.kind.value,
                    "passes_after": o.passes_after,
                    "latency": o.latency,
                    "reported": o.reported_kinds,
                    "bound": None if o.bound is None else round(o.bound, 2),
                    "dated": o.dated,
                }
                for o in self.outcomes
            ],
            "false_changes": self.false_changes,
            "false_nights": self.false_nights,
            "listed_at_end": self.listed_at_end,
            "false_per_10km2_night": self.false_per_10km2_night,
            "maps_changed": {k: v.as_dict() for k, v in self.maps_changed.items()},
            "maps_unchanged": {k: v.as_dict() for k, v in self.maps_unchanged.items()},
            "n_changed_tiles": self.n_changed_tiles,
            "stability": [
                {
                    "n_parent": n.n_parent,
                    "kept": n.kept,
                    "noise": n.noise,
                    "n_parent_map": n.n_parent_map,
                    "kept_map": n.kept_map,
                    "noise_map": n.noise_map,
                }
                for n in self.stability
            ],
            "changed_places_drawn_old": self.drawn_old,
            "listed_changes_drawn_old": list(self.listed_drawn_old),
            "seconds": self.seconds,
        }


def freshness_scenarios(
    quick: bool = False,
    maps: Sequence[str] = (),
    families: Sequence[str] = (),
    after_factor: float = 2.0,
    tours_per_tile: float = 15.0,
) -> list[FreshnessScenario]:
    """The benchmark cities: 800 m square (400 m and one city with ``quick``), or the ``maps``
    (:func:`pipeline.sim.maps.loading.load_road_map` specs: a real map, another source's format),
    each with the default noise and, for every name in ``families``, that noise family's held-out
    setting (:data:`pipeline.sim.families.FAMILIES`: a tour source the defaults do not describe).
    ``after_factor``: tours after the change per tour before it (a map whose routes pass each
    place rarely needs more to follow a change over :data:`MAX_LATENCY` passes);
    ``tours_per_tile``: tours per tile before the change, a mean over the tiles."""
    if not (after_factor > 0 and tours_per_tile > 0):
        raise ValueError("after_factor and tours_per_tile must be > 0")
    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        raise ValueError(f"unknown noise family {unknown[0]!r}; expected one of {', '.join(FAMILIES)}")
    if maps:
        cities = [(m.name, m, FRESHNESS_CITY_SEEDS[0]) for m in map(load_road_map, maps)]
    else:
        size = 400.0 if quick else 800.0
        seeds = FRESHNESS_CITY_SEEDS[:1] if quick else FRESHNESS_CITY_SEEDS
        cities = [(f"procedural-{s}", generate_city(CityConfig(seed=s, size_m=(size, size))), s) for s in seeds]
    out = []
    for name, road_map, seed in cities:
        if not families:
            out.append(FreshnessScenario(name, road_map, seed, tours_per_tile, after_factor))
        for family in families:
            noise = FAMILIES[family].held_out_config()
            out.append(
                FreshnessScenario(f"{name} / {family}", road_map, seed, tours_per_tile, after_factor, simulator=noise)
            )
    return out


def simulate_scenario(
    scenario: FreshnessScenario, changed: bool = True, aligned: bool = True, n_tours: int | None = None
) -> tuple[list[WorldChange], list[WorldTour], int, Projector]:
    """(the changes, the tours in time order through the public record format, projected; how
    many came before the change, the projector). ``changed=False``: the same tours on the
    unchanged world (the changes are still returned, for reference). ``aligned``: pose-corrected
    against each other, as the service's nightly rebuild does. ``n_tours``: instead of
    ``after_factor`` times as many after the change as before."""
    config = replace(scenario.simulator, tour_interval_s=3600.0)
    n_before = routes_covering(scenario.road_map, scenario.tours_per_tile, config)
    at_ns = change_time_between(config, scenario.seed, n_before)
    changes = plan_changes(scenario.road_map, scenario.seed, at_ns, ALL_KINDS, scenario.per_kind, strict=False)
    n = n_before + round(scenario.after_factor * n_before) if n_tours is None else n_tours
    sims = simulate_tours_over_time(scenario.road_map, changes if changed else [], config, n, scenario.seed)
    projector = Projector(scenario.road_map.crs)
    world = [project_to_world(parse_tour(tour_to_json(s.tour), file=f"<{scenario.name}>"), projector) for s in sims]
    if aligned:
        world = apply_corrections(world, align_tours(world))
    return changes, world, n_before, projector


def _passed(tour: WorldTour, place: shapely.Geometry) -> bool:
    return any(shapely.intersects(shapely.Polygon(f), place) for f in tour.footprints_xy_m if len(f) >= 3)


def _subset(obs: TileObservations, keep: set[str]) -> TileObservations:
    """The observations of the tours in ``keep``."""
    return obs.subset(np.array([i for i, t in enumerate(obs.tour_ids) if t in keep], dtype=np.intp))


def _keys_meeting(grid: TileGrid, geom: shapely.Geometry, with_halo: bool) -> list[TileKey]:
    x0, y0, x1, y1 = shapely.bounds(geom)
    s = grid.tile_size_m
    keys = [
        TileKey(grid.crs, ix, iy)
        for ix in range(int(np.floor((x0 - grid.halo_m) / s)), int(np.floor((x1 + grid.halo_m) / s)) + 1)
        for iy in range(int(np.floor((y0 - grid.halo_m) / s)), int(np.floor((y1 + grid.halo_m) / s)) + 1)
    ]
    return [k for k in keys if shapely.intersects(shapely.box(*grid.bounds_xy_m(k, with_halo=with_halo)), geom)]


def detection_outcomes(
    changes: Sequence[WorldChange],
    world: Sequence[WorldTour],
    n_before: int,
    grid: TileGrid,
    config: FreshnessConfig,
    max_latency: int = MAX_LATENCY,
) -> list[ChangeOutcome]:
    """Per true change: after each post-change tour over its place (up to ``max_latency``), the
    change test on the tiles around it with the tours so far (module docstring)."""
    index = tours_by_tile(world, grid)
    out = []
    for change in changes:
        place = shapely.buffer(change.where_xy_m(), MATCH_M)
        keys = [k for k in _keys_meeting(grid, place, with_halo=False) if k in index]
        observed = {k: observe_tile(index[k], k, grid) for k in keys}
        before = {t.tour_id for t in world[:n_before]}
        passing = [t.tour_id for t in world[n_before:] if _passed(t, place)][:max_latency]
        latency, reported, bound, dated = None, (), None, None
        for m in range(1, len(passing) + 1):
            # every post-change tour up to the m-th that passed the place
            last = next(i for i, t in enumerate(world) if t.tour_id == passing[m - 1])
            keep = before | {t.tour_id for t in world[n_before : last + 1]}
            found = [
                (k, c)
                for k, obs in observed.items()
                for c in detect_tile_changes(_subset(obs, keep), grid, config).changes
                if c.category is change.category and shapely.intersects(shapely.Polygon(c.outline_xy_m), place)
            ]
            if found:
                latency, reported = m, tuple(sorted({c.kind.value for _, c in found}))
                dated = any(c.before_ns < change.at_ns <= c.since_ns for _, c in found)
                h, rates = tile_statistics(_subset(observed[found[0][0]], keep), grid, config)
                bound = h / _information_nats(change, rates[change.category])
                break
        out.append(ChangeOutcome(change.kind, len(passing), latency, reported, bound, dated))
    return out


def _kl_nats(a: float, b: float) -> float:
    """Kullback-Leibler divergence of Bernoulli(a) from Bernoulli(b), nats."""
    return a * math.log(a / b) + (1 - a) * math.log((1 - a) / (1 - b))


def _information_nats(change: WorldChange, rates: Rates) -> float:
    """``I`` per post-change tour over the place: the divergence of the post- from the pre-change law
    of every element that goes (``q`` after, ``p`` before) or comes (``p`` after, ``q`` before)."""
    removal, addition = _kl_nats(rates.q, rates.p), _kl_nats(rates.p, rates.q)
    return len(change.removed) * removal + len(change.added) * addition


def false_changes(
    world: Sequence[WorldTour], grid: TileGrid, config: FreshnessConfig, nights: int
) -> tuple[int, list[TileChange], int]:
    """(changes new at each of the last ``nights`` nights on an unchanged world, summed; them; the
    changes listed after the last night: every one is false, the world did not change)."""
    index = tours_by_tile(world, grid)
    observed = {k: observe_tile(v, k, grid) for k, v in sorted(index.items())}
    n_nights = len(world) // TOURS_PER_NIGHT
    first = max(1, n_nights - nights)
    upto = {t.tour_id for t in world[: first * TOURS_PER_NIGHT]}
    listed = {k: detect_tile_changes(_subset(obs, upto), grid, config).changes for k, obs in observed.items()}
    found: list[TileChange] = []
    for night in range(first, n_nights):
        new_tours = {t.tour_id for t in world[night * TOURS_PER_NIGHT : (night + 1) * TOURS_PER_NIGHT]}
        upto |= new_tours
        for key, obs in observed.items():
            if not new_tours.intersection(obs.tour_ids):
                continue  # nothing new here tonight: last night's result stands
            tonight = detect_tile_changes(_subset(obs, upto), grid, config).changes
            for c in tonight:
                outline = shapely.Polygon(c.outline_xy_m)
                if not any(
                    p.category is c.category and shapely.intersects(shapely.Polygon(p.outline_xy_m), outline)
                    for p in listed[key]
                ):
                    found.append(c)
            listed[key] = tonight
    return len(found), found, sum(len(v) for v in listed.values())


@dataclass(frozen=True, slots=True)
class NightStability:
    """One night of new tours on the unchanged city, release against its parent.

    Attributes:
        n_parent: the parent's features (map and provisional layers together).
        kept: of them, those the release has with the same id and geometry within ``KEEP_M``.
        noise: features the diff reports added, removed or moved (more than 5 cm): all of it is
            re-fusion noise, the world did not change.
        n_parent_map, kept_map, noise_map: the same for the map layer alone (what a downstream
            user of the map sees; a feature that drops to the provisional layer left the map).
    """

    n_parent: int
    kept: int
    noise: int
    n_parent_map: int = 0
    kept_map: int = 0
    noise_map: int = 0

    @property
    def kept_share(self) -> float:
        return self.kept / max(self.n_parent, 1)

    @property
    def noise_share(self) -> float:
        return self.noise / max(self.n_parent, 1)


#: A feature of an unchanged place "keeps its geometry" within this, metres (the issue's target).
KEEP_M = 0.5


def stability(
    world: Sequence[WorldTour], grid: TileGrid, method: FusionMethod, config: FreshnessConfig, nights: int
) -> list[NightStability]:
    """The last ``nights`` nights of ``world`` (unchanged), each published as a full release on the
    previous night's (:func:`pipeline.release.builder.build_full_release`, tiles fused again only
    where the night's tours reached, as the service's cache does), against its parent."""
    n_nights = len(world) // TOURS_PER_NIGHT
    first = max(1, n_nights - nights)
    cache: dict[tuple[TileKey, tuple[str, ...]], Any] = {}
    parent = build_full_release(
        tile_inputs(world[: first * TOURS_PER_NIGHT], grid), grid, method, freshness=config, cache=cache
    )
    out = []
    for night in range(first + 1, n_nights + 1):
        tiles = tile_inputs(world[: night * TOURS_PER_NIGHT], grid)
        release = build_full_release(tiles, grid, method, parent=parent, freshness=config, cache=cache)
        both = _night_stability(parent.features, release.features)
        in_map = _night_stability(
            [r for r in parent.features if not r.provisional], [r for r in release.features if not r.provisional]
        )
        out.append(NightStability(*both, *in_map))
        parent = release
    return out


def _night_stability(parent: Sequence[FeatureRow], release: Sequence[FeatureRow]) -> tuple[int, int, int]:
    """(the parent's features, those kept with their id and geometry within ``KEEP_M``, the diff's
    added, removed and moved ones)."""
    diff = diff_releases([(r.feature_id, r.element()) for r in parent], [(r.feature_id, r.element()) for r in release])
    moved_far = {m.feature_id for m in diff.moved if m.max_displacement_m > KEEP_M}
    kept = len(diff.unchanged) + len(diff.moved) - len(moved_far)
    return len(parent), kept, len(diff.added) + len(diff.removed) + len(diff.moved)


def _map_results(
    scenario: FreshnessScenario,
    changes: Sequence[WorldChange],
    world: Sequence[WorldTour],
    n_before: int,
    grid: TileGrid,
    method: FusionMethod,
    config: FreshnessConfig,
) -> tuple[dict[str, EvaluationResult], dict[str, EvaluationResult], int, dict[str, int], tuple[int, int]]:
    """The changed and the unchanged tiles: the published map (:func:`pipeline.release.builder.build_full_release`)
    of every tour without the change test (today's fusion), with it (time-aware), and of the post-change
    tours only; per map, the changed places it still draws the old way (:func:`_drawn_old`); and of
    the changes the time-aware release lists (a listed change of the class meets the place), those
    its map still draws the old way, and how many it lists."""
    gt = apply_changes(scenario.road_map, changes, max((c.at_ns for c in changes), default=0)).elements
    places = shapely.union_all([shapely.buffer(c.where_xy_m(), MATCH_M) for c in changes])
    changed_keys = set(_keys_meeting(grid, places, with_halo=False))
    variants = {
        "today (every tour)": (list(world), FreshnessConfig(detect=False)),
        "time-aware": (list(world), config),
        "post-change tours only": (list(world[n_before:]), FreshnessConfig(detect=False)),
    }
    maps: dict[str, VectorMap] = {}
    listed: list[WorldChange] = []
    for label, (tours, cfg) in variants.items():
        release = build_full_release(tile_inputs(tours, grid), grid, method, freshness=cfg)
        maps[label] = release.map(label)
        if label == "time-aware":
            listed = [c for c in changes if _listed(c, release.changes)]
    all_keys = set(tours_by_tile(world[n_before:], grid))
    unchanged_keys = all_keys - changed_keys
    on_changed = {k: evaluate_maps(m, gt, grid, tiles=sorted(changed_keys & all_keys)) for k, m in maps.items()}
    on_unchanged = {
        k: evaluate_maps(maps[k], gt, grid, tiles=sorted(unchanged_keys)) for k in ("today (every tour)", "time-aware")
    }
    old_way = {k: sum(_drawn_old(c, m) for c in changes) for k, m in maps.items()}
    listed_old = (sum(_drawn_old(c, maps["time-aware"]) for c in listed), len(listed))
    return on_changed, on_unchanged, len(changed_keys & all_keys), old_way, listed_old


def _listed(change: WorldChange, rows: Sequence[ChangeRow]) -> bool:
    """A release's change rows list ``change``: one of its class meets its place (within ``MATCH_M``)."""
    place = shapely.buffer(change.where_xy_m(), MATCH_M)
    return any(r.category == change.category.value and shapely.intersects(r.outline, place) for r in rows)


def _drawn_old(change: WorldChange, published: VectorMap) -> bool:
    """The map still draws what the change removed: features of its class run along at least half
    of the old geometry's changed part, nearer to it than to the new one.

    The changed part is where the old geometry lies more than ``KEEP_M`` from the change's new
    geometry of its class (a moved stretch of a long curb: the stretch, not the curb, whose
    unchanged rest any map draws; a removal: all of it). A feature runs along it when it lies
    within half the changed part's distance to the new geometry (a feature on the new course is
    farther), at most ``2 x KEEP_M`` (1 m)."""
    for gone in change.removed:
        shape = element_geometry(gone)
        old = shape.boundary if gone.category.is_polygon else shape
        within = 2 * KEEP_M
        new = [element_geometry(e) for e in change.added if e.category is gone.category]
        if new:
            moved_to = shapely.union_all(new)
            old = shapely.difference(old, shapely.buffer(moved_to, KEEP_M))
            if shapely.length(old) <= 0:
                continue  # moved by less than the metric's tolerance: either drawing is right
            within = min(within, 0.5 * float(shapely.distance(old, moved_to)))
        near = [
            element_geometry(e)
            for e in published.elements
            if e.category is gone.category and shapely.distance(element_geometry(e), old) < 2 * KEEP_M
        ]
        if not near:
            continue
        covered = shapely.intersection(old, shapely.buffer(shapely.union_all(near), within))
        if shapely.length(covered) >= 0.5 * shapely.length(old):
            return True
    return False


def _area_km2(road_map: RoadMap) -> float:
    """The map's extent (the bounding box of its elements), km^2."""
    xy = np.concatenate([e.xy_m for e in road_map.elements.elements])
    (x0, y0), (x1, y1) = xy.min(axis=0), xy.max(axis=0)
    return float((x1 - x0) * (y1 - y0) / 1e6)


def run_freshness(
    scenarios: Sequence[FreshnessScenario],
    method: FusionMethod,
    config: FreshnessConfig | None = None,
    *,
    false_nights: int = 4,
    stability_nights: int = 3,
    with_maps: bool = True,
    log: Callable[[str], None] = print,
) -> list[FreshnessResult]:
    """Run every scenario (module docstring)."""
    config = config or FreshnessConfig()
    out = []
    for scenario in scenarios:
        seconds: dict[str, float] = {}
        t0 = time.perf_counter()
        changes, world, n_before, _ = simulate_scenario(scenario)
        # the unchanged city gets enough tours for ``false_nights`` nights after a day of history
        n_unchanged = max(2 * n_before, (false_nights + 2) * TOURS_PER_NIGHT)
        _, unchanged_world, _, _ = simulate_scenario(scenario, changed=False, n_tours=n_unchanged)
        seconds["simulate"] = time.perf_counter() - t0
        grid = TileGrid(scenario.road_map.crs)
        log(f"[{scenario.name}] {len(changes)} changes, {n_before} tours before, {len(world) - n_before} after")
        t0 = time.perf_counter()
        outcomes = detection_outcomes(changes, world, n_before, grid, config)
        seconds["detect"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        n_false, _, listed_at_end = false_changes(unchanged_world, grid, config, false_nights)
        seconds["false_changes"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        on_changed, on_unchanged, n_changed, old_way, listed_old = (
            _map_results(scenario, changes, world, n_before, grid, method, config)
            if with_maps
            else ({}, {}, 0, {}, (0, 0))
        )
        seconds["maps"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        steady = stability(unchanged_world, grid, method, config, stability_nights) if with_maps else []
        seconds["stability"] = time.perf_counter() - t0
        area_km2 = _area_km2(scenario.road_map)
        nights = min(false_nights, len(unchanged_world) // TOURS_PER_NIGHT - 1)
        out.append(
            FreshnessResult(
                scenario.name,
                area_km2,
                n_before,
                len(world) - n_before,
                outcomes,
                n_false,
                nights,
                listed_at_end,
                on_changed,
                on_unchanged,
                n_changed,
                {k: round(v, 1) for k, v in seconds.items()},
                steady,
                old_way,
                listed_old,
            )
        )
        log(f"[{scenario.name}] {markdown_report(out[-1:])}")
    return out


def markdown_report(results: Sequence[FreshnessResult]) -> str:
    """Per change kind: detected, median latency against the median bound ``ln(N) / I`` and their
    ratio, correctly dated; the false changes; the maps."""
    lines = [
        f"| change | changes | detected (<= {MAX_LATENCY} tours) | median latency (tours) | median bound ln(N)/I |"
        " latency / bound | correctly dated | reported as |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    outcomes = [o for r in results for o in r.outcomes]
    for kind in [*ALL_KINDS, None]:
        mine = [o for o in outcomes if kind is None or o.kind is kind]
        if not mine:
            continue
        ever = [o for o in mine if o.latency is not None]
        lat = [float(o.latency) for o in ever if o.latency is not None]
        bounds = [o.bound for o in ever if o.bound is not None]
        as_kinds = sorted({k for o in ever for k in o.reported_kinds})
        median_lat = float(np.median(lat)) if lat else float("nan")
        median_bound = float(np.median(bounds)) if bounds else float("nan")
        ratio = f"{median_lat / median_bound:.2f}" if lat and bounds else "-"
        dated = sum(1 for o in ever if o.dated)
        lines.append(
            f"| {'all' if kind is None else kind.value} | {len(mine)} | {len(ever)} | {median_lat:.1f} |"
            f" {median_bound:.1f} | {ratio} | {dated} of {len(ever)} | {', '.join(as_kinds) or '-'} |"
        )
    if len(results) > 1:
        lines += [
            "",
            "| city / tour source | changes | detected | median latency / bound | correctly dated |",
            "|---|---:|---:|---:|---:|",
        ]
        for r in results:
            ever = [o for o in r.outcomes if o.latency is not None]
            ratios = [o.latency / o.bound for o in ever if o.latency is not None and o.bound]
            ratio = f"{float(np.median(ratios)):.2f}" if ratios else "-"
            dated = sum(1 for o in ever if o.dated)
            lines.append(f"| {r.scenario} | {len(r.outcomes)} | {len(ever)} | {ratio} | {dated} of {len(ever)} |")
    lines += [
        "",
        "| city | area km^2 | nights | false changes | per 10 km^2 and night | listed after the last night |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        rate = f"{r.false_per_10km2_night:.1f}"
        lines.append(
            f"| {r.scenario} | {r.area_km2:.2f} | {r.false_nights} | {r.false_changes} | {rate} | {r.listed_at_end} |"
        )
    if any(r.stability for r in results):
        lines += [
            "",
            f"| city | nights | features | kept id and geometry (within {KEEP_M} m) | diff noise |"
            " map layer only: features | kept | diff noise |",
            "|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for r in results:
            if r.stability:
                n = sum(s.n_parent for s in r.stability)
                kept = sum(s.kept for s in r.stability) / max(n, 1)
                noise = sum(s.noise for s in r.stability) / max(n, 1)
                n_map = sum(s.n_parent_map for s in r.stability)
                kept_map = sum(s.kept_map for s in r.stability) / max(n_map, 1)
                noise_map = sum(s.noise_map for s in r.stability) / max(n_map, 1)
                lines.append(
                    f"| {r.scenario} | {len(r.stability)} | {n} | {100 * kept:.1f} % | {100 * noise:.1f} % |"
                    f" {n_map} | {100 * kept_map:.1f} % | {100 * noise_map:.1f} % |"
                )
    if any(r.maps_changed for r in results):
        lines += [
            "",
            "| city | tiles | map | F1 changed tiles | F1 unchanged tiles | changed places drawn the old way |"
            " listed changes drawn the old way |",
            "|---|---:|---|---:|---:|---:|---:|",
        ]
        for r in results:
            for label, res in r.maps_changed.items():
                other = r.maps_unchanged.get(label)
                old = r.drawn_old.get(label)
                n_old, n_listed = r.listed_drawn_old
                lines.append(
                    f"| {r.scenario} | {r.n_changed_tiles} | {label} | {percent_cell(res.pixel.F1)} |"
                    f" {percent_cell(other.pixel.F1) if other else '-'} |"
                    f" {'-' if old is None else f'{old} of {len(r.outcomes)}'} |"
                    f" {f'{n_old} of {n_listed}' if label == 'time-aware' else '-'} |"
                )
    return "\n".join(lines)


def write_freshness(
    results: Sequence[FreshnessResult],
    config: FreshnessConfig,
    out_dir: Path,
    command: str = "gnmap bench freshness",
) -> tuple[Path, Path]:
    """``freshness.json`` and ``freshness.md`` in ``out_dir``; ``command``: the command line that
    made them (the file's title)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    js = out_dir / "freshness.json"
    js.write_text(json.dumps({"config": config.to_json(), "results": [r.as_dict() for r in results]}, indent=1))
    md = out_dir / "freshness.md"
    md.write_text(
        f"# Freshness benchmark (`{command}`)\n\n"
        f"Age rule: `{json.dumps(config.to_json())}`\n\n" + markdown_report(results) + "\n"
    )
    return js, md
