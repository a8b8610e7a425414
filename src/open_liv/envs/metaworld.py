"""MetaWorld v3 tasks with fast headless rendering, seeded placements and state save/restore.

Rendering uses one `mujoco.Renderer` per env with multisampling, shadows and reflections off (far
cheaper on a CPU, near-identical pictures). It never touches gymnasium's own viewer:
changing scene flags there makes later envs render black.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from ..tasks import DEFAULT_TASKS, TASKS, Task, get_task
from .rendering import BACKENDS, select_gl_backend  # noqa: F401 (their home before the suite interface)
from .suite import Suite

# The cameras every MetaWorld v3 scene names (the env checks the model's own list too).
CAMERAS = ("topview", "corner", "corner2", "corner3", "corner4", "behindGripper", "gripperPOV")
# Cameras whose image MuJoCo produces rotated by 180 degrees (their up axis points down).
ROTATED_CAMERAS = ("corner",)
@functools.lru_cache(maxsize=32)
def _mt1(env_name: str, seed: int):
    """metaworld.MT1 (about 1 s: it resets an env 50 times to draw its placement list), once per process."""
    select_gl_backend()
    import metaworld

    return metaworld.MT1(env_name, seed=seed)


@dataclass
class EnvState:
    """Everything `step` depends on: MuJoCo's integration state and MetaWorld's episode state."""

    physics: np.ndarray
    path_length: int
    prev_obs: np.ndarray
    rand_vec: np.ndarray
    last_stable_obs: np.ndarray | None = None
    sim_exception: bool = False  # once set, MetaWorld's step returns the last stable observation


def goal_sites(model) -> list[int]:
    """The ids of a MetaWorld model's goal-marker sites (named goal, goal_open, goal_close, ...)."""
    import mujoco

    return [i for i in range(model.nsite)
            if (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, i) or "").startswith("goal")]


class MetaWorldEnv(gym.Env):
    """One MetaWorld v3 task as a gymnasium env whose `render()` is the upright camera frame.

    Object placements are drawn per `reset` from the env's seeded generator (so one seed gives one
    sequence of placements: use different seeds for train and held-out splits). With `mt1_seed`, the
    resets walk MetaWorld's own placement list instead, `metaworld.MT1(env_name, seed=mt1_seed)
    .train_tasks` in order (50 per task, then from the start again): a set drawn another way.
    `goal_marker=False` makes MetaWorld's goal sites (the small green sphere at the drawer's or door's
    target, the faucet's two) invisible: a cue in the pixels that only the words should give. MetaWorld
    and the R3M, LOREL and VIP code draw them; physics and rewards do not depend on them.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(self, task: str | Task, *, size: int = 112, camera: str = "corner", seed: int = 0,
                 mt1_seed: int | None = None, goal_marker: bool = True):
        select_gl_backend()
        import mujoco

        self.task = task if isinstance(task, Task) else get_task(task)
        self.size, self.camera, self.render_mode = size, camera, "rgb_array"
        benchmark = _mt1(self.task.env_name, seed if mt1_seed is None else mt1_seed)
        env = benchmark.train_classes[self.task.env_name]()
        env.set_task(benchmark.train_tasks[0])
        self._placements = None if mt1_seed is None else list(benchmark.train_tasks)
        self._resets = 0
        if self._placements is None:
            env._freeze_rand_vec = False  # a fresh placement at every reset, drawn from env.np_random
            env.seeded_rand_vec = True
        env.seed(seed)
        self.env = env
        model = env.model
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
            raise ValueError(f"unknown camera {camera!r}; MetaWorld cameras: {', '.join(names)}")
        self.goal_marker = goal_marker
        if not goal_marker:
            for i in goal_sites(model):
                model.site_rgba[i, 3] = 0.0  # sites never collide: only the picture changes
        model.vis.quality.offsamples = 0  # read when the GL context is made
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, size)
        self._renderer = None
        self._rotated = camera in ROTATED_CAMERAS
        self.action_space = env.action_space
        self.observation_space = env.observation_space
        self._mujoco = mujoco

    @property
    def renderer(self):
        """MuJoCo's offscreen renderer, made at the first frame: making one costs about half a second (a GL
        context), which an env that only steps (the oracle's, a policy's spaces) never pays."""
        if self._renderer is None:
            mujoco = self._mujoco
            self._renderer = mujoco.Renderer(self.env.model, height=self.size, width=self.size)
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
                self._renderer.scene.flags[flag] = 0  # the skybox stays: it is the scene's background
        return self._renderer

    @property
    def max_path_length(self) -> int:
        return int(self.env.max_path_length)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        if seed is not None:
            self.env.seed(seed)
        if self._placements is not None:  # set_task fixes the placement that the next reset uses
            self.env.set_task(self._placements[self._resets % len(self._placements)])
            self._resets += 1
        obs, info = self.env.reset()
        return obs, info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        return self.env.step(action)

    def render(self) -> np.ndarray:
        """The camera frame, (size, size, 3) uint8, upright."""
        self.renderer.update_scene(self.env.data, camera=self.camera)
        image = self.renderer.render()
        return np.ascontiguousarray(image[::-1, ::-1]) if self._rotated else image

    def get_state(self) -> EnvState:
        """A snapshot to plan from: restoring it makes `step` repeat exactly."""
        m, d = self.env.model, self.env.data
        spec = self._mujoco.mjtState.mjSTATE_INTEGRATION
        physics = np.empty(self._mujoco.mj_stateSize(m, spec))
        self._mujoco.mj_getState(m, d, physics, spec)
        stable = self.env._last_stable_obs
        return EnvState(physics, int(self.env.curr_path_length), np.array(self.env._prev_obs, copy=True),
                        np.array(self.env._last_rand_vec, copy=True),
                        None if stable is None else np.array(stable, copy=True), bool(self.env._did_see_sim_exception))

    def set_state(self, state: EnvState) -> None:
        """Restore a snapshot taken in the current episode (same placement)."""
        if not np.array_equal(state.rand_vec, self.env._last_rand_vec):
            raise ValueError("the snapshot belongs to another episode (object placement differs); reset to it "
                             "first or take the snapshot in this episode")
        m, d = self.env.model, self.env.data
        spec = self._mujoco.mjtState.mjSTATE_INTEGRATION
        self._mujoco.mj_setState(m, d, state.physics, spec)
        self._mujoco.mj_forward(m, d)  # positions for rendering and the reward
        # mj_forward rewrites the solver's warm start (part of the integration state); put it back, so
        # the next step from a restored snapshot repeats bit for bit
        self._mujoco.mj_setState(m, d, state.physics, spec)
        self.env.curr_path_length = state.path_length
        self.env._prev_obs = np.array(state.prev_obs, copy=True)
        self.env._last_stable_obs = (None if state.last_stable_obs is None
                                     else np.array(state.last_stable_obs, copy=True))
        self.env._did_see_sim_exception = state.sim_exception

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.env.close()


def make_env(task: str, *, size: int = 112, camera: str = "corner", seed: int = 0) -> MetaWorldEnv:
    """A MetaWorld v3 task (short name `drawer-open` or `drawer-open-v3`) with fast rendering."""
    return MetaWorldEnv(task, size=size, camera=camera, seed=seed)


def expert_policy(task: str | Task):
    """The scripted expert shipped with MetaWorld for a task."""
    import warnings

    select_gl_backend()  # importing metaworld imports mujoco: an env made later in this process must still render
    from metaworld.policies import ENV_POLICY_MAP

    task = task if isinstance(task, Task) else get_task(task)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ENV_POLICY_MAP[task.env_name]()


def _make(task: str, *, size: int, camera: str, seed: int, hide_goal_marker: bool = False,
          mt1_seed: int | None = None) -> MetaWorldEnv:
    return MetaWorldEnv(task, size=size, camera=camera, seed=seed, mt1_seed=mt1_seed, goal_marker=not hide_goal_marker)


def _expert(env: MetaWorldEnv, task: str | None = None):
    return expert_policy(task or env.task)


SUITE = Suite(
    name="metaworld", title="MetaWorld", tasks=TASKS, default_tasks=tuple(DEFAULT_TASKS), cameras=CAMERAS,
    default_camera="corner", fps=80, episode_steps=500, demo_steps=300, state_dim=18, action_dim=4,
    robot_type="sawyer", extra="sim",
    make_env=_make, expert=_expert, state=lambda obs: np.asarray(obs[:18], dtype=np.float32),  # the current half
    options=("hide_goal_marker", "mt1_seed"))
"""MetaWorld v3 (the paper's first suite): 80 Hz control, 500-step episodes, MetaWorld's own scripted experts."""
