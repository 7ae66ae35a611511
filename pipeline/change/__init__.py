"""Time-aware fusion: which tours still describe the world (stage between raster and fusion)."""
