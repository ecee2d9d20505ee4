"""Benchmarks. Each module here exposes ``run(cfg: RigConfig, quick: bool) -> dict`` that
times our code *and a baseline in the same run* and prints a small table with the ratio
ours/baseline (these machines are noisy; absolute numbers are reported too, never asserted).
"""
