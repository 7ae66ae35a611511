"""Per-pixel class probabilities of a tile -> vector map elements."""
