"""Ground-truth maps: real (Lanelet2) and procedural, as a :class:`RoadMap`."""
