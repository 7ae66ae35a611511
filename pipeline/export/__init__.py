"""Read-side outputs of a release: GeoJSON and GeoPackage files, preview images."""
