"""Reinforcement learning from a LIV reward (an optional extra: pip install open-liv[rl]): a frame reward
for vector envs (`vector`, `sb3`) and `liv rl train` / `liv rl eval` (`learner`, `evaluate`), SAC from
Stable-Baselines3 on a suite's tasks (MetaWorld, the kitchen)."""

__all__ = ["FrameInfo", "LIVVectorReward", "LIVVecEnvReward", "RewardMix", "RLConfig", "train_rl", "resume_rl",
           "evaluate_run"]

_HOMES = {"FrameInfo": "vector", "LIVVectorReward": "vector", "RewardMix": "vector", "LIVVecEnvReward": "sb3",
          "RLConfig": "config", "train_rl": "learner", "resume_rl": "learner", "evaluate_run": "evaluate"}


def __getattr__(name: str):
    if name in _HOMES:  # on use: gymnasium and Stable-Baselines3 are extras
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_HOMES[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
