"""Benchmarks: each module `bench/<topic>.py` has `run() -> list[(name, value, unit)]`."""
