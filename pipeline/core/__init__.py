"""Shared data model and geometry: map elements, tours, polylines and transforms, projection, the tile
grid, stage timing, process environment, atomic files, GeoJSON maps.
"""
