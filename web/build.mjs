// Bundle the review page of `gnmap view` into dist/: app.js (an ES module) + app.css (MapLibre's
// CSS included), MapLibre's worker beside them, index.html. No CDN, no tile server outside this
// project: the page loads nothing from anywhere but its own server.
import { copyFileSync, mkdirSync, rmSync } from "node:fs";
import { build } from "esbuild";

rmSync("dist", { recursive: true, force: true });
mkdirSync("dist");
await build({
  entryPoints: ["src/app.js"],
  bundle: true,
  minify: true,
  format: "esm", // MapLibre 6 is ES modules; app.js finds its worker by import.meta.url
  sourcemap: false, // no source maps served (docs/security.md)
  target: ["es2022"],
  outdir: "dist",
  loader: { ".png": "file", ".svg": "file" },
  assetNames: "assets/[name]-[hash]",
  logLevel: "warning",
});
copyFileSync("node_modules/maplibre-gl/dist/maplibre-gl-worker.mjs", "dist/maplibre-gl-worker.mjs");
copyFileSync("src/index.html", "dist/index.html");
copyFileSync("node_modules/maplibre-gl/LICENSE.txt", "dist/LICENSE-maplibre-gl.txt"); // BSD-3-Clause: its notice goes along
