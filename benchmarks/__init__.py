"""Benchmarks: print figures (``python -m benchmarks.<name> --json``); never timed tests."""

from __future__ import annotations

import argparse


def require_at_least_one(ap: argparse.ArgumentParser, args: argparse.Namespace, *names: str):
    """Exit through ``ap.error`` naming the first of the count options ``names`` below 1."""
    for name in names:
        value = getattr(args, name)
        if value < 1:
            ap.error(f"--{name} must be >= 1, got {value}")
