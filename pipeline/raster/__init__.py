"""From world-frame tours to per-tile raster stacks, the fusion methods' input."""
