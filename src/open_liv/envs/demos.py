"""Scripted-expert and failure demonstrations of the MetaWorld suite, written as LeRobot v3.0 data."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Literal

import numpy as np

from ..data.writer import LeRobotWriter
from ..jobs import SettingError, literal, map_in_processes, report_progress
from ..tasks import TASKS, get_task
from .metaworld import MetaWorldEnv, expert_policy
from .placements import demo_seed

GOAL_MARKER_INFO = "render.goal_marker"  # the camera feature's info key: were MetaWorld's goal sites drawn

FPS = 80  # MetaWorld's control rate: 5 physics steps of 2.5 ms per action


@dataclass
class DemoConfig:
    """`liv demos metaworld`: scripted-expert and failure episodes as a LeRobot v3.0 dataset."""

    out: Path
    """Output dataset folder (must not hold a dataset yet)."""
    tasks: list[str] = field(default_factory=lambda: list(TASKS))
    """Task names (see the task table), space- or comma-separated; default all ten."""
    episodes: int = 10
    """Expert episodes per task."""
    failures: int = 0
    """Failure episodes per task (labelled unsuccessful)."""
    failure_kind: Literal["mixed", "random", "other-expert"] = "mixed"
    """random actions, another task's expert under this task's instruction, or alternating."""
    size: int = 112
    """Frame size in pixels (square)."""
    camera: str = "corner"
    """MetaWorld camera."""
    hide_goal_marker: bool = False
    """Render without MetaWorld's goal-site marker (a green sphere at the target: a goal cue the words
    should give). Recorded in the dataset; `liv bc` rolls out as its demos were rendered."""
    noise: float = 0.1
    """Std of Gaussian noise added to the expert's actions."""
    split: Literal["train", "heldout"] = "train"
    """Which placements: the two splits use disjoint seeds."""
    placements: Literal["seeded", "mt1"] = "seeded"
    """seeded: drawn per episode from the split's seed (default); mt1: MetaWorld's own placement list,
    `metaworld.MT1(env_name, seed=1 + seed).train_tasks` in order, a held-out set drawn another way
    (experts and failures walk it alike)."""
    seed: int = 0
    """Added to the split's seed."""
    max_steps: int = 300
    """Step limit of an expert episode."""
    steps_after_success: int = 5
    """Expert episodes stop this many steps after the first success."""
    failure_steps: int = 150
    """Length of a failure episode."""
    workers: int = 0
    """Simulator processes (0: one per CPU core, at most one per task); tasks run in parallel and are
    written in order, so the dataset is the same for any number of workers."""

    def validate(self) -> None:
        """Clear errors for settings that cannot make a dataset (before any simulator starts)."""
        names = [t.strip() for item in self.tasks for t in item.split(",") if t.strip()]
        if not names:
            raise SettingError("{} is empty", "tasks")
        for name in names:
            get_task(name)  # an unknown name lists the table
        for name in ("size", "max_steps", "failure_steps"):
            if getattr(self, name) < 1:
                raise SettingError("{} must be >= 1; got " + str(getattr(self, name)), name)
        if self.size % 2:  # h264's 4:2:0 chroma needs even sides: refused here, not half-way through writing
            raise SettingError("{} must be even (the videos are h264, 4:2:0); got " + f"{self.size}: try "
                               f"{self.size + 1}", "size")
        for name in ("episodes", "failures", "steps_after_success", "workers"):
            if getattr(self, name) < 0:
                raise SettingError("{} must be >= 0; got " + str(getattr(self, name)), name)
        if self.episodes + self.failures == 0:
            raise SettingError("{} and {} are both 0: nothing to write", "episodes", "failures")
        for name in names:  # a seed past its split's range would reuse another split's placements
            try:
                demo_seed(self.split, self.seed, get_task(name).name)
            except ValueError as e:
                raise SettingError("{} " + str(self.seed) + ": " + literal(e), "seed") from None


@dataclass
class DemoSummary:
    episodes: int = 0
    frames: int = 0
    expert: dict[str, list[bool]] = field(default_factory=dict)
    failures: dict[str, int] = field(default_factory=dict)

    def lines(self) -> list[str]:
        out = [f"{'task':<14} {'expert episodes':>15} {'expert success':>15} {'failure episodes':>17}"]
        for task, flags in self.expert.items():
            rate = f"{np.mean(flags):.0%}" if flags else "-"
            out.append(f"{task:<14} {len(flags):>15} {rate:>15} {self.failures.get(task, 0):>17}")
        out.append(f"{self.episodes} episodes, {self.frames} frames")
        return out


def rollout(env: MetaWorldEnv, act, rng: np.random.Generator, *, noise: float, max_steps: int,
            stop_after_success: int | None):
    """Run one episode from a reset: per frame the image, state, action taken there and next.success."""
    obs, _ = env.reset()
    frames, states, actions, success = [], [], [], []
    first_success = None
    for t in range(max_steps):
        frames.append(env.render())
        states.append(obs[:18].astype(np.float32))  # the current half of MetaWorld's stacked observation
        action = np.clip(act(obs) + noise * rng.standard_normal(4), -1.0, 1.0).astype(np.float32)
        obs, _, _, truncated, info = env.step(action)
        actions.append(action)
        success.append(bool(info["success"]))
        if success[-1] and first_success is None:
            first_success = t
        if stop_after_success is not None and first_success is not None and t - first_success >= stop_after_success:
            break
        if truncated:
            break
    return np.stack(frames), np.stack(states), np.stack(actions), success


def _seed(config: DemoConfig, task: str) -> int:
    return demo_seed(config.split, config.seed, task)


def task_episodes(config: DemoConfig, task_name: str) -> Iterator[tuple[str, tuple]]:
    """The episodes of one task in order: (kind, (frames, states, actions, success)), kind one of
    "expert", "random", "other-expert"."""
    import warnings

    warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")  # MetaWorld's experts, every step
    task = get_task(task_name)
    seed = _seed(config, task.name)
    rng = np.random.default_rng(seed)
    env = MetaWorldEnv(task, size=config.size, camera=config.camera, seed=seed,
                       mt1_seed=1 + config.seed if config.placements == "mt1" else None,
                       goal_marker=not config.hide_goal_marker)
    expert = expert_policy(task)
    others = [t for t in TASKS.values() if t.name != task.name]
    try:
        for _ in range(config.episodes):
            yield "expert", rollout(env, expert.get_action, rng, noise=config.noise, max_steps=config.max_steps,
                                    stop_after_success=config.steps_after_success)
        for k in range(config.failures):
            kind = config.failure_kind if config.failure_kind != "mixed" else ("random", "other-expert")[k % 2]
            if kind == "random":
                act = lambda obs: rng.uniform(-1.0, 1.0, size=4)  # noqa: E731
            else:
                act = expert_policy(others[int(rng.integers(len(others)))]).get_action
            yield kind, rollout(env, act, rng, noise=0.0, max_steps=config.failure_steps, stop_after_success=None)
    finally:
        env.close()


def _task_job(config: DemoConfig, task_name: str) -> list:
    out = []
    for item in task_episodes(config, task_name):
        out.append(item)
        report_progress(1)
    return out


def _parallel_episodes(config: DemoConfig, names: list[str], workers: int, bar) -> Iterator[tuple[str, str, tuple]]:
    """Tasks simulated in `workers` processes, yielded in task order as each task completes."""
    import functools

    done = map_in_processes(functools.partial(_task_job, config), names, workers=workers, threads=0,
                            on_progress=bar.update)
    for name, episodes in zip(names, done):
        for kind, episode in episodes:
            yield name, kind, episode


def generate(config: DemoConfig, progress: bool = True) -> DemoSummary:
    """Write the dataset; returns per-task counts and expert success rates. The folder is locked while
    it is written: a second writer is refused at once."""
    from ..jobs import lock_folder

    config.validate()
    with lock_folder(config.out, "demos"):
        return _generate(config, progress)


def _generate(config: DemoConfig, progress: bool) -> DemoSummary:
    import os

    from tqdm.auto import tqdm

    names = [get_task(t).name for item in config.tasks for t in item.split(",") if t.strip()]  # "a,b" or "a b"
    workers = min(config.workers or os.cpu_count() or 1, len(names))
    writer = LeRobotWriter(config.out, fps=FPS, camera=f"observation.images.{config.camera}", state_dim=18,
                           action_dim=4, success=True, robot_type="sawyer",
                           video_info={GOAL_MARKER_INFO: not config.hide_goal_marker})
    summary = DemoSummary(expert={name: [] for name in names})
    total = len(names) * (config.episodes + config.failures)
    bar = tqdm(total=total, desc=f"demos ({workers} process{'es' if workers > 1 else ''})", unit="episode",
               disable=not progress)
    if workers > 1:
        episodes = _parallel_episodes(config, names, workers, bar)
    else:
        episodes = ((name, kind, episode) for name in names for kind, episode in task_episodes(config, name))
    try:
        for name, kind, (frames, states, actions, success) in episodes:
            writer.add_episode(frames, get_task(name).instruction, state=states, action=actions, success=success,
                               kind=kind)
            if kind == "expert":
                summary.expert[name].append(any(success))
            else:
                summary.failures[name] = summary.failures.get(name, 0) + 1
            summary.frames += len(frames)
            if workers == 1:
                bar.update(1)
    finally:
        bar.close()
    writer.close()
    summary.episodes = total
    return summary
