"""The review page at city scale: ``gnmap bench view [--sizes-km2 1 16]``.

For each size, a release of a procedural city of that area is written into a fresh SQLite
database, with a parent release, so that the page has every layer: the city's ground truth cut
into pieces of 25-200 m as stitched releases publish lines (crossings whole), each with a drawn
confidence (below 0.4: provisional, about 15 %); the parent differs by a share of pieces moved,
removed and added, which is the diff. The fusion is not what this measures (the quality and perf
benchmarks do); the rows are release rows as the service stores them.

Then the command's own path: ``gnmap view``'s server (:func:`review.server.load_payloads`: the
release read through :mod:`service.reading`, indexed for vector tiles) and the bundled page, in
headless Chromium at 1400 x 1000 px:

- server start: reading and indexing the release (the page is served after it);
- first view: from the page's navigation start to the map's first ``idle`` with every tile of the
  whole release's view loaded and drawn (``window.gnmapView.firstViewMs``);
- the features per layer in the first view's tiles against the release's rows (every feature of
  the release must be there: the view is the whole release);
- the tiles fetched and their bytes, against the GeoJSON of the three layers that the page loaded
  before vector tiles (what a whole-release page costs the browser);
- a screenshot of the largest size.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
import shapely.affinity
import shapely.ops

from db import queries as q
from db.migrate import upgrade
from db.models import ReleaseKind
from db.session import make_engine, session_factory
from pipeline.core.elements import Category, MapElement, element_geometry
from pipeline.core.projection import Projector
from pipeline.release.publish import FeatureRow
from pipeline.sim.maps.procedural import CityConfig, generate_city

#: The review page's window (review.browser's default).
WINDOW_PX = (1400, 1000)
#: Pieces of the parent that differ from the release: moved by 1.5 m, removed, added.
DIFF_SHARES = (0.02, 0.01, 0.01)
PROVISIONAL_BELOW = 0.4


@dataclass(frozen=True, slots=True)
class ViewRun:
    """One city size: its release's features per layer and what the page did with them (the
    module docstring says how each is measured; sizes in kB)."""

    size_km2: float
    features: dict[str, int]
    server_start_s: float
    first_view_s: float
    zoom: float
    drawn: dict[str, int]
    tiles_fetched: int
    tile_kb: float
    geojson_kb: float

    @property
    def complete(self) -> bool:
        """Every feature of every layer is in the first view's tiles."""
        return self.drawn == self.features


def _pieces(element: MapElement, rng: np.random.Generator) -> list[shapely.Geometry]:
    """A line cut into pieces of 25-200 m (a stitched release's lines end where tours' ranges
    and tiles end); a crossing whole."""
    geom = element_geometry(element)
    if element.category is Category.PED_CROSSING:
        return [geom]
    out, start, length = [], 0.0, float(geom.length)
    while start < length:
        end = min(length, start + float(rng.uniform(25.0, 200.0)))
        out.append(shapely.ops.substring(geom, start, end))
        start = end
    return out


def _rows(pieces: list[tuple[int, str, shapely.Geometry]], rng: np.random.Generator) -> list[FeatureRow]:
    """Release rows of (piece number, category, geometry): the number is the feature id, so
    that the parent and the release pair their pieces as the diff does."""
    rows = []
    for i, category, geom in pieces:
        x0, y0, x1, y1 = (float(v) for v in shapely.bounds(geom))
        confidence = float(rng.beta(4.0, 1.5))
        n_tours = int(rng.integers(2, 12))
        rows.append(
            FeatureRow(
                f"f{i:07d}",
                category,
                shapely.to_wkb(geom),
                int(x0 // 51.2),
                int(y0 // 51.2),
                n_tours,
                confidence,
                x0,
                y0,
                x1,
                y1,
                n_tours + int(rng.integers(0, 6)),
                confidence < PROVISIONAL_BELOW,
            )
        )
    return rows


def write_city_release(url: str, size_km2: float, seed: int = 7) -> int:
    """A parent and a release of a procedural city of ``size_km2`` into the (new) database at
    ``url``; returns the release's id."""
    side_m = float(np.sqrt(size_km2) * 1000.0)
    city = generate_city(CityConfig(seed=seed, size_m=(side_m, side_m)))
    rng = np.random.default_rng(seed)
    pieces = [(e.category.value, g) for e in city.elements.elements for g in _pieces(e, rng)]
    moved, removed, added = DIFF_SHARES
    draw = rng.random(len(pieces))
    parent, current = [], []
    for i, ((category, geom), d) in enumerate(zip(pieces, draw, strict=True)):
        if not moved <= d < moved + added:  # else only in the release: added
            parent.append((i, category, shapely.affinity.translate(geom, 1.5, 0.0) if d < moved else geom))
        if not moved + added <= d < moved + added + removed:  # else only in the parent: removed
            current.append((i, category, geom))
    engine = make_engine(url)
    upgrade(engine)
    lonlat = Projector(city.crs).lonlat_from_xy_m(np.array([[-50.0, -50.0], [side_m + 50.0, side_m + 50.0]]))
    bounds = (float(lonlat[0, 0]), float(lonlat[0, 1]), float(lonlat[1, 0]), float(lonlat[1, 1]))
    with session_factory(engine).begin() as s:
        region = q.create_region(s, "city", city.crs, bounds, 51.2, 0.2, 16)
        parent_id = None
        for layer in (parent, current):
            release = q.create_release(s, ReleaseKind.FULL, "synthetic", region, parent_id, builder={"bench": "view"})
            q.add_features(s, release.id, _rows(layer, rng))
            q.publish_release(s, release, {})
            parent_id = release.id
    engine.dispose()
    assert parent_id is not None
    return parent_id


def measure_view(size_km2: float, workdir: Path, screenshot: Path | None = None, seed: int = 7) -> ViewRun:
    """One size: write the release, start the page's server, open the page headless."""
    from review.browser import headless_chromium
    from review.server import load_payloads, serving

    url = f"sqlite:///{workdir / f'view-{size_km2:g}.sqlite'}"
    release_id = write_city_release(url, size_km2, seed)
    engine = make_engine(url, read_only=True)
    t0 = time.perf_counter()
    payloads = load_payloads(engine, release_id)
    server_start_s = time.perf_counter() - t0
    release = json.loads(payloads.release)
    served: list[int] = []  # the tiles' sizes, as the server sends them (MapLibre's worker fetches them)

    def counted(z: int, x: int, y: int) -> bytes:
        body = cached(z, x, y)
        served.append(len(body))
        return body

    cached = payloads.tile
    payloads = dataclasses.replace(payloads, tile=counted)
    geojson_kb = sum(len(payloads.layer(n) or b"") for n in ("map", "provisional", "diff")) / 1024
    from selenium.webdriver.support.ui import WebDriverWait

    with serving(payloads) as base, headless_chromium(workdir / "chromium", WINDOW_PX) as d:
        d.get(base)
        state = "return window.gnmapView || {}"
        WebDriverWait(d, 120).until(
            lambda drv: drv.execute_script(state).get("loaded") or "error" in drv.execute_script(state)
        )
        view: dict[str, Any] = d.execute_script(state)
        if not view.get("loaded"):
            raise RuntimeError(f"the page did not load the release: {view.get('error')}")
        if screenshot is not None:
            screenshot.parent.mkdir(parents=True, exist_ok=True)
            d.save_screenshot(str(screenshot))
    engine.dispose()
    counts = {k: int(v) for k, v in release["layers"].items()}
    return ViewRun(
        size_km2,
        counts,
        server_start_s,
        float(view["firstViewMs"]) / 1000,
        float(view["zoom"]),
        {k: int(v) for k, v in view["drawn"].items()},
        len(served),
        sum(served) / 1024,
        geojson_kb,
    )


def markdown(runs: list[ViewRun]) -> str:
    lines = [
        "| city | features: map / provisional / diff | server start (s) | first view (s) | zoom |"
        " tiles fetched | their size (kB) | whole-layer GeoJSON (kB) | every feature in the view |",
        "|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in runs:
        f = r.features
        lines.append(
            f"| {r.size_km2:g} km^2 | {f['map']} / {f['provisional']} / {f['diff']} | {r.server_start_s:.1f} |"
            f" {r.first_view_s:.2f} | {r.zoom:.1f} | {r.tiles_fetched} | {r.tile_kb:.0f} | {r.geojson_kb:.0f} |"
            f" {'yes' if r.complete else 'no: ' + json.dumps(r.drawn)} |"
        )
    return "\n".join(lines) + "\n"


def run(sizes_km2: list[float], out: Path) -> list[ViewRun]:
    """Every size; writes ``view_scale.md``, ``view_scale.json`` and ``view_city.png`` (the
    largest) into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    runs = []
    with tempfile.TemporaryDirectory(prefix="gnmap-bench-view-") as tmp:
        for size in sizes_km2:
            shot = out / "view_city.png" if size == max(sizes_km2) else None
            runs.append(measure_view(size, Path(tmp), shot))
    (out / "view_scale.json").write_text(
        json.dumps([{**asdict(r), "complete": r.complete} for r in runs], indent=2) + "\n"
    )
    text = (
        "# The review page at city scale (`gnmap bench view`)\n\n"
        + markdown(runs)
        + "\nFirst view: from the page's navigation start to the map's first `idle` with every tile of"
        " the whole release's view drawn, headless Chromium (SwiftShader WebGL) at 1400 x 1000 px on"
        " this machine's CPU. Whole-layer GeoJSON: what the page loaded before vector tiles. How the"
        " release is made: `bench/view_scale.py`.\n"
    )
    (out / "view_scale.md").write_text(text)
    return runs
