"""FrankaKitchen (gymnasium-robotics `FrankaKitchen-v1`, MuJoCo) with fast headless rendering from placed
cameras, seeded placements, success per task, state save/restore and a scripted expert.

A placement is what varies between episodes: the robot's start pose (each arm joint offset uniformly by up
to `ARM_JITTER` rad) and the kitchen's position relative to the robot and the cameras (shifted in x and y by
up to `KITCHEN_SHIFT` m, the kettle with it), as R3M's randomised kitchen moved the kitchen between episodes.
Success is gymnasium-robotics' own rule, the task joints within 0.3 of their goal (the kettle's goal
shifted with the kitchen).
"""

from __future__ import annotations

import functools
import importlib
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from ..tasks import KITCHEN_PAPER_TASKS, KITCHEN_TASKS, Task
from .rendering import select_gl_backend
from .suite import Suite

ARM_JITTER = 0.1
KITCHEN_SHIFT = 0.03
FPS = 12  # 40 physics steps of 2 ms per action (gymnasium-robotics' frame skip): 12.5 Hz, rounded as it does
EPISODE_STEPS = 80  # the paper's demos are 50 steps; the hinge door needs up to 70 from the start pose

# Free cameras looking at the kitchen (MuJoCo's lookat / distance / azimuth / elevation): the relay-policy-
# learning view R3M calls default, and a view from either side. (The model's own two cameras, left_cap and
# right_cap, sit in the counter and see little of the tasks.)
VIEWS: dict[str, dict[str, Any]] = {
    "default": dict(lookat=(-0.2, 0.5, 2.0), distance=2.2, azimuth=70.0, elevation=-35.0),
    "left": dict(lookat=(-0.4, 0.5, 2.0), distance=2.1, azimuth=110.0, elevation=-35.0),
    "right": dict(lookat=(-0.1, 0.55, 2.1), distance=2.1, azimuth=40.0, elevation=-30.0),
}
CAMERAS = tuple(VIEWS)

SUCCESS_THRESHOLD = 0.3  # gymnasium-robotics' BONUS_THRESH


def _kitchen_module():
    """gymnasium-robotics' kitchen module, imported without the notice about its Adroit hand envs' rewards
    that the package prints to stderr when first imported (through `farama_notifications`, so no warnings
    filter reaches it): it is about other envs than the kitchen. Only that notice is dropped; anything else
    the import prints is passed on."""
    import contextlib
    import io
    import sys

    name = "gymnasium_robotics.envs.franka_kitchen.kitchen_env"
    if name in sys.modules:
        return sys.modules[name]
    printed = io.StringIO()
    try:
        with contextlib.redirect_stderr(printed):
            module = importlib.import_module(name)
    finally:
        text = printed.getvalue()
        try:
            from farama_notifications import notifications

            notices = list(notifications.get("gymnasium_robotics", {}).values())
        except (ImportError, AttributeError):  # no notices to know: pass everything on
            notices = []
        for notice in notices:
            text = text.replace(notice + "\n", "")
        sys.stderr.write(text)
    return module


@functools.lru_cache(maxsize=1)
def _kitchen_tables() -> tuple[dict, dict]:
    module = _kitchen_module()
    return module.OBS_ELEMENT_INDICES, module.OBS_ELEMENT_GOALS


@dataclass
class KitchenState:
    """Everything `step` depends on: MuJoCo's integration state, the controller's last joint reading, the
    observation-noise generator and the episode's placement."""

    physics: np.ndarray
    last_robot_qpos: np.ndarray
    rng_state: dict
    shift: np.ndarray
    steps: int
    extra: dict = field(default_factory=dict)


def _task(task: str | Task) -> Task:
    from ..tasks import get_task

    return task if isinstance(task, Task) else get_task(task, suite="kitchen")


class KitchenEnv(gym.Env):
    """One FrankaKitchen task as a gymnasium env whose `render()` is the camera frame; `info["success"]`
    says whether the task's joints are within gymnasium-robotics' threshold of their goal, and the reward is
    minus their distance from it."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": FPS}

    def __init__(self, task: str | Task, *, size: int = 112, camera: str = "default", seed: int = 0,
                 robot_noise_ratio: float = 0.01, object_noise_ratio: float = 0.0005):
        select_gl_backend()
        import mujoco

        _Kitchen = _kitchen_module().KitchenEnv

        self.task = _task(task)
        if camera not in CAMERAS:
            raise ValueError(f"unknown camera {camera!r}; kitchen cameras: {', '.join(CAMERAS)}")
        self.size, self.camera, self.render_mode = size, camera, "rgb_array"
        self.env = _Kitchen(tasks_to_complete=[self.task.env_name], terminate_on_tasks_completed=False,
                            remove_task_when_completed=False, object_noise_ratio=object_noise_ratio,
                            robot_noise_ratio=robot_noise_ratio, width=size, height=size)
        self.robot = self.env.robot_env
        model = self.env.model
        self._mujoco = mujoco
        self._desk = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "desk")
        self._desk_pos = model.body_pos[self._desk].copy()
        self._kettle_qpos = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "kettle")]
        indices, goals = _kitchen_tables()
        self._indices = np.asarray(indices[self.task.env_name])
        self._goal = np.asarray(goals[self.task.env_name], dtype=np.float64)
        self._rng = np.random.default_rng(seed)
        self.shift = np.zeros(3)
        self._steps = 0
        model.vis.quality.offsamples = 0  # read when the GL context is made
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, size)
        self._renderer = None
        self._view = None
        self.action_space = self.env.action_space
        self.observation_space = self.env.observation_space["observation"]

    @property
    def max_path_length(self) -> int:
        return EPISODE_STEPS

    @property
    def renderer(self):
        """MuJoCo's offscreen renderer with multisampling, shadows, reflections and the skybox off, made at
        the first frame."""
        if self._renderer is None:
            mujoco = self._mujoco
            model = self.env.model
            for light in range(model.nlight):
                model.light_castshadow[light] = 0
            self._renderer = mujoco.Renderer(model, height=self.size, width=self.size)
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                         mujoco.mjtRndFlag.mjRND_SKYBOX):
                self._renderer.scene.flags[flag] = 0
            view, spec = mujoco.MjvCamera(), VIEWS[self.camera]
            view.type = mujoco.mjtCamera.mjCAMERA_FREE
            view.lookat[:] = spec["lookat"]
            view.distance, view.azimuth, view.elevation = spec["distance"], spec["azimuth"], spec["elevation"]
            self._view = view
        return self._renderer

    def _observation(self) -> np.ndarray:
        return self.env._get_obs(self.robot._get_obs())["observation"]

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """A new placement, drawn from the env's seeded generator (`seed` reseeds it)."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.env.reset(seed=int(self._rng.integers(2**31)))
        model, data = self.env.model, self.env.data
        self.shift = np.zeros(3)
        self.shift[:2] = self._rng.uniform(-KITCHEN_SHIFT, KITCHEN_SHIFT, size=2)
        model.body_pos[self._desk] = self._desk_pos + self.shift
        qpos = self.robot.init_qpos.copy()
        qpos[:7] += self._rng.uniform(-ARM_JITTER, ARM_JITTER, size=7)
        qpos[self._kettle_qpos:self._kettle_qpos + 3] += self.shift
        self.robot.set_state(qpos, np.zeros(model.nv))
        data.ctrl[:9] = qpos[:9]
        self._mujoco.mj_forward(model, data)
        self._steps = 0
        obs = self._observation()
        return obs, {"success": self.success()}

    def goal(self) -> np.ndarray:
        """The task joints' goal in this placement (the kettle's position moves with the kitchen)."""
        goal = self._goal.copy()
        if self.task.env_name == "kettle":
            goal[:3] += self.shift
        return goal

    def task_distance(self) -> float:
        """The distance of the task's joints from their goal (success below 0.3)."""
        return float(np.linalg.norm(self.env.data.qpos[self._indices] - self.goal()))

    def success(self) -> bool:
        return self.task_distance() < SUCCESS_THRESHOLD

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        robot_obs, _, _, _, _ = self.robot.step(np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0))
        self._steps += 1
        distance = self.task_distance()
        obs = self.env._get_obs(robot_obs)["observation"]
        # the reward is shaped (minus the task joints' distance from their goal: what planning's oracle scores);
        # gymnasium-robotics' own is the sparse count of tasks completed
        return obs, -distance, False, self._steps >= EPISODE_STEPS, {"success": distance < SUCCESS_THRESHOLD}

    def render(self) -> np.ndarray:
        """The camera frame, (size, size, 3) uint8."""
        renderer = self.renderer
        renderer.update_scene(self.env.data, camera=self._view)
        return renderer.render()

    def site(self, name: str) -> np.ndarray:
        """A model site's world position."""
        model, data = self.env.model, self.env.data
        return data.site_xpos[self._mujoco.mj_name2id(model, self._mujoco.mjtObj.mjOBJ_SITE, name)].copy()

    def get_state(self) -> KitchenState:
        """A snapshot to plan from: restoring it makes `step` repeat exactly."""
        mujoco = self._mujoco
        m, d = self.env.model, self.env.data
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        physics = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, physics, spec)
        return KitchenState(physics, np.array(self.robot._last_robot_qpos, copy=True),
                            dict(self.robot.np_random.bit_generator.state), self.shift.copy(), self._steps)

    def set_state(self, state: KitchenState) -> None:
        """Restore a snapshot taken in the current episode (same placement)."""
        if not np.array_equal(state.shift, self.shift):
            raise ValueError("the snapshot belongs to another episode (the kitchen's placement differs); reset "
                             "to it first or take the snapshot in this episode")
        mujoco = self._mujoco
        m, d = self.env.model, self.env.data
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        mujoco.mj_setState(m, d, state.physics, spec)
        mujoco.mj_forward(m, d)
        mujoco.mj_setState(m, d, state.physics, spec)  # mj_forward rewrote the warm start: put it back
        self.robot._last_robot_qpos = np.array(state.last_robot_qpos, copy=True)
        self.robot.np_random.bit_generator.state = state.rng_state
        self._steps = state.steps

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.env.close()


class KitchenPolicy:
    """A kitchen task's scripted expert bound to its env (it reads the true state): `get_action(obs)`."""

    def __init__(self, env: KitchenEnv, task: str | None = None):
        from .kitchen_expert import KitchenExpert

        self.env = env
        self.expert = KitchenExpert(_task(task).env_name if task else env.task.env_name)

    def reset(self) -> None:
        self.expert.reset()

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        return self.expert(self.env)


def _make(task: str, *, size: int, camera: str, seed: int) -> KitchenEnv:
    return KitchenEnv(task, size=size, camera=camera, seed=seed)


SUITE = Suite(
    name="kitchen", title="FrankaKitchen", tasks=KITCHEN_TASKS, default_tasks=tuple(KITCHEN_PAPER_TASKS),
    cameras=CAMERAS, default_camera="default", fps=FPS, episode_steps=EPISODE_STEPS, demo_steps=EPISODE_STEPS,
    state_dim=18, action_dim=9, robot_type="franka", extra="sim", make_env=_make, expert=KitchenPolicy,
    state=lambda obs: np.asarray(obs[:18], dtype=np.float32),  # the arm's joint positions and velocities
    paper_tasks=tuple(KITCHEN_PAPER_TASKS))
"""FrankaKitchen-v1 (gymnasium-robotics): the paper's five tasks and the env's other two, 12.5 Hz control."""
