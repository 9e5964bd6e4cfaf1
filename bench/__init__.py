"""Benchmarks (speed, memory, accuracy); not run by the test suite."""
