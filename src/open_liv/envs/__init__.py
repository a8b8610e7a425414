"""Simulation: the MetaWorld suite and a LIV reward wrapper (an optional extra: pip install open-liv[sim])."""

__all__ = ["LIVRewardWrapper"]


def __getattr__(name: str):
    if name == "LIVRewardWrapper":  # on use: `envs.placements` imports without the [sim] extra
        from .wrappers import LIVRewardWrapper

        return LIVRewardWrapper
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
