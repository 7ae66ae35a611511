// The review page of `gnmap view`: one release on a MapLibre GL map, from vector tiles that the
// page's own server cuts from the release (no base map, nothing loaded from outside this server),
// so that a whole city opens as fast as a street. Layers: the map per class and the provisional
// layer, coloured by class or by confidence; the difference to the parent release (off until
// chosen); the detected changes, each with its mapper's decision and, when the page may write, a
// form to confirm or reject it.
// After the first view has drawn, window.gnmapView = {loaded, counts (the release's features per
// layer), drawn (distinct features per layer in the loaded tiles), firstViewMs, openChange(id),
// closePopup()}; after a decision, window.gnmapView.lastDecision is the change as stored.
import * as maplibregl from "maplibre-gl";
import "maplibre-gl/dist/maplibre-gl.css";
import "./style.css";

// The worker is a file of its own beside app.js (build.mjs copies it): no blob, no CDN.
maplibregl.setWorkerUrl(new URL("./maplibre-gl-worker.mjs", import.meta.url).href);

const CLASSES = ["ped_crossing", "divider", "boundary"];
const TILE_LAYERS = ["map", "provisional", "diff"];
// By class: three hues apart, and each class keeps a line style of its own (crossings filled,
// dividers dashed, boundaries solid and wider), so that the classes part at city scale too.
const CLASS_COLOURS = { ped_crossing: "#1f78b4", divider: "#e66101", boundary: "#222222" };
const DIFF_COLOURS = { added: "#1a9850", removed: "#d73027", moved: "#fd8d3c" };
const STATUS_COLOURS = { open: "#e7298a", confirmed: "#7a0177", rejected: "#999999" };
// viridis, 9 stops from 0 to 1
const VIRIDIS = ["#440154", "#472d7b", "#3b528b", "#2c728e", "#21918c", "#28ae80", "#5ec962", "#addc30", "#fde725"];
// Line widths in px by zoom: hairlines over a city, the street's scale close up.
const width = (px) => ["interpolate", ["exponential", 1.6], ["zoom"], 12, px * 0.35, 16, px, 20, px * 3];

window.gnmapView = { loaded: false };

function escapeHtml(text) {
  return String(text).replace(/[&<>"']/g, (c) => `&#${c.charCodeAt(0)};`);
}

function popupHtml(properties) {
  const rows = Object.entries(properties)
    .map(([k, v]) => {
      const value = typeof v === "number" && !Number.isInteger(v) ? v.toFixed(3) : v;
      return `<tr><td>${escapeHtml(k)}</td><td>${escapeHtml(value)}</td></tr>`;
    })
    .join("");
  return `<table class="popup-table">${rows}</table>`;
}

function changePopupHtml(properties, canReview) {
  const table = popupHtml(properties);
  if (!canReview) return table;
  const id = Number(properties.id);
  return (
    `${table}<form class="review" data-change="${id}">` +
    `<input id="reviewer-${id}" name="reviewer" placeholder="your name" maxlength="100" required />` +
    `<textarea id="comment-${id}" name="comment" placeholder="comment" maxlength="2000"></textarea>` +
    `<button type="button" id="confirm-${id}" data-decision="confirm">confirm</button>` +
    `<button type="button" id="reject-${id}" data-decision="reject">reject</button>` +
    `<div class="review-status" id="review-status-${id}"></div></form>`
  );
}

async function decide(id, decision, reviewer, comment) {
  const response = await fetch(`/api/changes/${id}/${decision}`, {
    method: "POST",
    headers: { "Content-Type": "application/json" },
    body: JSON.stringify({ reviewer, comment }),
  });
  if (!response.ok) throw new Error(`HTTP ${response.status} ${await response.text()}`);
  return response.json();
}

async function getJson(path) {
  const response = await fetch(path);
  if (!response.ok) throw new Error(`${path}: HTTP ${response.status} ${await response.text()}`);
  return response.json();
}

function colourExpression(mode) {
  if (mode === "confidence") {
    const stops = VIRIDIS.flatMap((c, i) => [i / (VIRIDIS.length - 1), c]);
    return ["interpolate", ["linear"], ["to-number", ["get", "confidence"], 0], ...stops];
  }
  return ["match", ["get", "category"], ...Object.entries(CLASS_COLOURS).flat(), "#777777"];
}

// The style layers of one tile layer (map or provisional), one group per class.
function classLayers(sourceLayer, provisional) {
  const layers = [];
  const faint = provisional ? 0.55 : 1;
  for (const c of CLASSES) {
    const base = { source: "release", "source-layer": sourceLayer, filter: ["==", ["get", "category"], c] };
    const group = provisional ? "provisional" : `map-${c}`;
    if (c === "ped_crossing") {
      layers.push({ ...base, id: `${sourceLayer}-${c}-fill`, type: "fill", metadata: { group }, paint: { "fill-color": colourExpression("class"), "fill-opacity": 0.35 * faint } });
    }
    const dash = provisional ? [1, 2] : c === "divider" ? [3, 2] : null;
    const paint = {
      "line-color": colourExpression("class"),
      "line-width": width(c === "boundary" ? 2.5 : c === "divider" ? 1.8 : 1.2),
      "line-opacity": faint,
      ...(dash ? { "line-dasharray": dash } : {}),
    };
    layers.push({ ...base, id: `${sourceLayer}-${c}-line`, type: "line", metadata: { group }, paint });
  }
  return layers;
}

function style(release) {
  const tiles = [`${location.origin}/api/tiles/{z}/{x}/{y}.pbf`];
  const source = { type: "vector", tiles, minzoom: 0, maxzoom: release.max_zoom, promoteId: "feature_id" };
  if (release.bounds) source.bounds = release.bounds;
  const kindColour = ["match", ["get", "kind"], ...Object.entries(DIFF_COLOURS).flat(), "#777777"];
  const statusColour = ["match", ["get", "status"], ...Object.entries(STATUS_COLOURS).flat(), STATUS_COLOURS.open];
  return {
    version: 8,
    sources: {
      release: source,
      changes: { type: "geojson", data: { type: "FeatureCollection", features: [] } },
    },
    layers: [
      { id: "background", type: "background", paint: { "background-color": "#f7f7f5" } },
      // the diff under the map's own features, off by default: it crowds the map
      { id: "diff", type: "line", source: "release", "source-layer": "diff", metadata: { group: "diff" }, layout: { visibility: "none" }, paint: { "line-color": kindColour, "line-width": width(7), "line-opacity": 0.45 } },
      ...classLayers("provisional", true),
      ...classLayers("map", false),
      { id: "changes-fill", type: "fill", source: "changes", metadata: { group: "changes" }, paint: { "fill-color": statusColour, "fill-opacity": 0.12 } },
      { id: "changes-line", type: "line", source: "changes", metadata: { group: "changes" }, paint: { "line-color": statusColour, "line-width": ["match", ["get", "status"], "rejected", 1.5, 3] } },
    ],
  };
}

// The panel: a switch per layer group with its feature count, the colour mode and the legend of
// every layer (each class, provisional, the diff's kinds, the changes' decisions).
function panel(map, counts, diffKinds, changesCount, setMode) {
  const div = document.getElementById("panel");
  const swatch = (colour, kind) => `<span class="swatch ${kind}" style="--c:${colour}"></span>`;
  const classKind = { ped_crossing: "fill", divider: "dashed", boundary: "solid" };
  const groups = [
    ...CLASSES.map((c) => [`map-${c}`, `${swatch(CLASS_COLOURS[c], classKind[c])}map: ${c}`, counts.map[c] || 0, true]),
    ["provisional", `${swatch("#777", "dotted")}provisional (below the publish threshold)`, counts.provisionalTotal, true],
    ["diff", `${swatch(DIFF_COLOURS.moved, "wide")}diff vs parent`, counts.diff, false],
    ["changes", `${swatch(STATUS_COLOURS.open, "solid")}changes of the world`, changesCount, true],
  ];
  const rows = groups
    .map(([g, label, n, on]) => `<label><input type="checkbox" data-group="${g}" ${on ? "checked" : ""}/> ${label} <span class="n">${n}</span></label>`)
    .join("");
  const kinds = Object.entries(DIFF_COLOURS).map(([k, c]) => `<div>${swatch(c, "wide")}${k}: ${diffKinds[k] || 0}</div>`).join("");
  const statuses = Object.entries(STATUS_COLOURS).map(([k, c]) => `<div>${swatch(c, "solid")}${k}</div>`).join("");
  div.innerHTML =
    `<h4>layers</h4>${rows}` +
    `<h4>colour</h4><select id="colour-mode"><option value="class">by class</option><option value="confidence">by confidence</option></select>` +
    `<div id="ramp" hidden><div class="ramp" style="background:linear-gradient(to right,${VIRIDIS.join(",")})"></div>` +
    `<div class="ticks"><span>0</span><span>0.5</span><span>1</span></div></div>` +
    `<h4>diff vs parent</h4>${kinds}<h4>changes' decisions</h4>${statuses}`;
  for (const box of div.querySelectorAll("input[data-group]")) {
    box.addEventListener("change", () => {
      for (const layer of map.getStyle().layers) {
        if (layer.metadata && layer.metadata.group === box.dataset.group) {
          map.setLayoutProperty(layer.id, "visibility", box.checked ? "visible" : "none");
        }
      }
    });
  }
  document.getElementById("colour-mode").addEventListener("change", (event) => {
    setMode(event.target.value);
    document.getElementById("ramp").hidden = event.target.value !== "confidence";
  });
}

function distinctDrawn(map) {
  const drawn = {};
  for (const name of TILE_LAYERS) {
    const ids = new Set(map.querySourceFeatures("release", { sourceLayer: name }).map((f) => f.properties.feature_id));
    drawn[name] = ids.size;
  }
  return drawn;
}

function centre(geometry) {
  const coords = JSON.stringify(geometry.coordinates).match(/-?\d+(\.\d+)?(e-?\d+)?/g).map(Number);
  const xs = coords.filter((_, i) => i % 2 === 0);
  const ys = coords.filter((_, i) => i % 2 === 1);
  return [(Math.min(...xs) + Math.max(...xs)) / 2, (Math.min(...ys) + Math.max(...ys)) / 2];
}

async function main() {
  const release = await getJson("/api/release");
  const changes = await getJson("/api/layers/changes.geojson");
  const title = document.getElementById("title");
  const parent = release.parent_id == null ? "no parent" : `parent ${release.parent_id}`;
  title.textContent = `GNMap release ${release.id} · region ${release.region} · ${release.kind} · ${release.method} · ${release.created_at.slice(0, 19).replace("T", " ")} · ${parent}`;

  const b = release.bounds;
  const map = new maplibregl.Map({
    container: "map",
    style: style(release),
    bounds: b ? [[b[0], b[1]], [b[2], b[3]]] : undefined,
    fitBoundsOptions: { padding: { top: 20, bottom: 20, left: 60, right: 300 } }, // clear of the panel
    center: b ? undefined : [0, 0],
    zoom: b ? undefined : 1,
    maxZoom: 22,
    attributionControl: { compact: false, customAttribution: '<a href="https://maplibre.org">MapLibre</a> (BSD-3-Clause)' },
  });
  map.addControl(new maplibregl.ScaleControl({ unit: "metric" }), "bottom-left");
  map.addControl(new maplibregl.NavigationControl({ showCompass: false }), "top-left");
  await new Promise((resolve, reject) => {
    map.once("load", resolve);
    map.once("error", (event) => reject(event.error || new Error("the map could not load")));
  });
  map.getSource("changes").setData(changes);

  const counts = { map: release.counts.map, provisionalTotal: release.layers.provisional, diff: release.layers.diff };
  const diffKinds = release.diff_kinds || {};
  const setMode = (mode) => {
    for (const layer of map.getStyle().layers) {
      if (!layer.metadata || !String(layer.metadata.group).match(/^(map-|provisional)/)) continue;
      map.setPaintProperty(layer.id, layer.type === "fill" ? "fill-color" : "line-color", colourExpression(mode));
    }
  };
  panel(map, counts, diffKinds, changes.features.length, setMode);

  let popup = null;
  const closePopup = () => {
    if (popup) popup.remove();
    popup = null;
  };
  const wireReview = (element) => {
    const form = element.querySelector("form.review");
    if (!form) return;
    const id = Number(form.dataset.change);
    for (const button of form.querySelectorAll("button")) {
      button.addEventListener("click", async () => {
        const status = document.getElementById(`review-status-${id}`);
        const reviewer = document.getElementById(`reviewer-${id}`).value;
        const comment = document.getElementById(`comment-${id}`).value;
        try {
          const stored = await decide(id, button.dataset.decision, reviewer, comment);
          const feature = changes.features.find((f) => Number(f.properties.id) === id);
          if (feature) Object.assign(feature.properties, stored);
          map.getSource("changes").setData(changes);
          status.textContent = `${stored.status} by ${stored.reviewer}`;
          window.gnmapView.lastDecision = stored;
        } catch (error) {
          status.textContent = `not stored: ${error.message}`;
          window.gnmapView.lastError = String(error.message || error);
        }
      });
    }
  };
  const openPopup = (lngLat, html) => {
    closePopup();
    popup = new maplibregl.Popup({ maxWidth: "360px" }).setLngLat(lngLat).setHTML(html).addTo(map);
    wireReview(popup.getElement());
  };
  const interactive = () => map.getStyle().layers.filter((l) => l.id !== "background" && map.getLayoutProperty(l.id, "visibility") !== "none").map((l) => l.id);
  map.on("click", (event) => {
    const { x, y } = event.point;
    const hits = map.queryRenderedFeatures([[x - 4, y - 4], [x + 4, y + 4]], { layers: interactive() });
    if (!hits.length) return;
    const change = hits.find((f) => f.source === "changes");
    if (change) {
      const full = changes.features.find((f) => Number(f.properties.id) === Number(change.properties.id));
      openPopup(event.lngLat, changePopupHtml(full ? full.properties : change.properties, release.reviews));
    } else {
      openPopup(event.lngLat, popupHtml({ layer: hits[0].sourceLayer, ...hits[0].properties }));
    }
  });
  for (const id of interactive()) {
    map.on("mouseenter", id, () => (map.getCanvas().style.cursor = "pointer"));
    map.on("mouseleave", id, () => (map.getCanvas().style.cursor = ""));
  }
  const openChange = (id) => {
    const feature = changes.features.find((f) => Number(f.properties.id) === Number(id));
    if (!feature) return false;
    openPopup(centre(feature.geometry), changePopupHtml(feature.properties, release.reviews));
    return true;
  };

  await new Promise((resolve) => (map.loaded() && map.areTilesLoaded() ? resolve() : map.once("idle", resolve)));
  window.gnmapView = {
    loaded: true,
    release,
    counts: { ...release.layers },
    drawn: { ...distinctDrawn(map), changes: changes.features.length },
    firstViewMs: Math.round(performance.now()),
    zoom: map.getZoom(),
    openChange,
    closePopup,
  };
}

main().catch((error) => {
  const title = document.getElementById("title");
  title.textContent = `could not load the release: ${error.message}`;
  title.classList.add("error");
  window.gnmapView = { loaded: false, error: String(error.message || error) };
});
