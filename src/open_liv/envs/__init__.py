"""Simulation: the MetaWorld suite and a LIV reward wrapper (an optional extra: pip install open-liv[sim]).
`envs.placements` (the placement-seed table) imports without the extra."""

# torch, open_clip and torchvision (its dynamo, then triton) load before MuJoCo here: importing triton
# after MuJoCo's EGL context exists segfaults
from .. import reward as _reward  # noqa: F401

__all__ = ["LIVRewardWrapper"]


def __getattr__(name: str):
    if name == "LIVRewardWrapper":  # on use: gymnasium is part of the [sim] extra
        from .wrappers import LIVRewardWrapper

        return LIVRewardWrapper
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
