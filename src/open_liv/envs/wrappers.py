"""A gymnasium wrapper that replaces an env's reward by a LIV reward computed from its rendered frames."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from ..reward import RewardModel, potential_rewards


class LIVRewardWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Renders every step and returns the LIV reward for `text` (and/or a goal `image`).

    `kind="potential"` (default) gives value(t+1) − value(t) for the step t -> t+1 (`reward.REWARD_CONVENTION`,
    as `liv reward` and `liv relabel` write it); `kind="value"` the value of the new frame. The
    env's own reward is kept in `info["env_reward"]` and the value in `info["liv_value"]`. Works on any
    env whose `render()` returns an RGB frame (`render_mode="rgb_array"`).
    """

    def __init__(self, env: gym.Env, model, text: str | None = None, image: Any = None, *,
                 kind: str = "potential", units: str = "similarity"):
        gym.utils.RecordConstructorArgs.__init__(self, text=text, kind=kind, units=units)
        gym.Wrapper.__init__(self, env)
        if kind not in ("potential", "value"):
            raise ValueError(f"kind must be 'potential' or 'value'; got {kind!r}")
        if getattr(env, "render_mode", "rgb_array") != "rgb_array":
            raise ValueError(f"LIVRewardWrapper needs render_mode='rgb_array'; the env has {env.render_mode!r}")
        self.reward_model = RewardModel(model, text=text, image=image, units=units)
        self.kind = kind
        self._last_value: float | None = None

    def _value(self) -> float:
        frame = self.env.render()
        if frame is None:
            raise RuntimeError("the wrapped env's render() returned None; create it with render_mode='rgb_array'")
        return float(self.reward_model.values(np.asarray(frame)[None])[0])

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._last_value = self._value()
        info["liv_value"] = self._last_value
        return obs, info

    def step(self, action):
        obs, env_reward, terminated, truncated, info = self.env.step(action)
        value = self._value()
        if self._last_value is None:
            raise RuntimeError("call reset() before step()")
        if self.kind == "potential":
            reward = float(potential_rewards(np.array([self._last_value, value]))[0])
        else:
            reward = value
        self._last_value = value
        info = {**info, "env_reward": env_reward, "liv_value": value}
        return obs, reward, terminated, truncated, info
