"""Benchmarks: the distance methods, the round trip over Zenoh, load, the scan pipeline; their trajectories."""
