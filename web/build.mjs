// Bundle the review page of `gnmap view` into dist/: app.js + app.css (Leaflet's CSS and images
// included), index.html beside them. No CDN, no tile server: the page loads nothing from outside.
import { copyFileSync, mkdirSync, rmSync } from "node:fs";
import { build } from "esbuild";

rmSync("dist", { recursive: true, force: true });
mkdirSync("dist");
await build({
  entryPoints: ["src/app.js"],
  bundle: true,
  minify: true,
  sourcemap: false, // no source maps served (docs/security.md)
  target: ["es2020"],
  outdir: "dist",
  loader: { ".png": "file", ".svg": "file" },
  assetNames: "assets/[name]-[hash]",
  logLevel: "warning",
});
copyFileSync("src/index.html", "dist/index.html");
copyFileSync("node_modules/leaflet/LICENSE", "dist/LICENSE-leaflet.txt"); // BSD-2-Clause: its notice goes along
