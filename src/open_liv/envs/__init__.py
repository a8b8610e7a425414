"""Simulation: the MetaWorld suite and a LIV reward wrapper (an optional extra: pip install open-liv[sim])."""

from .wrappers import LIVRewardWrapper

__all__ = ["LIVRewardWrapper"]
