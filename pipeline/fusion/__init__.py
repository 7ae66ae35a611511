"""Fusion methods: many tours' tile rasters -> one fused per-pixel class probability map."""
