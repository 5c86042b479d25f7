"""What composes the packages: the steve-audio entry point (``main``), its command line
(``cli``), the sweep, the benchmarks and the demo."""
