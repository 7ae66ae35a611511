"""The main job on the embedded default (``gnmap demo`` / ``make demo``).

A fresh SQLite database; tours simulated on the default procedural city; ingest; the nightly
rebuild; one more night of tours and an incremental re-fusion; exports; the release summary, the
quality table against the city's ground truth, and a preview PNG.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from prefect import flow
from prefect.artifacts import create_markdown_artifact

from bench.quality import Scenario
from db import queries as q
from db.migrate import upgrade
from db.session import make_engine, session_factory
from flows.service import ingest_flow, rebuild_flow, update_flow
from pipeline.core.elements import VectorMap
from pipeline.core.tiles import TileGrid
from pipeline.eval.evaluate import evaluate_maps, format_report_table
from pipeline.export.preview import render_preview
from pipeline.fusion.registry import method_name, resolve_method
from pipeline.ingest.gnmap_tour import write_tours_jsonl
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.loading import default_city
from pipeline.sim.routes import routes_covering
from pipeline.sim.simulate import simulate_tours
from service.reading import export_release
from service.regions import DEFAULT_REGION


@flow(name="gnmap-demo", log_prints=True)
def demo_flow(
    out_dir: Path, city_size_m: float = 400.0, city_seed: int = 7, method: str | None = None
) -> dict[str, Any]:
    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True)
    db_url = f"sqlite:///{(out_dir / 'gnmap.sqlite').resolve()}"
    upgrade(make_engine(db_url))
    method = resolve_method(method)
    city = default_city(city_size_m, city_seed)
    sim = SimulatorConfig()
    n = routes_covering(city, Scenario("demo", city).tours_per_tile, sim)
    tours = simulate_tours(city, sim, n + 1, seed=city_seed)
    night1, night2 = out_dir / "tours-night1.jsonl", out_dir / "tours-night2.jsonl"
    write_tours_jsonl(tours[:n], night1)
    write_tours_jsonl(tours[n:], night2)
    print(f"city {city.name}: {len(city.elements.elements)} ground-truth elements; {n} + 1 tours simulated")
    ingest_flow([str(night1)], db_url)
    # one city: the database's one region (the demo's fresh database names it DEFAULT_REGION)
    full = rebuild_flow(db_url, method, str(out_dir / "previews"))[DEFAULT_REGION]
    ingest_flow([str(night2)], db_url)
    inc = update_flow(db_url, method, str(out_dir / "previews"))[DEFAULT_REGION]
    engine = make_engine(db_url)
    export_release(engine, None, "geojson", out_dir / "map.geojson")
    export_release(engine, None, "gpkg", out_dir / "map.gpkg")
    release_id = inc.release_id or full.release_id
    with session_factory(engine)() as session:
        rows = q.features_of_release(session, release_id)
    # the map is scored; features below their publish threshold are in the provisional layer
    elements = [row.element() for row in rows if not row.provisional]
    pred = VectorMap(city.crs, elements, "release")
    result = evaluate_maps(pred, city.elements, TileGrid(city.crs))
    title = f"release {release_id}: the map over the ground truth"
    render_preview(elements, out_dir / "preview.png", ground_truth=city.elements.elements, title=title)
    table = format_report_table({f"release {release_id} ({method_name(method)})": result})
    (out_dir / "quality.md").write_text(table)
    create_markdown_artifact(key="demo-quality", markdown=table, description="Published release vs ground truth")
    (out_dir / "quality.json").write_text(json.dumps(result.as_dict(), indent=2) + "\n")
    exports = f"{out_dir / 'map.geojson'}, {out_dir / 'map.gpkg'} and their .provisional files"
    # what `gnmap demo` prints when done (the releases' full reports are the runs' artifacts)
    lines = [
        f"city {city.name}: {len(city.elements.elements)} ground-truth elements; {n} + 1 tours simulated",
        f"releases: {full.release_id} (full, {n} tours), {inc.release_id} (incremental, one tour more)",
        "quality against the city's ground truth (pixel metric within 0.5 m, %):\n" + table.rstrip(),
        f"{len(elements)} features in the map, {len(rows) - len(elements)} provisional (below the publish threshold)",
        f"exports: {exports}; preview: {out_dir / 'preview.png'}",
    ]
    for line in lines[1:]:
        print(line)
    return {
        "full_release": full.report(),
        "incremental_release": inc.report(),
        "quality": result.as_dict(),
        "lines": lines,
    }
