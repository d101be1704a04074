"""Benchmarks, one module per measurement (``python -m experiments.bench NAME``), on a
shared harness (``harness``)."""
