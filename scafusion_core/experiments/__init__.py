"""Experiments on top of the engine: the Table II ablation (train, export, evaluate)."""
