"""Helpers the tests, benchmarks and scripts share (instead of tests importing each other)."""
