"""``gnmap view``: a release on an interactive web map, served on 127.0.0.1 only.

Orchestration only: the rows are read once, at start, through the read-only functions of
:mod:`service.reading` (a published release never changes), and served as JSON beside the page that
``scripts/build_web.sh`` bundles into ``web/dist/`` (Leaflet, no CDN, no tile server):

- ``/api/release``: id, region, kind, status, method, created_at, parent_id, features per layer;
- ``/api/layers/<name>.geojson`` for ``map``, ``provisional``, ``diff`` (vs the parent release,
  each feature with ``kind`` added / removed / moved) and ``changes`` (the changes of the world
  the release detected, :func:`service.reading.release_changes_geojson`).

Every feature is in lon/lat degrees (RFC 7946), properties as ``gnmap export`` writes them.
"""

from __future__ import annotations

import json
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial
from http import HTTPStatus
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

from sqlalchemy.engine import Engine

from service.reading import release_changes_geojson, release_diff_geojson, release_layer_geojson, release_summary

#: The only address the page is served on: it shows the whole map to whoever reaches it.
HOST = "127.0.0.1"
#: Where ``scripts/build_web.sh`` writes the bundled page (not committed).
STATIC_DIR = Path(__file__).resolve().parents[1] / "web" / "dist"
BUILD_COMMAND = "scripts/build_web.sh"
LAYERS = ("map", "provisional", "diff", "changes")


@dataclass(frozen=True, slots=True)
class ViewPayloads:
    """The JSON documents of one release's page, encoded once (UTF-8): ``release`` and one per
    layer of :data:`LAYERS`."""

    release: bytes
    layers: dict[str, bytes]


def load_payloads(engine: Engine, release_id: int) -> ViewPayloads:
    """Read everything the page shows of ``release_id`` (map, provisional, diff vs parent, changes)."""
    layers = {
        "map": release_layer_geojson(engine, release_id, provisional=False),
        "provisional": release_layer_geojson(engine, release_id, provisional=True),
        "diff": release_diff_geojson(engine, release_id),
        "changes": release_changes_geojson(engine, release_id),
    }
    summary = release_summary(engine, release_id)
    summary["layers"] = {name: len(fc["features"]) for name, fc in layers.items()}
    return ViewPayloads(_json(summary), {name: _json(fc) for name, fc in layers.items()})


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

    def do_GET(self) -> None:
        path = self.path.split("?", 1)[0]
        if path == "/api/release":
            self._send_json(self.payloads.release, "application/json")
        elif path.startswith("/api/layers/") and path.endswith(".geojson"):
            body = self.payloads.layers.get(path.removeprefix("/api/layers/").removesuffix(".geojson"))
            if body is None:
                self.send_error(HTTPStatus.NOT_FOUND, f"no layer (layers: {', '.join(LAYERS)})")
            else:
                self._send_json(body, "application/geo+json")
        elif path.startswith("/api/"):
            self.send_error(HTTPStatus.NOT_FOUND)
        else:
            super().do_GET()

    def _send_json(self, body: bytes, content_type: str) -> None:
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", f"{content_type}; charset=utf-8")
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
    return ThreadingHTTPServer((HOST, port), handler)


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


def serve_view(engine: Engine, release_id: int, port: int) -> None:
    """Serve the release's page on 127.0.0.1:``port`` until interrupted (Ctrl-C)."""
    server = make_view_server(load_payloads(engine, release_id), port)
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
