"""Helpers shared by the tests and the benchmarks (synthetic batches); no test code."""
