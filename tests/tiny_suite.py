"""A third suite in one module, for the suite interface's test: a dot that an expert pushes right.

Registered with one line (`register_suite("tiny", "tests.tiny_suite:SUITE")`), it goes through `liv demos`
like MetaWorld and the kitchen."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from open_liv.envs.suite import Suite
from open_liv.tasks import Task

TASKS = {"push-right": Task("push-right", "push-right", "push the dot to the right", ("move the dot right",),
                            suite="tiny")}


class DotEnv(gym.Env):
    """A dot on a line: action[0] moves it; success once it is past 0.8."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, task: str, *, size: int, camera: str, seed: int):
        self.task, self.size, self.render_mode = TASKS[task], size, "rgb_array"
        self.rng = np.random.default_rng(seed)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)
        self.x, self.steps = 0.0, 0

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.x, self.steps = float(self.rng.uniform(-0.5, 0.0)), 0
        return np.array([self.x]), {"success": False}

    def step(self, action):
        self.x = float(np.clip(self.x + 0.1 * float(action[0]), -1.0, 1.0))
        self.steps += 1
        return np.array([self.x]), self.x, False, self.steps >= 40, {"success": self.x > 0.8}

    def render(self):
        image = np.zeros((self.size, self.size, 3), np.uint8)
        column = int((self.x + 1) / 2 * (self.size - 1))
        image[:, max(column - 1, 0):column + 2] = 255
        return image


class PushRight:
    def get_action(self, obs):
        return np.array([1.0, 0.0])


SUITE = Suite(name="tiny", title="Tiny", tasks=TASKS, default_tasks=("push-right",), cameras=("front",),
              default_camera="front", fps=10, episode_steps=40, demo_steps=40, state_dim=1, action_dim=2,
              robot_type="dot", extra="none", make_env=DotEnv, expert=lambda env, task=None: PushRight(),
              state=lambda obs: np.asarray(obs, dtype=np.float32))
