"""Helpers shared by the benchmarks and the tests (problem definitions, the codac subprocess side)."""
