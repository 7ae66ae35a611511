"""Benchmarks: quality (the paper's table) and, later, performance."""
