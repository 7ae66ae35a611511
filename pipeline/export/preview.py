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
    title: str | None = None,
) -> Path:
    """Draw elements (CRS metres, north up) to a PNG with a title, a legend of the classes (and
    of the ground truth, when drawn) and a scale bar; returns the path. An empty release gets a
    blank picture (its dashboard still shows one); ``OSError`` if the file cannot be written."""
    everything = elements + (ground_truth or [])
    if not everything:
        return _write_png(path, _framed(np.full((64, 320, 3), 255, np.uint8), title, None, ground_truth is not None))
    pts = np.concatenate([e.xy_m for e in everything])
    lo, hi = pts.min(axis=0) - 5.0, pts.max(axis=0) + 5.0
    scale = max(metres_per_px, float((hi - lo).max()) / max_px)
    w, h = (np.ceil((hi - lo) / scale).astype(int) + 1).tolist()
    img = np.full((h, w, 3), 255, np.uint8)

    def px(xy: np.ndarray) -> np.ndarray:
        return np.column_stack([(xy[:, 0] - lo[0]) / scale, (hi[1] - xy[:, 1]) / scale]).round().astype(np.int32)

    for e in ground_truth or []:
        cv2.polylines(img, [px(element_polyline(e)).reshape(-1, 1, 2)], False, GROUND_TRUTH_COLOUR, 3, cv2.LINE_AA)
    for e in elements:
        cv2.polylines(img, [px(element_polyline(e)).reshape(-1, 1, 2)], False, COLOURS[e.category], 1, cv2.LINE_AA)
    return _write_png(path, _framed(img, title, scale, ground_truth is not None))


#: BGR colour of the ground truth under a map.
GROUND_TRUTH_COLOUR = (205, 205, 205)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_BAND_PX = 28


def _scale_bar_m(metres_per_px: float, width_px: int) -> float:
    """A round length (1, 2 or 5 x 10^k m) near a fifth of the picture's width."""
    target = max(metres_per_px * width_px / 5.0, 1e-3)
    exponent = 10.0 ** np.floor(np.log10(target))
    return float(max(m * exponent for m in (1.0, 2.0, 5.0) if m * exponent <= target))


def _framed(img: np.ndarray, title: str | None, metres_per_px: float | None, with_ground_truth: bool) -> np.ndarray:
    """``img`` with a title band above and a band below holding the legend and the scale bar."""
    w = img.shape[1]
    width = max(w, 520)
    top = np.full((_BAND_PX, width, 3), 255, np.uint8)
    if title:
        cv2.putText(top, title, (6, 19), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    bottom = np.full((_BAND_PX, width, 3), 255, np.uint8)
    x = 6
    legend = [(c.value, COLOURS[c]) for c in COLOURS]
    if with_ground_truth:
        legend.append(("ground truth", GROUND_TRUTH_COLOUR))
    for label, colour in legend:
        cv2.line(bottom, (x, 14), (x + 18, 14), colour, 3, cv2.LINE_AA)
        cv2.putText(bottom, label, (x + 22, 19), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        x += 30 + 9 * len(label)
    if metres_per_px is not None:
        bar_m = _scale_bar_m(metres_per_px, w)
        bar_px = round(bar_m / metres_per_px)
        x1 = width - 8
        cv2.line(bottom, (x1 - bar_px, 16), (x1, 16), (0, 0, 0), 2)
        for end in (x1 - bar_px, x1):
            cv2.line(bottom, (end, 11), (end, 21), (0, 0, 0), 1)
        text = f"{bar_m:g} m"
        cv2.putText(bottom, text, (x1 - bar_px - 10 - 9 * len(text), 20), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    body = np.pad(img, ((0, 0), (0, width - w), (0, 0)), constant_values=255)
    return np.vstack([top, body, bottom])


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
