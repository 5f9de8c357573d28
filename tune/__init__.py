"""Gradient-based gain tuning through the simulator (see the tuner issue)."""
