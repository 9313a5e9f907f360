"""Benchmarks: ``python -m mvtrack.bench`` (``make bench``) runs every section."""
