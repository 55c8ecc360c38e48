"""Benchmarks: print figures (``python -m benchmarks.<name> --json``); never timed tests."""
