"""Fit a fusion method's confidence model on the validation cities (``gnmap models calibrate``).

The validation scenarios (:func:`bench.suite.validation_scenarios`: two unseen
procedural cities at two noise levels), each at full and at thin coverage, are built into a
release by the release builder (:func:`pipeline.release.builder.build_full_release`, the path the
service publishes) with the method's raw scores; every published element is labelled real or not
by MapTR's Chamfer rule within 1.0 m (:func:`pipeline.eval.evaluate.labelled_elements`, per tile,
as the quality table's calibration error scores it), a logistic regression per category is
fitted (:func:`pipeline.fusion.confidence.fit_logistic`), and each category's publish threshold
is the one of :data:`THRESHOLDS` whose release (the fused tiles calibrated, then published again
by the builder) has the best pixel F1 averaged over the scenarios. No test city is used: the
quality table stays a test of the result.

The service calibrates each tile's pieces before stitching (a stitched feature's confidence is
the length-weighted mean of its pieces'); the fit sees the published features per tile, whose
raw score is that same mean of the raw scores. The two agree where the pieces of a feature agree.

Which features the regression uses is chosen by how well it transfers: for each of
:data:`FEATURE_SETS`, it is fitted on all scenarios but one and its calibration error measured
on the one left out, in turn; the set with the lowest mean held-out error is fitted on all of
them. (A feature that only describes the validation cities, such as how long their lines are,
lowers the error on the data it was fitted on but not on a city it was not.)
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from shapely.geometry.base import BaseGeometry

from bench.quality import Scenario, footprint_union, simulate_world_tours
from pipeline.align.correction import apply_corrections
from pipeline.align.estimator import align_tours
from pipeline.change.config import FreshnessConfig
from pipeline.core.elements import CATEGORIES, Category, MapElement, VectorMap
from pipeline.core.tiles import TileGrid, TileKey
from pipeline.core.tours import WorldTour
from pipeline.eval.calibration import expected_calibration_error
from pipeline.eval.evaluate import evaluate_maps, labelled_elements
from pipeline.eval.metric import f1_score
from pipeline.fusion.base import FusionMethod
from pipeline.fusion.confidence import (
    FEATURES,
    ClassCalibration,
    ConfidenceModel,
    category_indices,
    element_features,
    fit_logistic,
    is_published,
)
from pipeline.raster.payloads import payload_json
from pipeline.release.builder import FusedOutput, build_full_release, tile_inputs

#: Candidate publish thresholds (0: publish everything).
THRESHOLDS: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
#: Mean tours per tile of the thin-coverage copy of each validation scenario.
THIN_TOURS_PER_TILE = 2.0
#: Candidate feature sets (subsets of :data:`pipeline.fusion.confidence.FEATURES`; the others get
#: weight 0): all of them, all but the size, and the raw score alone (Platt scaling).
FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "all": FEATURES,
    "without size": tuple(f for f in FEATURES if f != "log_size"),
    "score only": ("bias", "logit_score"),
}


#: What the builder's fusion cache holds: fused tiles by (tile, its tours' ids).
_Cache = dict[tuple[TileKey, tuple[str, ...]], FusedOutput]


@dataclass(slots=True)
class _Fused:
    """One scenario's raw release and what it was built from (to publish it again calibrated)."""

    name: str
    pred: VectorMap
    gt: VectorMap
    grid: TileGrid
    scope: BaseGeometry
    tiles: dict[TileKey, list[WorldTour]]
    cache: _Cache

    def calibrated(self, model: ConfidenceModel, method: FusionMethod) -> list[MapElement]:
        """Every feature of these tiles' release with ``model``'s confidence, map and provisional
        layer together (published again from the fused tiles: no tile is fused twice). A publish
        threshold only splits these into the two layers."""
        cache = {k: _calibrated(f, model, self.grid.crs) for k, f in self.cache.items()}
        release = build_full_release(self.tiles, self.grid, method, thresholds={}, cache=cache)
        return release.map().elements


def _calibrated(fused: FusedOutput, model: ConfidenceModel, crs: str) -> FusedOutput:
    """A fused tile as the cache would hold it with ``model``'s confidence (rounded as the cache
    stores scores: the service calibrates before rounding, this after, so the two differ by
    about 1e-4)."""
    payload = payload_json(model.apply(fused.elements), [c.to_json() for c in fused.changes])
    return FusedOutput.from_payload(payload, crs)


def calibration_scenarios(validation: Sequence[Scenario]) -> list[Scenario]:
    """Each validation scenario as it is and at :data:`THIN_TOURS_PER_TILE` (a new seed)."""
    thin = [
        dataclasses.replace(s, name=f"{s.name}-thin", tours_per_tile=THIN_TOURS_PER_TILE, seed=s.seed + 1)
        for s in validation
    ]
    return [*validation, *thin]


def fit_confidence(
    method: FusionMethod,
    calibrates: str,
    scenarios: Sequence[Scenario],
    *,
    with_alignment: bool = True,
    command: str = "gnmap models calibrate",
    log: Callable[[str], None] = print,
) -> ConfidenceModel:
    """The confidence model of ``method`` (run with raw scores: its ``confidence`` must be None).

    ``with_alignment``: fit on each scenario's tours as they come and after tour alignment
    (``name+aligned``), since the service aligns by default and aligned tours agree more."""
    if method.confidence is not None:
        raise ValueError("fit on raw scores: pass the method without its confidence model")
    fused, elements, real, origin = _labelled_validation(method, scenarios, with_alignment, log)
    features = element_features(elements)
    cats = category_indices(elements)
    held_out = {
        name: _held_out_ece(features, real, cats, origin, used, len(scenarios)) for name, used in FEATURE_SETS.items()
    }
    for name, per_scenario in held_out.items():
        cells = ", ".join(f"{sc.name} {e:.3f}" for sc, e in zip(scenarios, per_scenario, strict=True))
        log(f"features {name!r}: held-out ECE {np.nanmean(per_scenario):.3f} ({cells})")
    chosen = min(FEATURE_SETS, key=lambda name: float(np.nanmean(held_out[name])))
    weights = _fit_weights(features, real, cats, FEATURE_SETS[chosen])
    unthresholded = ConfidenceModel(calibrates, {c: ClassCalibration(w) for c, w in weights.items()})
    thresholds = _choose_thresholds(unthresholded, method, fused, log)
    raw = np.array([e.score for e in elements])
    fitted = unthresholded.confidence_of(features, cats, raw)
    record = {
        "scenarios": [f.name for f in fused],
        "n_elements": {c.value: int((cats == i).sum()) for i, c in enumerate(CATEGORIES)},
        "fraction_real": {
            c.value: round(float(real[cats == i].mean()), 4) for i, c in enumerate(CATEGORIES) if (cats == i).any()
        },
        "ece_raw": round(expected_calibration_error(raw, real), 4),
        "ece_fitted": round(expected_calibration_error(fitted, real), 4),
        "feature_set": chosen,
        "ece_held_out": {name: round(float(np.nanmean(v)), 4) for name, v in held_out.items()},
        "command": command,
    }
    classes = {c: ClassCalibration(weights[c], thresholds[c]) for c in CATEGORIES}
    return ConfidenceModel(calibrates, classes, record)


def _labelled_validation(
    method: FusionMethod, scenarios: Sequence[Scenario], with_alignment: bool, log: Callable[[str], None]
) -> tuple[list[_Fused], list[MapElement], np.ndarray, np.ndarray]:
    """Build every scenario's release (and its aligned copy's) with raw scores and every feature
    in the map: the releases, every element as the Chamfer AP scores it, whether it is real, and
    the index of its scenario."""
    fused: list[_Fused] = []
    elements: list[MapElement] = []
    labels: list[np.ndarray] = []
    origin: list[int] = []  # the scenario of each element (its aligned copy is the same scenario)
    for j, s in enumerate(scenarios):
        world, _ = simulate_world_tours(s)
        grid = TileGrid(s.road_map.crs)
        scope = footprint_union(world)
        variants = [(s.name, world)]
        if with_alignment:
            variants.append((f"{s.name}+aligned", apply_corrections(world, align_tours(world))))
        for name, tours in variants:
            tiles = tile_inputs(tours, grid)
            cache: _Cache = {}
            release = build_full_release(tiles, grid, method, freshness=FreshnessConfig(), thresholds={}, cache=cache)
            pred = release.map("m")
            els, real = labelled_elements(pred, s.road_map.elements, grid, scope)
            n = len(pred.elements)
            log(f"[{name}] {len(tours)} tours, {n} features ({len(els)} tile parts), {real.mean():.2f} real")
            origin.extend([j] * len(els))
            fused.append(_Fused(name, pred, s.road_map.elements, grid, scope, tiles, cache))
            elements.extend(els)
            labels.append(real)
    real = np.concatenate(labels) if labels else np.zeros(0, dtype=bool)
    return fused, elements, real, np.array(origin, dtype=np.intp)


def _fit_weights(
    features: np.ndarray, real: np.ndarray, cats: np.ndarray, used: Sequence[str]
) -> dict[Category, tuple[float, ...]]:
    """Per category, logistic weights over :data:`FEATURES` fitted on the ``used`` ones (0 elsewhere)."""
    columns = [FEATURES.index(f) for f in used]
    out = {}
    for i, c in enumerate(CATEGORIES):
        w = np.zeros(len(FEATURES))
        w[columns] = fit_logistic(features[cats == i][:, columns], real[cats == i])
        out[c] = tuple(float(v) for v in w)
    return out


def _held_out_ece(
    features: np.ndarray, real: np.ndarray, cats: np.ndarray, origin: np.ndarray, used: Sequence[str], n: int
) -> list[float]:
    """Per scenario, the ECE on its elements of the fit on every other scenario's (a scenario's
    aligned copy is left out with it: the same city and tours would leak into the fit)."""
    out = []
    for j in range(n):  # a scenario without elements gives NaN
        test = origin == j
        weights = _fit_weights(features[~test], real[~test], cats[~test], used)
        fold = ConfidenceModel("held out", {c: ClassCalibration(w) for c, w in weights.items()})
        p = fold.confidence_of(features[test], cats[test], np.zeros(int(test.sum())))
        out.append(expected_calibration_error(p, real[test]))
    return out


def _choose_thresholds(
    model: ConfidenceModel, method: FusionMethod, fused: Sequence[_Fused], log: Callable[[str], None]
) -> dict[Category, float]:
    """Per category, the :data:`THRESHOLDS` entry with the best mean pixel F1 over the scenarios
    (the lower one on a tie), each scored on the map layer the builder publishes with it (the
    threshold is applied after stitching, by :func:`pipeline.fusion.confidence.is_published`)."""
    calibrated = [(f, f.calibrated(model, method)) for f in fused]
    f1 = {c: np.zeros(len(THRESHOLDS)) for c in CATEGORIES}
    for k, t in enumerate(THRESHOLDS):
        rule = dict.fromkeys(CATEGORIES, t)
        for f, elements in calibrated:
            kept = VectorMap(f.pred.crs, [e for e in elements if is_published(e, rule)], f.pred.name)
            report = evaluate_maps(kept, f.gt, f.grid, scope=f.scope).pixel
            for c in CATEGORIES:
                value = f1_score(report.AP[c], report.AR[c])
                f1[c][k] += (0.0 if math.isnan(value) else value) / len(fused)
    chosen = {c: THRESHOLDS[int(np.argmax(f1[c]))] for c in CATEGORIES}
    for c in CATEGORIES:
        cells = ", ".join(f"{t:.1f}: {100 * v:.1f}" for t, v in zip(THRESHOLDS, f1[c], strict=True))
        log(f"{c.value} pixel F1 by publish threshold: {cells} -> {chosen[c]:.1f}")
    return chosen
