"""Benchmarks: `make bench` runs every `bench/bench_*.py` module in turn."""
