"""Scripts that compose the packages: the demo and the benchmarks."""
