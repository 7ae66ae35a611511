"""How probabilities become vector elements: :class:`VectorizeConfig`, and the vectorizer's version."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.core.elements import CATEGORIES

#: Version of what :mod:`pipeline.vectorize` makes of given probabilities. Part of the service's tile-fusion
#: cache key (:func:`pipeline.fusion.registry.make_method`), so tiles cached by an older vectorizer are
#: fused again after an upgrade instead of being mixed with new ones. Bump it with every change
#: that alters the output. 2: crossing slits bridged for exclusive classes. 3: fused elements carry
#: their tour support (:mod:`pipeline.fusion.evidence`) and, where fitted, a calibrated confidence.
#: 4: crossings made of overlapping strips split into them (:data:`CROSSING_LEG_PROBE_M`). 5: with
#: exclusive classes, a crossing's end that touches a line (a curb) reaches under it
#: (:attr:`VectorizeConfig.crossing_to_edge_lines`).
VECTORIZER_VERSION = "vectorize/5"
#: The leg split's probe, metres (:attr:`VectorizeConfig.crossing_leg_probe_m`, and stitching's).
#: Measured through the release builder (``gnmap bench crossing-groups --fuse``, 2026-12-23): on
#: Pittsburgh's per-leg crosswalks the shipped model's F1 76.5 -> 80.4 and ``vote``'s 71.7 ->
#: 77.8; Karlsruhe-A and the procedural city unchanged to the last digit (no false split).
CROSSING_LEG_PROBE_M = 5.0


@dataclass(frozen=True)
class VectorizeConfig:
    """How probabilities become vector elements. Lengths in metres unless the name says ``_px``.

    Attributes:
        high_threshold: per category (:data:`CATEGORIES` order), a pixel whose probability is
            ``>=`` this seeds a region (hysteresis "strong" level). 0.5 makes the decision match
            an argmax for two-way (background vs. category) probabilities.
        low_threshold: per category, pixels ``>=`` this are kept when 8-connected to a seed
            (hysteresis "weak" level). 0.3 keeps lines continuous where two categories overlap
            and a fusion normalised them (e.g. 1.0 and 0.5 -> 0.67 and 0.33).
        min_component_area_m2: 8-connected regions smaller than this are noise (0.4 m^2 = 10 px
            at 0.2 m/px; a 3 px wide line of 0.7 m).
        max_hole_area_m2: holes smaller than this are filled before skeletonising so that they do
            not turn into tiny loops (0.2 m^2 = 5 px).
        spur_length_m: branches with a free end shorter than this are pruned at junctions
            (1.0 m = 5 px, twice the half-width of a vote-fused 5 px line).
        simplify_tolerance_m: Douglas-Peucker tolerance for polylines (0.1 m = half a pixel:
            removes the skeleton's staircase without moving the line by more than that).
        min_polyline_length_m: polylines (and clipped pieces) shorter than this are dropped.
        refine_radius_px: half-size of the window whose (probability-weighted) centroid moves each
            skeleton pixel across the line, for sub-pixel centre lines; 0 disables it. Pixels near
            junctions are not moved. 3 (a 7 x 7 window) spans a vote-fused line (3 px tour lines
            dilated by 1 px: 5 px) with a pixel to spare.
        end_fit_px: at a free end, the last this many skeleton pixels are projected onto the line
            through the next ``2 * end_fit_px`` (the skeleton hooks into the end cap); 0 disables.
        junction_merge_m: two junctions joined by a branch shorter than this are one junction
            (two lines crossing at an angle skeletonise as two junctions and a short bridge).
        through_angle_deg: at a junction of three or more branches, the two branches whose
            directions differ by at least this much are joined into one polyline (a T-junction
            becomes a through-line plus a stem); 180 disables it.
        min_crossing_area_m2: crossing polygons smaller than this (after inset and clipping) are
            dropped.
        crossing_epsilon_m: simplification tolerance for crossing outlines that are not
            rectangular (shapely simplify, 0.2 m = 1 px).
        crossing_rect_fill: a crossing whose area is at least this fraction of its minimum rotated
            rectangle is replaced by that rectangle (scaled to the outline's area).
        crossing_inset_px: the outer contour runs through the centres of the region's boundary
            pixels; :func:`pipeline.raster.draw.rasterize_tile` also draws the outline of a filled
            crossing ``line_width_px`` wide (3 by default), which puts those centres
            ``(3 - 1) / 2 = 1`` px outside the outline: the contour is inset by that much.

        crossing_slit_px: with mutually exclusive classes (``vectorize_tile(...,
            exclusive_classes=True)``), the widest slit that a line cuts through a crossing mask
            and that is bridged (:func:`pipeline.vectorize.masks.bridge_crossing_slits`); 3 = the training targets'
            ``line_width_px``; 0 disables it.
        crossing_to_edge_lines: with exclusive classes, move each end of a crossing that
            touches a line (a curb) out under it, a quarter of its width past where it begins
            (:func:`pipeline.vectorize.crossings.extend_to_edge_lines`, ``crossing_slit_px`` as
            the line's width). Measured (``docs/results-history.md``, 2026-12-24): noise-free
            tours' crossings keep more of their length (``gnmap bench length-loss``,
            Karlsruhe-A 70.0 -> 93.6 %); on the quality table's tours the crossings' pixel AP and
            AR pooled over the tiles rise on every map, while their tile mean can fall where an
            end moves into a tile whose ground truth has a pixel or none of that crossing.
        crossing_leg_probe_m: with a length > 0, a crossing region that is not rectangular is
            split into the overlapping strips ("legs") it is made of, where it is made of them
            (:mod:`pipeline.vectorize.crossing_legs`): Argoverse 2 draws each leg of a
            crosswalk on its own, and an outline tracer merges each corner group into one L- or
            U-shaped polygon. The length must exceed a leg's width and be shorter than its
            length; 5 m (the default) does both for crosswalks of 2-4.5 m by 6 m or more. 0
            keeps the merged outline; ``gnmap bench crossing-groups`` measures both.
    """

    high_threshold: tuple[float, float, float] = (0.5, 0.5, 0.5)
    low_threshold: tuple[float, float, float] = (0.3, 0.3, 0.3)
    min_component_area_m2: float = 0.4
    max_hole_area_m2: float = 0.2
    spur_length_m: float = 1.0
    simplify_tolerance_m: float = 0.1
    min_polyline_length_m: float = 1.0
    refine_radius_px: int = 3
    end_fit_px: int = 3
    junction_merge_m: float = 1.0
    through_angle_deg: float = 150.0
    min_crossing_area_m2: float = 2.0
    crossing_epsilon_m: float = 0.2
    crossing_rect_fill: float = 0.85
    crossing_inset_px: float = 1.0
    crossing_slit_px: int = 3
    crossing_to_edge_lines: bool = True
    crossing_leg_probe_m: float = CROSSING_LEG_PROBE_M

    def __post_init__(self) -> None:
        n = len(CATEGORIES)
        if len(self.high_threshold) != n or len(self.low_threshold) != n:
            raise ValueError(f"thresholds need one value per category ({n})")
        for lo, hi in zip(self.low_threshold, self.high_threshold, strict=True):
            if not 0.0 < lo <= hi <= 1.0:
                raise ValueError("thresholds must satisfy 0 < low <= high <= 1")
        lengths = (
            self.min_component_area_m2,
            self.max_hole_area_m2,
            self.spur_length_m,
            self.simplify_tolerance_m,
            self.min_polyline_length_m,
            self.junction_merge_m,
            self.min_crossing_area_m2,
            self.crossing_epsilon_m,
            self.crossing_inset_px,
            self.crossing_leg_probe_m,
        )
        if min(lengths) < 0 or min(self.refine_radius_px, self.end_fit_px, self.crossing_slit_px) < 0:
            raise ValueError("sizes and tolerances must be >= 0")
        if not 0.0 < self.crossing_rect_fill <= 1.0 or not 0.0 <= self.through_angle_deg <= 180.0:
            raise ValueError("crossing_rect_fill must be in (0, 1], through_angle_deg in [0, 180]")
