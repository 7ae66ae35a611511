"""``gnmap view``: the JSON endpoints of a release's page, and the page itself in headless
Chromium (window.gnmapView reports what it drew), on two releases of a small procedural city
built in a temporary SQLite database without Prefect (service/ units, method vote)."""

from __future__ import annotations

import json
import os
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select
from sqlalchemy.engine import Engine

from cli import main
from db.migrate import upgrade
from db.models import MapFeature, ReleaseKind
from db.session import make_engine, session_factory
from pipeline.fusion.vote import VoteFusion
from pipeline.ingest.gnmap_tour import write_tours_jsonl
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.simulate import simulate_tours
from review import server as view
from review.browser import chromium_available
from service.batching import batched
from service.fusion import fuse_tile_batch, plan_tiles
from service.ingest import ingest_file
from service.regions import DEFAULT_REGION
from service.releases import publish_features, start_release

CITY = generate_city(CityConfig(seed=11, size_m=(160.0, 160.0)))


def _release(sessions: Any, kind: ReleaseKind) -> int:
    incremental = kind is ReleaseKind.INCREMENTAL
    jobs, changed = plan_tiles(sessions, DEFAULT_REGION, incremental)
    rid = start_release(sessions, DEFAULT_REGION, kind, "vote", None)
    for batch in batched(jobs, 8):
        fuse_tile_batch(sessions, DEFAULT_REGION, batch, VoteFusion(), "vote")
    publish_features(sessions, DEFAULT_REGION, rid, jobs, changed, "vote", {})
    return rid


@pytest.fixture(scope="module")
def releases(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, int, int]:
    """(database URL, full release, incremental release whose parent is the full one)."""
    tmp = tmp_path_factory.mktemp("view")
    url = f"sqlite:///{tmp / 'view.sqlite'}"
    engine = make_engine(url)
    upgrade(engine)
    sessions = session_factory(engine)
    config = SimulatorConfig(route_length_m=(150.0, 300.0))
    for name, n, seed in (("a.jsonl", 4, 1), ("b.jsonl", 2, 99)):
        write_tours_jsonl(simulate_tours(CITY, config, n, seed), tmp / name)
    ingest_file(sessions, tmp / "a.jsonl")
    full = _release(sessions, ReleaseKind.FULL)
    ingest_file(sessions, tmp / "b.jsonl")
    incremental = _release(sessions, ReleaseKind.INCREMENTAL)
    engine.dispose()
    return url, full, incremental


def _features_in_db(engine: Engine, release_id: int) -> int:
    with session_factory(engine)() as s:
        return int(s.scalar(select(func.count()).where(MapFeature.release_id == release_id)) or 0)


def _get(url: str) -> tuple[int, str, Any]:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, r.headers["Content-Type"], json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, e.headers["Content-Type"], None


@pytest.fixture()
def built_page() -> None:
    """The bundled page (scripts/build_web.sh): required in CI, else the test is skipped."""
    if not (view.STATIC_DIR / "index.html").is_file():
        if os.environ.get("CI"):
            pytest.fail(f"the review page must be built in CI: {view.BUILD_COMMAND} (make env runs it)")
        pytest.skip(f"the review page is not built: run {view.BUILD_COMMAND}")


def test_the_endpoints_serve_the_release_its_layers_and_the_diff_to_its_parent(
    releases: tuple[str, int, int], built_page: None
) -> None:
    url, full, incremental = releases
    engine = make_engine(url, read_only=True)
    with view.serving(view.load_payloads(engine, incremental)) as base:
        assert base.startswith("http://127.0.0.1:")
        status, ctype, release = _get(base + "api/release")
        assert status == 200 and ctype.startswith("application/json")
        assert release["id"] == incremental and release["parent_id"] == full and release["region"] == "default"
        assert release["kind"] == "incremental" and release["status"] == "published"
        layers = {}
        for name in view.LAYERS:
            status, ctype, layers[name] = _get(f"{base}api/layers/{name}.geojson")
            assert status == 200 and ctype.startswith("application/geo+json")
            assert layers[name]["type"] == "FeatureCollection"
            assert release["layers"][name] == len(layers[name]["features"])
        assert layers["changes"]["features"] == []  # until the changes table lands
        n_map, n_prov = len(layers["map"]["features"]), len(layers["provisional"]["features"])
        assert n_map > 0 and n_map + n_prov == _features_in_db(engine, incremental)
        assert n_map == sum(release["counts"]["map"].values())
        assert n_prov == sum(release["counts"]["provisional"].values())
        props = layers["map"]["features"][0]["properties"]
        assert {"category", "feature_id", "confidence", "n_tours", "n_sensed"} <= set(props)
        coords = layers["map"]["features"][0]["geometry"]["coordinates"]
        lon, lat = coords[0][0] if props["category"] == "ped_crossing" else coords[0]  # a ring, or a line
        assert -180 <= lon <= 180 and -90 <= lat <= 90
        kinds = {f["properties"]["kind"] for f in layers["diff"]["features"]}
        assert layers["diff"]["features"] and kinds <= {"added", "removed", "moved"}
        assert _get(base + "api/layers/nope.geojson")[0] == 404
        assert _get(base + "api/nothing")[0] == 404
        with urllib.request.urlopen(base, timeout=10) as r:
            assert b"app.js" in r.read()
    # the full release has no parent: an empty diff
    assert json.loads(view.load_payloads(engine, full).layers["diff"]) == {"type": "FeatureCollection", "features": []}
    engine.dispose()


def test_view_without_the_built_page_names_the_command_that_builds_it(
    releases: tuple[str, int, int], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(view, "STATIC_DIR", tmp_path / "nowhere")
    assert main(["view", "--db", releases[0]]) == 2
    assert view.BUILD_COMMAND in capsys.readouterr().err


def test_the_page_draws_every_layer_in_headless_chromium(
    releases: tuple[str, int, int], built_page: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if not chromium_available():
        if os.environ.get("CI"):
            pytest.fail("Chromium and ChromeDriver must be installed in CI (.ci/run installs them)")
        pytest.skip("Debian's chromium / chromium-driver are not installed")
    url, _, incremental = releases
    shot = tmp_path / "view.png"
    assert main(["view", "--db", url, "--release", str(incremental), "--screenshot", str(shot)]) == 0
    out = capsys.readouterr().out
    engine = make_engine(url, read_only=True)
    page = view.screenshot_view(engine, incremental, tmp_path / "again.png")  # the helper of --screenshot
    assert page["loaded"] is True and page["release"]["id"] == incremental
    counts = page["counts"]
    assert counts["map"] + counts["provisional"] == _features_in_db(engine, incremental)
    assert counts["diff"] > 0 and counts["changes"] == 0
    assert f"map {counts['map']}" in out
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 10_000
    engine.dispose()
