"""Benchmark commands; each prints one JSON object."""
