"""Simulation: the MetaWorld suite (an optional extra: pip install open-liv[sim])."""
