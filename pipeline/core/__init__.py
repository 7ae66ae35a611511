"""Shared by every stage: map elements, tours, polyline and ring geometry with affine transforms,
projection, the tile grid, atomic files, stage timing and the process environment.
"""
