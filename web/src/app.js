// The review page of `gnmap view`: one release on a Leaflet map (no base tiles, nothing loaded
// from outside this server). Layers: the map per class and the provisional layer, coloured by
// confidence; the difference to the parent release (off until chosen); the detected changes,
// each with its mapper's decision and, when the page may write, a form to confirm or reject it.
// When every layer has loaded, window.gnmapView = {loaded: true, counts: {...}, openChange(id)};
// after a decision, window.gnmapView.lastDecision is the change as stored.
import L from "leaflet";
import "leaflet/dist/leaflet.css";
import "./style.css";

const CLASSES = ["ped_crossing", "divider", "boundary"];
const LAYERS = ["map", "provisional", "diff", "changes"];
// Each class keeps one line style; colour is confidence (or, in the diff, the kind of change).
const CLASS_STYLE = {
  ped_crossing: { weight: 1.5, fillOpacity: 0.45 },
  divider: { weight: 2, dashArray: "6 4" },
  boundary: { weight: 3 },
};
const DIFF_COLOURS = { added: "#1a9850", removed: "#d73027", moved: "#fd8d3c" };
const CHANGES_COLOUR = "#e7298a";
const STATUS_STYLE = {
  open: { color: CHANGES_COLOUR, weight: 4 },
  confirmed: { color: "#7a0177", weight: 4 },
  rejected: { color: "#999999", weight: 2, dashArray: "4 4" },
};
// viridis, 9 stops from 0 to 1
const VIRIDIS = ["#440154", "#472d7b", "#3b528b", "#2c728e", "#21918c", "#28ae80", "#5ec962", "#addc30", "#fde725"];

window.gnmapView = { loaded: false };

function confidenceColour(confidence) {
  const t = Math.min(1, Math.max(0, Number(confidence) || 0)) * (VIRIDIS.length - 1);
  const i = Math.min(VIRIDIS.length - 2, Math.floor(t));
  const mix = (a, b, f) => Math.round(a + (b - a) * f);
  const rgb = (hex) => [1, 3, 5].map((k) => parseInt(hex.slice(k, k + 2), 16));
  const [a, b] = [rgb(VIRIDIS[i]), rgb(VIRIDIS[i + 1])];
  return `rgb(${a.map((v, k) => mix(v, b[k], t - i)).join(",")})`;
}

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

function geojsonLayer(collection, style, pane) {
  return L.geoJSON(collection, {
    pane,
    style: (feature) => style(feature.properties),
    onEachFeature: (feature, layer) => layer.bindPopup(popupHtml(feature.properties)),
  });
}

function byConfidence(extra) {
  return (p) => {
    const colour = confidenceColour(p.confidence);
    return { ...CLASS_STYLE[p.category], color: colour, fillColor: colour, ...extra };
  };
}

async function getJson(path) {
  const response = await fetch(path);
  if (!response.ok) throw new Error(`${path}: HTTP ${response.status} ${await response.text()}`);
  return response.json();
}

function legend(counts, diffKinds) {
  const control = L.control({ position: "bottomright" });
  control.onAdd = () => {
    const div = L.DomUtil.create("div", "legend");
    const classRows = CLASSES.map((c) => {
      const s = CLASS_STYLE[c];
      const cls = s.dashArray ? "swatch dashed" : "swatch";
      return `<div><span class="${cls}" style="background:#555;height:${s.weight}px"></span>${c}</div>`;
    }).join("");
    const kindRows = Object.entries(DIFF_COLOURS)
      .map(([k, c]) => `<div><span class="swatch" style="background:${c};height:6px"></span>${k}: ${diffKinds[k] || 0}</div>`)
      .join("");
    div.innerHTML =
      `<h4>confidence</h4><div class="ramp" style="background:linear-gradient(to right,${VIRIDIS.join(",")})"></div>` +
      `<div class="ticks"><span>0</span><span>0.5</span><span>1</span></div>` +
      `<h4>classes</h4>${classRows}` +
      `<h4>layers</h4><div><span class="swatch" style="background:#555;height:3px"></span>map: ${counts.map}</div>` +
      `<div><span class="swatch dashed" style="background:#aaa;height:2px"></span>provisional (below the publish threshold): ${counts.provisional}</div>` +
      `<h4>diff vs parent</h4>${kindRows}` +
      `<h4>changes of the world</h4><div id="changes-count">${counts.changes} changes</div>` +
      Object.entries(STATUS_STYLE)
        .map(([k, st]) => `<div><span class="swatch" style="background:${st.color};height:${st.weight}px"></span>${k}</div>`)
        .join("");
    return div;
  };
  return control;
}

async function main() {
  const map = L.map("map", { crs: L.CRS.EPSG3857, maxZoom: 24, zoomSnap: 0.25 });
  map.attributionControl.setPrefix('<a href="https://leafletjs.com">Leaflet</a> (BSD-2-Clause)');
  map.createPane("diff").style.zIndex = 350; // under the map's own features (overlayPane: 400)
  map.createPane("changes").style.zIndex = 450;

  const release = await getJson("/api/release");
  const collections = Object.fromEntries(
    await Promise.all(LAYERS.map(async (name) => [name, await getJson(`/api/layers/${name}.geojson`)])),
  );
  const title = document.getElementById("title");
  const parent = release.parent_id == null ? "no parent" : `parent ${release.parent_id}`;
  title.textContent = `GNMap release ${release.id} · region ${release.region} · ${release.kind} · ${release.method} · ${release.created_at.slice(0, 19).replace("T", " ")} · ${parent}`;

  const overlays = {};
  for (const c of CLASSES) {
    const features = collections.map.features.filter((f) => f.properties.category === c);
    overlays[`map: ${c} (${features.length})`] = geojsonLayer(
      { type: "FeatureCollection", features },
      byConfidence({}),
    ).addTo(map);
  }
  overlays[`provisional (${collections.provisional.features.length})`] = geojsonLayer(
    collections.provisional,
    byConfidence({ dashArray: "2 4", opacity: 0.7, fillOpacity: 0.15 }),
  ).addTo(map);
  overlays[`diff vs parent (${collections.diff.features.length})`] = geojsonLayer(
    collections.diff,
    (p) => ({ color: DIFF_COLOURS[p.kind] || "#777", fillColor: DIFF_COLOURS[p.kind] || "#777", weight: 7, opacity: 0.4, fillOpacity: 0.25 }),
    "diff",
  ); // off by default: it crowds the map; the layer control turns it on
  const changeLayers = {};
  const changesLayer = L.geoJSON(collections.changes, {
    pane: "changes",
    style: (feature) => STATUS_STYLE[feature.properties.status] || STATUS_STYLE.open,
    onEachFeature: (feature, layer) => {
      changeLayers[feature.properties.id] = layer;
      layer.bindPopup(() => changePopupHtml(feature.properties, release.reviews));
    },
  }).addTo(map);
  map.on("popupopen", (event) => {
    const form = event.popup.getElement().querySelector("form.review");
    if (!form) return;
    const id = Number(form.dataset.change);
    for (const button of form.querySelectorAll("button")) {
      button.addEventListener("click", async () => {
        const status = document.getElementById(`review-status-${id}`);
        const reviewer = document.getElementById(`reviewer-${id}`).value;
        const comment = document.getElementById(`comment-${id}`).value;
        try {
          const stored = await decide(id, button.dataset.decision, reviewer, comment);
          const layer = changeLayers[id];
          Object.assign(layer.feature.properties, stored);
          layer.setStyle(STATUS_STYLE[stored.status] || STATUS_STYLE.open);
          status.textContent = `${stored.status} by ${stored.reviewer}`;
          window.gnmapView.lastDecision = stored;
        } catch (error) {
          status.textContent = `not stored: ${error.message}`;
          window.gnmapView.lastError = String(error.message || error);
        }
      });
    }
  });
  overlays[`changes (${collections.changes.features.length})`] = changesLayer;
  L.control.layers(null, overlays, { collapsed: false }).addTo(map);
  L.control.scale({ imperial: false }).addTo(map);

  const counts = Object.fromEntries(LAYERS.map((name) => [name, collections[name].features.length]));
  const diffKinds = {};
  for (const f of collections.diff.features) diffKinds[f.properties.kind] = (diffKinds[f.properties.kind] || 0) + 1;
  legend(counts, diffKinds).addTo(map);

  const bounds = L.latLngBounds([]);
  for (const layer of Object.values(overlays)) {
    if (layer.getLayers().length) bounds.extend(layer.getBounds());
  }
  if (bounds.isValid()) map.fitBounds(bounds, { padding: [20, 20] });
  else map.setView([0, 0], 2);
  const openChange = (id) => {
    const layer = changeLayers[id];
    if (!layer) return false;
    layer.openPopup(layer.getBounds().getCenter());
    return true;
  };
  window.gnmapView = { loaded: true, counts, release, openChange };
}

main().catch((error) => {
  const title = document.getElementById("title");
  title.textContent = `could not load the release: ${error.message}`;
  title.classList.add("error");
  window.gnmapView = { loaded: false, error: String(error.message || error) };
});
