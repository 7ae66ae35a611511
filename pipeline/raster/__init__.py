"""From world-frame tours to per-tile raster stacks, the fusion methods' input: what a tour gives
each tile (stored at ingest), drawing, and the observation stacks.
"""
