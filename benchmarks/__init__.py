"""Benchmarks: speed and memory measured side by side (`make bench`), never asserted in tests."""
