"""The input boundary: tour formats (gnmap-tour/1, GeoJSON tours) and their validation, GeoJSON map
layers and regions, the file reader, stored records, regions.
"""
