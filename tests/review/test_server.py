"""``gnmap view``: the JSON endpoints of a release's page, and the page itself in headless
Chromium (window.gnmapView reports what it drew), on two releases of a small procedural city
built in a temporary SQLite database without Prefect (service/ units, method vote)."""

from __future__ import annotations

import json
import math
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest
import shapely
from sqlalchemy import func, select
from sqlalchemy.engine import Engine

from cli import main
from db.migrate import upgrade
from db.models import MapFeature, ReleaseKind
from db.session import make_engine, session_factory
from pipeline.export.vector_tiles import Tile
from pipeline.fusion.vote import VoteFusion
from pipeline.ingest.gnmap_tour import write_tours_jsonl
from pipeline.sim.config import SimulatorConfig
from pipeline.sim.maps.procedural import CityConfig, generate_city
from pipeline.sim.simulate import simulate_tours
from review import server as view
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
    publish_features(sessions, DEFAULT_REGION, rid, jobs, changed, "vote")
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
        # the page's vector tiles: one that holds the first map feature, and addresses off the pyramid
        lon_deg, lat_deg = lon, lat
        z, n = 16, 1 << 16
        x = int((lon_deg + 180) / 360 * n)
        y = int((1 - math.asinh(math.tan(math.radians(lat_deg))) / math.pi) / 2 * n)
        with urllib.request.urlopen(f"{base}api/tiles/{z}/{x}/{y}.pbf", timeout=10) as r:
            assert r.headers["Content-Type"] == "application/vnd.mapbox-vector-tile"
            names = {layer.name for layer in Tile.FromString(r.read()).layers}
        assert "map" in names
        for bad in ("17/0/0", f"{z}/{n}/0", "1/0", "a/0/0", "1/0/0/0", "-1/0/0"):
            assert _request(f"{base}api/tiles/{bad}.pbf") == 404, bad
        assert _get(base + "api/nothing")[0] == 404
        with urllib.request.urlopen(base, timeout=10) as r:
            assert b"app.js" in r.read()
    # the full release has no parent: an empty diff
    assert view.load_payloads(engine, full).collections["diff"] == {"type": "FeatureCollection", "features": []}
    engine.dispose()


def test_view_without_the_built_page_names_the_command_that_builds_it(
    releases: tuple[str, int, int], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(view, "STATIC_DIR", tmp_path / "nowhere")
    assert main(["view", "--db", releases[0]]) == 2
    assert view.BUILD_COMMAND in capsys.readouterr().err


def test_the_page_draws_every_layer_in_headless_chromium(
    releases: tuple[str, int, int], built_page: None, chromium: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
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
    assert page["drawn"] == counts  # every feature of every layer is in the first view's tiles
    assert f"map {counts['map']}" in out
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 10_000
    engine.dispose()


@pytest.fixture(scope="module")
def with_changes(releases: tuple[str, int, int]) -> tuple[str, int, list[int]]:
    """The full release with two changes of the world added around two of its features: (URL,
    release, the changes' ids). The page does not judge changes, it shows and records decisions."""
    from db import queries as q
    from pipeline.release.changes import ChangeRow

    url, full, _ = releases
    engine = make_engine(url)
    sessions = session_factory(engine)
    with sessions.begin() as s:
        boxes = [
            shapely.box(*shapely.from_wkb(f.geometry_wkb).buffer(1.0).bounds) for f in q.features_of_release(s, full)
        ]
        apart = next(b for b in boxes[1:] if not b.intersects(boxes[0]))  # two places, one tile, class and kind
        rows = [
            ChangeRow(full, "divider", "removed", 0, 0, shapely.to_wkb(b), 2 * 10**18, 10**18, 12, 10, 14.0, 8.0)
            for b in (boxes[0], apart)
        ]
        q.add_changes(s, full, rows)
        ids = [i for i, _ in q.changes_with_ids(s, full)]
    engine.dispose()
    return url, full, ids


def _request(url: str, *, host: str | None = None, origin: str | None = None, body: bytes | None = None) -> int:
    req = urllib.request.Request(url, data=body, method="POST" if body is not None else "GET")
    if host is not None:
        req.add_header("Host", host)
    if origin is not None:
        req.add_header("Origin", origin)
    if body is not None:
        req.add_header("Content-Type", "application/json")
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return int(r.status)
    except urllib.error.HTTPError as e:
        return int(e.code)


def test_the_page_answers_its_own_host_only_and_takes_decisions_from_its_own_origin(
    with_changes: tuple[str, int, list[int]], built_page: None
) -> None:
    url, full, ids = with_changes
    engine, writer = make_engine(url, read_only=True), make_engine(url)
    decision = json.dumps({"reviewer": "mapper", "comment": "checked"}).encode()
    with view.serving(view.load_payloads(engine, full, writer)) as base:
        origin = base.rstrip("/")
        port = origin.rsplit(":", 1)[1]
        # DNS rebinding: a foreign name that resolves here gets nothing
        assert _request(base + "api/layers/map.geojson", host=f"attacker.example:{port}") == 421
        assert _request(base + "api/layers/map.geojson", host=f"localhost:{port}") == 200
        assert _request(base + "%00") == 400
        assert _request(base + "assets/") == 404  # no listing
        assert _request(base + "app.js.map") == 404 and _request(base + ".gnmap-built") == 404
        target = f"{base}api/changes/{ids[0]}/reject"
        assert _request(target, body=decision) == 403  # no Origin: not from this page
        assert _request(target, body=decision, origin="http://attacker.example") == 403
        assert _request(target, body=b"{", origin=origin) == 400
        assert _request(f"{base}api/changes/{ids[0]}/delete", body=decision, origin=origin) == 404
        assert _request(target, body=decision, origin=origin) == 200
        _, _, layer = _get(base + "api/layers/changes.geojson")
        status = {f["properties"]["id"]: f["properties"]["status"] for f in layer["features"]}
        assert status == {ids[0]: "rejected", ids[1]: "open"}
    with view.serving(view.load_payloads(engine, full)) as base:  # started read-only
        assert _request(f"{base}api/changes/{ids[1]}/confirm", body=decision, origin=base.rstrip("/")) == 503
    engine.dispose()
    writer.dispose()


def test_a_mapper_confirms_and_rejects_changes_on_the_page_in_headless_chromium(
    with_changes: tuple[str, int, list[int]], built_page: None, chromium: None, tmp_path: Path
) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    from review.browser import headless_chromium

    url, full, ids = with_changes
    engine, writer = make_engine(url, read_only=True), make_engine(url)
    with view.serving(view.load_payloads(engine, full, writer)) as base, headless_chromium(tmp_path) as d:
        d.get(base)
        WebDriverWait(d, 30).until(lambda drv: drv.execute_script("return (window.gnmapView || {}).loaded"))
        for change_id, decision in ((ids[0], "confirm"), (ids[1], "reject")):
            assert d.execute_script(f"return window.gnmapView.openChange({change_id})") is True
            WebDriverWait(d, 10).until(lambda drv, i=change_id: drv.find_elements(By.ID, f"reviewer-{i}"))
            d.find_element(By.ID, f"reviewer-{change_id}").send_keys("mapper-ui")
            d.find_element(By.ID, f"comment-{change_id}").send_keys(f"{decision}ed on site")
            d.find_element(By.ID, f"{decision}-{change_id}").click()
            WebDriverWait(d, 10).until(
                lambda drv, i=change_id: (
                    (drv.execute_script("return window.gnmapView.lastDecision") or {}).get("id") == i
                )
            )
            d.execute_script("window.gnmapView.closePopup()")
    from service.changes import list_changes

    listed = {c.change_id: c for c in list_changes(session_factory(writer), full, include_hidden=True)}
    assert listed[ids[0]].status == "confirmed" and listed[ids[1]].status == "rejected"
    assert listed[ids[0]].review is not None and listed[ids[0]].review.comment == "confirmed on site"
    assert listed[ids[1]].review is not None and listed[ids[1]].review.reviewer == "mapper-ui"
    engine.dispose()
    writer.dispose()


def test_bound_to_every_address_in_a_container_it_still_answers_loopback_names_only(
    with_changes: tuple[str, int, list[int]], built_page: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    """GNMAP_VIEW_BIND=0.0.0.0 (docker/compose.yaml's review service) moves the socket, not the
    checks: a request must still name 127.0.0.1 or localhost."""
    url, full, _ = with_changes
    monkeypatch.setattr(view, "BIND", "0.0.0.0")
    engine = make_engine(url, read_only=True)
    server = view.make_view_server(view.load_payloads(engine, full), 0, quiet=True)
    assert server.server_address[0] == "0.0.0.0"
    server.server_close()
    with view.serving(view.load_payloads(engine, full)) as base:
        port = base.rstrip("/").rsplit(":", 1)[1]
        assert _request(base + "api/layers/map.geojson", host=f"127.0.0.1:{port}") == 200
        assert _request(base + "api/layers/map.geojson", host=f"192.0.2.7:{port}") == 421
    engine.dispose()
