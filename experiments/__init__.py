"""Experiments: the paper's reproduction, studies and benchmarks. Settings live
at the top of each module; the logic lives in :mod:`ftdo_jax`."""
