"""Helpers for tests and examples: seeded fixture archives built from real actor modules
(:mod:`lightning_pdiff.testing.fixtures`)."""
