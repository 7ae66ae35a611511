"""Scoring a map against ground truth: the paper's pixel metric, MapTR's Chamfer AP, map-level
evaluation.
"""
