"""The frame reward for Stable-Baselines3's VecEnv (DummyVecEnv, SubprocVecEnv): an optional extra
(pip install open-liv[rl])."""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env import VecEnvWrapper

from ..reward import RewardModel
from .vector import FrameRewards, RewardMix, info_success


class LIVVecEnvReward(VecEnvWrapper):
    """An SB3 VecEnv whose reward comes from `mix`: every sub-env's new frame (and the first frame of
    each sub-env SB3 reset after it) scored in one batched call per vector step. Each sub-env must be
    wrapped in `FrameInfo`. SB3 resets a finished sub-env within the step: the episode's last frame is
    the one `FrameInfo` rendered before that reset, so the last transition is scored like the others.
    `info["env_reward"]` keeps the env's own reward, `info["liv_value"]` the value of the new frame."""

    def __init__(self, venv, mix: RewardMix, model: RewardModel | None = None):
        super().__init__(venv)
        self.rewards = FrameRewards(mix, model, venv.num_envs)

    def reset(self):
        obs = self.venv.reset()
        infos = self.venv.reset_infos
        if self.rewards.mix.uses_model:
            self.rewards.started(list(range(self.num_envs)), [self._frame(info) for info in infos])
        for info in infos:
            info.pop("frame", None)
        return obs

    @staticmethod
    def _frame(info: dict) -> np.ndarray:
        if "frame" not in info:
            raise ValueError("the sub-envs hand over no frame: wrap each in open_liv.rl.FrameInfo (it renders in "
                             "the sub-env)")
        return info.pop("frame")

    def step_wait(self):
        obs, env_reward, dones, infos = self.venv.step_wait()
        mix = self.rewards.mix
        frames = [self._frame(info) for info in infos] if mix.uses_model else None
        resets = [i for i in range(self.num_envs) if dones[i]]
        reset_frames = ([self._frame(self.venv.reset_infos[i]) for i in resets] if mix.uses_model else [])
        success = (np.array([info_success(info, "LIVVecEnvReward") for info in infos]) if mix.uses_success
                   else None)
        reward, values = self.rewards.stepped(frames, success, np.asarray(env_reward), resets, reset_frames)
        for i, info in enumerate(infos):
            info["env_reward"] = float(env_reward[i])
            info.pop("frame", None)
            if values is not None:
                info["liv_value"] = float(values[i])
        for info in self.venv.reset_infos:
            info.pop("frame", None)
        return obs, reward.astype(np.float32), dones, infos
