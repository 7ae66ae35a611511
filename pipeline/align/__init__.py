"""Tour alignment: per-tour pose corrections against the consensus of the other tours."""
