"""Runnable pipelines: data generation, training, benchmarks (``ctt_rl.train``)."""
