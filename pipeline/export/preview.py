"""A preview image of a map (operators' quick look): ground truth grey, fused map in colour."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pipeline.core.elements import Category, MapElement, element_polyline

#: BGR colours per category.
COLOURS: dict[Category, tuple[int, int, int]] = {
    Category.PED_CROSSING: (0, 200, 255),
    Category.DIVIDER: (255, 160, 40),
    Category.BOUNDARY: (60, 60, 230),
}


def render_preview(
    elements: list[MapElement],
    path: Path,
    ground_truth: list[MapElement] | None = None,
    metres_per_px: float = 0.25,
    max_px: int = 2400,
) -> Path:
    """Draw elements (CRS metres, north up) to a PNG; returns the path. An empty release gets a
    blank picture (its dashboard still shows one); ``OSError`` if the file cannot be written."""
    everything = elements + (ground_truth or [])
    if not everything:
        return _write_png(path, np.full((64, 64, 3), 255, np.uint8))
    pts = np.concatenate([e.xy_m for e in everything])
    lo, hi = pts.min(axis=0) - 5.0, pts.max(axis=0) + 5.0
    scale = max(metres_per_px, float((hi - lo).max()) / max_px)
    w, h = (np.ceil((hi - lo) / scale).astype(int) + 1).tolist()
    img = np.full((h, w, 3), 255, np.uint8)

    def px(xy: np.ndarray) -> np.ndarray:
        return np.column_stack([(xy[:, 0] - lo[0]) / scale, (hi[1] - xy[:, 1]) / scale]).round().astype(np.int32)

    for e in ground_truth or []:
        cv2.polylines(img, [px(element_polyline(e)).reshape(-1, 1, 2)], False, (205, 205, 205), 3, cv2.LINE_AA)
    for e in elements:
        cv2.polylines(img, [px(element_polyline(e)).reshape(-1, 1, 2)], False, COLOURS[e.category], 1, cv2.LINE_AA)
    return _write_png(path, img)


def _write_png(path: Path, img: np.ndarray) -> Path:
    """Write ``img`` to ``path`` (its folder made first). OpenCV reports a failed write only by
    returning False: without the check, a release's preview of 0 features went unwritten and the
    dashboard task failed after the release had published (issue 28, item 8)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cannot write {path}")
    return path


#: BGR colour of a change's outline.
CHANGE_COLOUR = (180, 0, 200)


def render_before_after(
    places: list[tuple[list[MapElement], list[MapElement], np.ndarray]],
    path: Path,
    margin_m: float = 15.0,
    metres_per_px: float = 0.1,
) -> Path:
    """One row per changed place: the map before (left) and after (right), each element drawn in
    its class colour and the change's outline (its ring, (N, 2) CRS metres) in magenta, north up.
    ``places``: (elements before, elements after, outline) per place."""
    rows = []
    for before, after, outline in places:
        lo, hi = outline.min(axis=0) - margin_m, outline.max(axis=0) + margin_m
        w, h = (np.ceil((hi - lo) / metres_per_px).astype(int) + 1).tolist()

        def px(xy: np.ndarray, lo: np.ndarray = lo, hi: np.ndarray = hi) -> np.ndarray:
            return np.column_stack([(xy[:, 0] - lo[0]), (hi[1] - xy[:, 1])]) / metres_per_px

        panels = []
        for elements in (before, after):
            img = np.full((h, w, 3), 255, np.uint8)
            ring = px(np.concatenate([outline, outline[:1]])).round().astype(np.int32)
            cv2.polylines(img, [ring.reshape(-1, 1, 2)], False, CHANGE_COLOUR, 2, cv2.LINE_AA)
            for e in elements:
                line = px(element_polyline(e)).round().astype(np.int32).reshape(-1, 1, 2)
                cv2.polylines(img, [line], False, COLOURS[e.category], 2, cv2.LINE_AA)
            panels.append(img)
        gap = np.full((h, 8, 3), 128, np.uint8)
        rows.append(np.hstack([panels[0], gap, panels[1]]))
    if not rows:
        rows = [np.full((64, 64, 3), 255, np.uint8)]
    width = max(r.shape[1] for r in rows)
    padded = [np.pad(r, ((0, 8), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    return _write_png(path, np.vstack(padded))
