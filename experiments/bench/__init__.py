"""Benchmarks that print figures, each against a peer measured in the same process."""
