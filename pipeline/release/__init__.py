"""From fused tiles to a published release: stitching across tiles, stable feature ids, release diffs,
the publish plan.
"""
