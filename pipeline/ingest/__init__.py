"""The input boundary: tour formats (gnmap-tour/1, GeoJSON tours), validation, regions, per-tile
payloads.
"""
