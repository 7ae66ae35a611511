"""``gnmap view``: a release on an interactive web map, served on 127.0.0.1 only.

Orchestration only: the rows are read once, at start, through the read-only functions of
:mod:`service.reading` (a published release never changes), and served beside the page that
``scripts/build_web.sh`` bundles into ``web/dist/`` (MapLibre GL JS, no CDN, no tile server):

- ``/api/release``: id, region, kind, status, method, created_at, parent_id, features per layer,
  the features' bounds (lon/lat) and the tiles' largest zoom;
- ``/api/tiles/<z>/<x>/<y>.pbf``: a Mapbox Vector Tile with the layers ``map``, ``provisional``
  and ``diff`` (vs the parent release, each feature with ``kind`` added / removed / moved), cut
  on demand and kept (:class:`pipeline.export.vector_tiles.VectorTileSet`): the browser holds
  what its view shows, not the city;
- ``/api/layers/<name>.geojson`` for ``map``, ``provisional``, ``diff`` (the whole layer, for a
  download) and ``changes`` (the changes of the world the release detected, each with its id and
  mapper's decision, read at every request: :func:`service.changes.changes_geojson`; the page
  loads this one whole: a release lists few);
- ``POST /api/changes/<id>/confirm`` and ``.../reject`` with ``{"reviewer", "comment"}``: a
  mapper's decision (:func:`service.changes.review_change`), when the page was started with a
  writable database.

Every feature is in lon/lat degrees (RFC 7946), properties as ``gnmap export`` writes them.

What it accepts (``docs/security.md``): requests whose ``Host`` is this server's own loopback
address (a page elsewhere that rebinds its DNS name to 127.0.0.1 gets 421, not the map); a
decision only from a page of this origin (``Origin`` must match) as a JSON body of at most
:data:`MAX_BODY_BYTES`; no directory listings, no source maps; a path with a NUL byte is 400.
"""

from __future__ import annotations

import json
import os
import tempfile
import threading
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache, partial
from http import HTTPStatus
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Protocol

from sqlalchemy.engine import Engine
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from db.session import session_factory
from pipeline.export.vector_tiles import MAX_ZOOM, VectorTileSet, valid_tile
from pipeline.release.reviews import Decision
from service.changes import changes_geojson, review_change
from service.reading import release_diff_geojson, release_layer_geojson, release_summary

#: The only address the page is served on: it shows the whole map to whoever reaches it. Requests
#: must name it (or ``localhost``) in their Host and Origin headers, wherever the socket is bound.
HOST = "127.0.0.1"
#: The address the socket binds: :data:`HOST`, except in a container (``GNMAP_VIEW_BIND=0.0.0.0``),
#: whose port the host publishes on its own loopback only (``docker/compose.yaml``, ``review``).
BIND = os.environ.get("GNMAP_VIEW_BIND", HOST)
#: Where ``scripts/build_web.sh`` writes the bundled page (not committed); ``GNMAP_WEB_DIR`` where
#: the package is installed away from its checkout (the Docker image builds the page into /app).
STATIC_DIR = Path(os.environ.get("GNMAP_WEB_DIR") or Path(__file__).resolve().parents[1] / "web" / "dist")
BUILD_COMMAND = "scripts/build_web.sh"
LAYERS = ("map", "provisional", "diff", "changes")
#: The layers in the vector tiles (the changes are few, and their decisions change: GeoJSON).
TILE_LAYERS = ("map", "provisional", "diff")
#: Encoded tiles kept per page (a 1400 x 1000 px view needs about 12; a tile of a dense city
#: quarter is about 100 kB at the zoom of a whole district).
TILE_CACHE_SIZE = 4096
#: Largest request body accepted (a decision: a name and a comment).
MAX_BODY_BYTES = 8192


class _TileFunction(Protocol):
    def __call__(self, z: int, x: int, y: int) -> bytes: ...


@dataclass(frozen=True, slots=True)
class ViewPayloads:
    """What one release's page serves: ``release`` (its summary, JSON, UTF-8), ``collections``
    (the tile layers as GeoJSON, lon/lat), ``tile`` (``z, x, y`` -> MVT bytes, cached), and the
    session factories of the changes: ``sessions`` reads them at every request, ``reviews`` may
    write decisions (None: read-only)."""

    release_id: int
    release: bytes
    collections: dict[str, dict[str, Any]]
    tile: _TileFunction
    sessions: sessionmaker[Session]
    reviews: sessionmaker[Session] | None = None

    def changes(self) -> bytes:
        return _json(changes_geojson(self.sessions, self.release_id))

    def layer(self, name: str) -> bytes | None:
        """A whole layer as GeoJSON (encoded at each request: a download, not the page's path)."""
        if name == "changes":
            return self.changes()
        collection = self.collections.get(name)
        return None if collection is None else _json(collection)


def load_payloads(engine: Engine, release_id: int, review_engine: Engine | None = None) -> ViewPayloads:
    """Read everything the page shows of ``release_id`` (map, provisional, diff vs parent, changes);
    ``review_engine``: a writable engine for mappers' decisions (None: the page only shows them)."""
    sessions = session_factory(engine)
    collections = {
        "map": release_layer_geojson(engine, release_id, provisional=False),
        "provisional": release_layer_geojson(engine, release_id, provisional=True),
        "diff": release_diff_geojson(engine, release_id),
    }
    tiles = VectorTileSet(collections)
    summary = release_summary(engine, release_id)
    summary["layers"] = {**tiles.counts(), "changes": len(changes_geojson(sessions, release_id)["features"])}
    summary["diff_kinds"] = dict(Counter(f["properties"]["kind"] for f in collections["diff"]["features"]))
    summary["bounds"] = tiles.bounds_lonlat_deg()
    summary["max_zoom"] = MAX_ZOOM
    summary["reviews"] = review_engine is not None
    reviews = session_factory(review_engine) if review_engine is not None else None
    tile = lru_cache(maxsize=TILE_CACHE_SIZE)(tiles.tile)
    return ViewPayloads(release_id, _json(summary), collections, tile, sessions, reviews)


def _tile_address(path: str) -> tuple[int, int, int] | None:
    """``/api/tiles/<z>/<x>/<y>.pbf`` -> (z, x, y) of a tile of the pyramid, else None."""
    parts = path.removeprefix("/api/tiles/").removesuffix(".pbf").split("/")
    if len(parts) != 3 or not all(p.isascii() and p.isdigit() and len(p) <= 6 for p in parts):
        return None
    z, x, y = (int(p) for p in parts)
    return (z, x, y) if valid_tile(z, x, y) else None


def _json(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode("utf-8")


def static_dir() -> Path:
    """The built page; ``FileNotFoundError`` naming the command that builds it when absent."""
    if not (STATIC_DIR / "index.html").is_file():
        raise FileNotFoundError(
            f"the review page is not built ({STATIC_DIR} has no index.html): run `{BUILD_COMMAND}`"
            " (needs Node.js and npm; `make env` runs it too)"
        )
    return STATIC_DIR


class _Handler(SimpleHTTPRequestHandler):
    """The static page from ``directory``, the release's JSON under ``/api/``."""

    def __init__(self, *args: Any, payloads: ViewPayloads, quiet: bool, **kwargs: Any) -> None:
        self.payloads = payloads
        self.quiet = quiet
        super().__init__(*args, **kwargs)

    def _own_host(self) -> bool:
        """The request names this server (DNS rebinding: a foreign name resolved to 127.0.0.1)."""
        port = self.server.server_address[1]
        return self.headers.get("Host", "") in {f"{HOST}:{port}", f"localhost:{port}"}

    def do_GET(self) -> None:
        if not self._own_host():
            self.send_error(HTTPStatus.MISDIRECTED_REQUEST, "unknown Host")
            return
        path = self.path.split("?", 1)[0]
        if "%00" in path or "\x00" in path:
            self.send_error(HTTPStatus.BAD_REQUEST, "NUL in path")
        elif path.endswith(".map") or "/." in path:  # source maps, the build stamp, dotfiles
            self.send_error(HTTPStatus.NOT_FOUND)
        elif path == "/api/release":
            self._send_json(self.payloads.release, "application/json")
        elif path.startswith("/api/tiles/") and path.endswith(".pbf"):
            address = _tile_address(path)
            if address is None:
                self.send_error(HTTPStatus.NOT_FOUND, f"tiles are /api/tiles/<z>/<x>/<y>.pbf, zoom 0 to {MAX_ZOOM}")
            else:
                self._send_json(self.payloads.tile(*address), "application/vnd.mapbox-vector-tile")
        elif path.startswith("/api/layers/") and path.endswith(".geojson"):
            body = self.payloads.layer(path.removeprefix("/api/layers/").removesuffix(".geojson"))
            if body is None:
                self.send_error(HTTPStatus.NOT_FOUND, f"no layer (layers: {', '.join(LAYERS)})")
            else:
                self._send_json(body, "application/geo+json")
        elif path.startswith("/api/"):
            self.send_error(HTTPStatus.NOT_FOUND)
        else:
            super().do_GET()

    def do_POST(self) -> None:
        """A mapper's decision: ``/api/changes/<id>/confirm|reject``, JSON ``{reviewer, comment}``."""
        port = self.server.server_address[1]
        if not self._own_host():
            self.send_error(HTTPStatus.MISDIRECTED_REQUEST, "unknown Host")
            return
        if self.headers.get("Origin") not in {f"http://{HOST}:{port}", f"http://localhost:{port}"}:
            self.send_error(HTTPStatus.FORBIDDEN, "decisions only from this page")
            return
        parts = self.path.split("?", 1)[0].strip("/").split("/")
        if len(parts) != 4 or parts[:2] != ["api", "changes"] or parts[3] not in ("confirm", "reject"):
            self.send_error(HTTPStatus.NOT_FOUND)
            return
        if self.payloads.reviews is None:
            self.send_error(HTTPStatus.SERVICE_UNAVAILABLE, "this page was started read-only")
            return
        try:
            length = int(self.headers.get("Content-Length", "0"))
            if not 0 < length <= MAX_BODY_BYTES:
                raise ValueError(f"a JSON body of 1 to {MAX_BODY_BYTES} bytes")
            body = json.loads(self.rfile.read(length))
            if not isinstance(body, dict) or not isinstance(body.get("reviewer"), str):
                raise ValueError("expected {reviewer, comment}")
            comment = body.get("comment", "")
            if not isinstance(comment, str):
                raise ValueError("comment must be text")
            decision = Decision.CONFIRMED if parts[3] == "confirm" else Decision.REJECTED
            listed = review_change(self.payloads.reviews, int(parts[2]), decision, body["reviewer"], comment)
        except ValueError as exc:  # json.JSONDecodeError and int() are ValueErrors too
            self.send_error(HTTPStatus.BAD_REQUEST, str(exc)[:200])
            return
        except SQLAlchemyError as exc:  # e.g. a read-only database file
            self.send_error(HTTPStatus.SERVICE_UNAVAILABLE, f"the decision was not stored: {type(exc).__name__}")
            return
        self._send_json(_json(listed.as_dict()), "application/json")

    def list_directory(self, path: Any) -> None:
        """No listings: the page's files are known to it."""
        self.send_error(HTTPStatus.NOT_FOUND)
        return None

    def _send_json(self, body: bytes, content_type: str) -> None:
        """``body`` with ``content_type`` (UTF-8 text unless a vector tile), never cached: the
        same address serves another release when another page takes the port."""
        self.send_response(HTTPStatus.OK)
        binary = content_type == "application/vnd.mapbox-vector-tile"
        self.send_header("Content-Type", content_type if binary else f"{content_type}; charset=utf-8")
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: Any) -> None:
        if not self.quiet:
            super().log_message(format, *args)


def make_view_server(payloads: ViewPayloads, port: int = 0, *, quiet: bool = False) -> ThreadingHTTPServer:
    """A server of the page and ``payloads`` on 127.0.0.1:``port`` (0: a free port; the bound one
    is ``server.server_address[1]``), not yet serving."""
    handler = partial(_Handler, payloads=payloads, quiet=quiet, directory=str(static_dir()))
    return ThreadingHTTPServer((BIND, port), handler)


@contextmanager
def serving(payloads: ViewPayloads, port: int = 0, *, quiet: bool = True) -> Iterator[str]:
    """The view server in a background thread for the ``with`` block; yields its URL."""
    server = make_view_server(payloads, port, quiet=quiet)
    thread = threading.Thread(target=server.serve_forever, name="gnmap-view", daemon=True)
    thread.start()
    try:
        yield f"http://{HOST}:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()
        thread.join()


def render_png(url: str, out: Path, timeout_s: float = 60.0) -> dict[str, Any]:
    """Open the page at ``url`` in headless Chromium, wait until every layer has loaded
    (``window.gnmapView.loaded``), write a PNG of it to ``out``; returns ``window.gnmapView``.

    Raises:
        RuntimeError: no Chromium / Selenium, or the page did not load in ``timeout_s``.
    """
    from review.browser import headless_chromium

    with tempfile.TemporaryDirectory(prefix="gnmap-view-chromium-") as profile, headless_chromium(Path(profile)) as d:
        from selenium.common.exceptions import TimeoutException
        from selenium.webdriver.support.ui import WebDriverWait

        d.get(url)
        state = "return window.gnmapView || {}"
        settled = lambda drv: drv.execute_script(state).get("loaded") or "error" in drv.execute_script(state)  # noqa: E731
        try:
            WebDriverWait(d, timeout_s).until(settled)
        except TimeoutException:
            raise RuntimeError(f"{url}: the page did not load in {timeout_s:.0f} s") from None
        view = d.execute_script(state)
        if not view.get("loaded"):
            raise RuntimeError(f"{url}: the page could not load the release: {view.get('error')}")
        out.parent.mkdir(parents=True, exist_ok=True)
        d.save_screenshot(str(out))
        return dict(view)


def serve_view(engine: Engine, release_id: int, port: int, review_engine: Engine | None = None) -> None:
    """Serve the release's page on 127.0.0.1:``port`` until interrupted (Ctrl-C); mappers'
    decisions are written through ``review_engine`` (None: the page is read-only)."""
    server = make_view_server(load_payloads(engine, release_id, review_engine), port)
    print(f"release {release_id}: http://{HOST}:{server.server_address[1]}/ (Ctrl-C stops)", flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


def screenshot_view(engine: Engine, release_id: int, out: Path, port: int = 0) -> dict[str, Any]:
    """Render the release's page headless into the PNG ``out``; returns ``window.gnmapView``."""
    with serving(load_payloads(engine, release_id), port) as url:
        return render_png(url, out)
