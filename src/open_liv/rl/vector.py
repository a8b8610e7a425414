"""Rewards from rendered frames for vectorised envs: every sub-env's frame of a vector step scored by
the model in one batched call, for gymnasium's sync and async vector envs (`LIVVectorReward`) and for
Stable-Baselines3's VecEnv (`open_liv.rl.sb3.LIVVecEnvReward`).

Each sub-env renders its own frame (`FrameInfo`, inside the sub-env: in its worker process for an
async or subprocess vector env) and hands it over in `info["frame"]`; the vector wrapper scores the
batch. A sub-env that an autoreset restarts hands over its last frame before the reset, so the last
transition of an episode is scored like every other.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from ..jobs import SettingError
from ..reward import RewardModel

REWARDS = ("model", "oracle-dense", "sparse", "model+sparse")
TERMS = ("potential", "value")


@dataclass(frozen=True)
class RewardMix:
    """What a run learns from, for the transition t -> t+1 (`reward.REWARD_CONVENTION`):

    - `model`: model_weight * term, term = value(t+1) - value(t) (`potential`, the project's convention)
      or value(t+1) (`value`), the model's similarity of the new frame to the goal (in `units`);
    - `oracle-dense`: the env's own shaped reward (MetaWorld's: the upper reference, no model);
    - `sparse`: success_weight * (success(t+1) - 1), -1 per step until the task is done, 0 after;
    - `model+sparse`: both terms summed (FuRL's mix is `value` with model_weight 0.05, success_weight 1).
    """

    kind: str = "model"
    term: str = "potential"
    model_weight: float = 1.0
    success_weight: float = 1.0

    def validate(self) -> None:
        if self.kind not in REWARDS:
            raise SettingError("{} must be one of " + ", ".join(REWARDS) + f"; got {self.kind!r}", "reward")
        if self.term not in TERMS:
            raise SettingError("{} must be potential or value; got " + repr(self.term), "model_term")
        for name in ("model_weight", "success_weight"):
            weight = getattr(self, name)
            if not math.isfinite(weight):
                raise SettingError("{} must be a finite number; got " + str(weight), name)
        used = {"model": ("model_weight",), "sparse": ("success_weight",),
                "model+sparse": ("model_weight", "success_weight")}.get(self.kind, ())
        for name in used:
            if getattr(self, name) == 0:
                raise SettingError("{} 0 leaves the " + self.kind + " reward without its term; give a nonzero "
                                   "weight" + (" or another {}" if self.kind == "model+sparse" else ""),
                                   name, *(("reward",) if self.kind == "model+sparse" else ()))

    @property
    def uses_model(self) -> bool:
        return self.kind in ("model", "model+sparse")

    @property
    def uses_success(self) -> bool:
        return self.kind in ("sparse", "model+sparse")

    def combine(self, model_term: np.ndarray | None, success: np.ndarray | None,
                env_reward: np.ndarray) -> np.ndarray:
        """The rewards of a batch of transitions from their parts (None where the mix needs none)."""
        if self.kind == "oracle-dense":
            return np.asarray(env_reward, dtype=np.float64)
        reward = np.zeros(len(env_reward))
        if self.uses_model:
            reward += self.model_weight * np.asarray(model_term, dtype=np.float64)
        if self.uses_success:
            reward += self.success_weight * (np.asarray(success, dtype=np.float64) - 1.0)
        return reward


def check_renders(env: gym.Env) -> None:
    """A ValueError unless `env` renders RGB frames (`render_mode="rgb_array"`)."""
    mode = getattr(env, "render_mode", None)
    if mode != "rgb_array":
        raise ValueError(f"a reward from frames needs an env made with render_mode='rgb_array'; this one has "
                         f"render_mode={mode!r} (e.g. gym.make(id, render_mode='rgb_array'))")


class FrameInfo(gym.Wrapper):
    """Renders after every reset and step and hands the frame over in `info["frame"]`, from inside the
    sub-env: a vector env that resets a finished sub-env in the same step (SB3's) still passes on the
    episode's last frame, and an async one renders in its workers, in parallel."""

    def __init__(self, env: gym.Env):
        check_renders(env)
        super().__init__(env)

    def _frame(self) -> np.ndarray:
        frame = self.env.render()
        if frame is None:
            raise RuntimeError("the env's render() returned None; make it with render_mode='rgb_array'")
        return np.asarray(frame)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, {**info, "frame": self._frame()}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "frame": self._frame()}


class FrameRewards:
    """The reward of each sub-env's transitions from its frames, in `mix`; `model` scores frames (None
    when the mix needs no model). Keeps each sub-env's last value (the potential's value(t))."""

    def __init__(self, mix: RewardMix, model: RewardModel | None, num_envs: int):
        mix.validate()
        if mix.uses_model and model is None:
            raise ValueError(f"the {mix.kind!r} reward needs a model (a RewardModel with a goal)")
        self.mix, self.model = mix, model
        self.last = np.full(num_envs, np.nan)

    def values(self, frames: list[np.ndarray]) -> np.ndarray:
        """The model's values of frames, all in one batched call."""
        assert self.model is not None
        if not frames:
            return np.zeros(0)
        return self.model.values(np.stack(frames)).astype(np.float64)

    def started(self, indices: list[int], frames: list[np.ndarray]) -> np.ndarray:
        """Sub-envs `indices` were reset to `frames` (one batched call): their values become value(t)."""
        if not self.mix.uses_model:
            return np.zeros(len(indices))
        values = self.values(frames)
        self.last[indices] = values
        return values

    def stepped(self, frames: list[np.ndarray] | None, success: np.ndarray | None, env_reward: np.ndarray,
                reset_indices: list[int], reset_frames: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray | None]:
        """Rewards and values of one vector step: every sub-env's new frame (`frames`), then the first
        frames of the sub-envs reset after it, all in one batched call. Returns (rewards, values)."""
        values = None
        term = None
        if self.mix.uses_model:
            assert frames is not None
            scored = self.values(list(frames) + list(reset_frames))
            values = scored[:len(frames)]
            term = values - self.last if self.mix.term == "potential" else values
            self.last[:] = values
            self.last[reset_indices] = scored[len(frames):]
        return self.mix.combine(term, success, env_reward), values


def info_success(info: dict, where: str) -> float:
    """An env's success flag from its step info (MetaWorld's `info["success"]`)."""
    if "success" not in info:
        raise ValueError(f"{where}: the env's step info has no 'success' (the sparse reward reads it; MetaWorld's "
                         "envs give it)")
    return float(info["success"])


class LIVVectorReward(gym.vector.VectorWrapper):
    """A gymnasium vector env (sync or async, NEXT_STEP or SAME_STEP autoreset) whose reward comes from
    `mix`: the model's values of all sub-envs' frames in one batched call per vector step. Each sub-env
    must be wrapped in `FrameInfo`. The env's own reward goes to `info["env_reward"]`, the values to
    `info["liv_value"]`. In NEXT_STEP mode the step that restarts a finished sub-env is no transition:
    its reward is 0, as the env's."""

    def __init__(self, env: gym.vector.VectorEnv, mix: RewardMix, model: RewardModel | None = None):
        super().__init__(env)
        self.mode = str(getattr(env.metadata.get("autoreset_mode"), "value", env.metadata.get("autoreset_mode",
                                                                                                "NextStep")))
        if self.mode not in ("NextStep", "SameStep"):
            raise ValueError(f"LIVVectorReward needs the NEXT_STEP or SAME_STEP autoreset mode; the vector env has "
                             f"{self.mode}")
        self.rewards = FrameRewards(mix, model, env.num_envs)
        self._restarting = np.zeros(env.num_envs, dtype=bool)

    @staticmethod
    def _frames(infos: dict) -> np.ndarray:
        if "frame" not in infos:
            raise ValueError("the sub-envs hand over no frame: wrap each in open_liv.rl.FrameInfo (it renders in "
                             "the sub-env)")
        return infos["frame"]

    def reset(self, **kwargs):
        obs, infos = self.env.reset(**kwargs)
        values = self.rewards.started(list(range(self.num_envs)), list(self._frames(infos)))
        self._restarting[:] = False
        return obs, {**infos, "liv_value": values}

    def step(self, actions):
        obs, env_reward, terminated, truncated, infos = self.env.step(actions)
        n, mix = self.num_envs, self.rewards.mix
        frames = list(self._frames(infos)) if mix.uses_model else None
        done = np.logical_or(terminated, truncated)
        resets: list[int] = []
        reset_frames: list[np.ndarray] = []
        if self.mode == "SameStep" and done.any():  # the new frame is the reset's; the episode's last is in final_info
            resets = [i for i in range(n) if done[i]]
            reset_frames = [frames[i] for i in resets] if frames is not None else []
            if frames is not None:
                for i in resets:
                    frames[i] = infos["final_info"]["frame"][i]
        success = None
        if mix.uses_success:
            source = [infos["final_info"] if self.mode == "SameStep" and done[i] else infos for i in range(n)]
            success = np.array([0.0 if self._restarting[i] else
                                info_success({"success": s["success"][i]} if "success" in s else {}, "LIVVectorReward")
                                for i, s in enumerate(source)])
        reward, values = self.rewards.stepped(frames, success, np.asarray(env_reward), resets, reset_frames)
        restarted = np.flatnonzero(self._restarting)
        reward[restarted] = 0.0  # NEXT_STEP: this step reset these sub-envs (values start over)
        if self.mode == "NextStep":
            self._restarting = done.copy()
        info = {**infos, "env_reward": np.asarray(env_reward)}
        if values is not None:
            info["liv_value"] = values
        return obs, reward, terminated, truncated, info

