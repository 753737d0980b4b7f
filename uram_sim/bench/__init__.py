"""Measurement: speed benchmarks now; offline and closed-loop benchmarks later."""
