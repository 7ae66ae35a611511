"""Ground-truth maps (real and procedural), the tour simulator, and training samples."""
