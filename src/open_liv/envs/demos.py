"""Scripted-expert and failure demonstrations of a simulated suite (MetaWorld, FrankaKitchen), written as
LeRobot v3.0 data. Reaches the simulator only through the suite interface (`envs.suite`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Literal, Optional

import numpy as np

from ..data.writer import LeRobotWriter
from ..jobs import SettingError, literal, map_in_processes, report_progress
from .placements import demo_seed
from .suite import DEFAULT_SUITE, MAX_EPISODES, MAX_RENDER_SIZE, SUITE_INFO, check_at_most, get_suite, suite_tasks

GOAL_MARKER_INFO = "render.goal_marker"  # the camera feature's info key: were MetaWorld's goal sites drawn

FPS = 80  # MetaWorld's control rate: 5 physics steps of 2.5 ms per action (a suite gives its own: `Suite.fps`)


@dataclass
class DemoConfig:
    """`liv demos --suite SUITE` (`liv demos metaworld` too): scripted-expert and failure episodes as a
    LeRobot v3.0 dataset."""

    out: Path
    """Output dataset folder (must not hold a dataset yet)."""
    suite: str = DEFAULT_SUITE
    """The simulated suite: metaworld or kitchen (FrankaKitchen)."""
    tasks: Optional[list[str]] = None
    """Task names (see the suite's task table), space- or comma-separated; default all of the suite's."""
    episodes: int = 10
    """Expert episodes per task."""
    failures: int = 0
    """Failure episodes per task (labelled unsuccessful)."""
    failure_kind: Literal["mixed", "random", "other-expert"] = "mixed"
    """random actions, another task's expert under this task's instruction, or alternating."""
    size: int = 112
    """Frame size in pixels (square)."""
    camera: Optional[str] = None
    """The suite's camera (default: MetaWorld corner, the kitchen default)."""
    hide_goal_marker: bool = False
    """MetaWorld only: render without its goal-site marker (a green sphere at the target: a goal cue the words
    should give). Recorded in the dataset; `liv bc` rolls out as its demos were rendered."""
    noise: float = 0.1
    """Std of Gaussian noise added to the expert's actions."""
    split: Literal["train", "heldout"] = "train"
    """Which placements: the two splits use disjoint seeds."""
    placements: Literal["seeded", "mt1"] = "seeded"
    """seeded: drawn per episode from the split's seed (default); mt1 (MetaWorld only): its own placement
    list, `metaworld.MT1(env_name, seed=1 + seed).train_tasks` in order, a held-out set drawn another way
    (experts and failures walk it alike)."""
    seed: int = 0
    """Added to the split's seed."""
    max_steps: Optional[int] = None
    """Step limit of an expert episode (default: the suite's, MetaWorld 300, kitchen 70)."""
    steps_after_success: int = 5
    """Expert episodes stop this many steps after the first success."""
    failure_steps: Optional[int] = None
    """Length of a failure episode (default: half the expert's limit)."""
    workers: int = 0
    """Simulator processes (0: one per CPU core, at most one per task); tasks run in parallel and are
    written in order, so the dataset is the same for any number of workers."""

    def validate(self) -> None:
        """Clear errors for settings that cannot make a dataset (before any simulator starts)."""
        try:
            suite = get_suite(self.suite)
        except ValueError as e:
            raise SettingError("{} " + literal(e), "suite") from None
        names = self.task_names()
        if not names:
            raise SettingError("{} is empty", "tasks")
        for name in names:
            try:
                suite.task(name)  # an unknown name (or another suite's) lists the suite's table
            except ValueError as e:
                raise SettingError("{}: " + literal(e), "tasks") from None
        suite.check_camera(self.camera_name())  # a SettingError naming --camera
        try:
            suite.check_options(hide_goal_marker=self.hide_goal_marker, mt1_seed=self.placements == "mt1")
        except ValueError as e:
            message = str(e).replace("--mt1-seed", "--placements mt1")
            raise SettingError("{}: " + literal(message), "suite") from None
        for name in ("size", "max_steps", "failure_steps"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise SettingError("{} must be >= 1; got " + str(value), name)
        if self.size % 2:  # h264's 4:2:0 chroma needs even sides: refused here, not half-way through writing
            raise SettingError("{} must be even (the videos are h264, 4:2:0); got " + f"{self.size}: try "
                               f"{self.size + 1}", "size")
        for name in ("episodes", "failures", "steps_after_success", "workers"):
            if getattr(self, name) < 0:
                raise SettingError("{} must be >= 0; got " + str(getattr(self, name)), name)
        if self.episodes + self.failures == 0:
            raise SettingError("{} and {} are both 0: nothing to write", "episodes", "failures")
        limit = f"the {suite.name} suite's episode limit"
        check_at_most(self, {"episodes": (MAX_EPISODES, "per task in one run"),
                             "failures": (MAX_EPISODES, "per task in one run"),
                             "max_steps": (suite.episode_steps, limit), "failure_steps": (suite.episode_steps, limit),
                             "size": (MAX_RENDER_SIZE, "pixels")})
        for name in names:  # a seed past its split's range would reuse another split's placements
            try:
                demo_seed(self.split, self.seed, suite.task(name).name)
            except ValueError as e:
                raise SettingError("{} " + str(self.seed) + ": " + literal(e), "seed") from None

    def task_names(self) -> list[str]:
        """The tasks asked for ("a,b" or "a b"), or all of the suite's."""
        if self.tasks is None:
            return list(suite_tasks(self.suite))
        return [t.strip() for item in self.tasks for t in item.split(",") if t.strip()]

    def camera_name(self) -> str:
        return self.camera or get_suite(self.suite).default_camera

    def expert_steps(self) -> int:
        return self.max_steps if self.max_steps is not None else get_suite(self.suite).demo_steps

    def failure_length(self) -> int:
        return self.failure_steps if self.failure_steps is not None else max(1, self.expert_steps() // 2)


@dataclass
class DemoSummary:
    episodes: int = 0
    frames: int = 0
    expert: dict[str, list[bool]] = field(default_factory=dict)
    failures: dict[str, int] = field(default_factory=dict)

    def lines(self) -> list[str]:
        width = max([14, *map(len, self.expert)])  # (button-press-topdown)
        out = [f"{'task':<{width}} {'expert episodes':>15} {'expert success':>15} {'failure episodes':>17}"]
        for task, flags in self.expert.items():
            rate = f"{np.mean(flags):.0%}" if flags else "-"
            out.append(f"{task:<{width}} {len(flags):>15} {rate:>15} {self.failures.get(task, 0):>17}")
        out.append(f"{self.episodes} episodes, {self.frames} frames")
        return out


def rollout(env, act, rng: np.random.Generator, *, noise: float, max_steps: int, stop_after_success: int | None,
            state=None):
    """Run one episode from a reset: per frame the image, state, action taken there and next.success
    (`state(obs)`: the suite's per-frame state vector)."""
    obs, _ = env.reset()
    frames, states, actions, success = [], [], [], []
    first_success = None
    dim = int(env.action_space.shape[0])
    state = state or (lambda o: np.asarray(o[:18], dtype=np.float32))
    for t in range(max_steps):
        frames.append(env.render())
        states.append(state(obs))
        action = np.clip(act(obs) + noise * rng.standard_normal(dim), -1.0, 1.0).astype(np.float32)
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
    suite = get_suite(config.suite)
    task = suite.task(task_name)
    seed = _seed(config, task.name)
    rng = np.random.default_rng(seed)
    options = {"hide_goal_marker": True} if config.hide_goal_marker else {}
    if config.placements == "mt1":
        options["mt1_seed"] = 1 + config.seed
    env = suite.env(task.name, size=config.size, camera=config.camera_name(), seed=seed, **options)
    others = [name for name in suite.tasks if name != task.name]
    dim = suite.action_dim
    try:
        for _ in range(config.episodes):
            expert = suite.expert(env)
            yield "expert", rollout(env, _fresh(expert), rng, noise=config.noise, max_steps=config.expert_steps(),
                                    stop_after_success=config.steps_after_success, state=suite.state)
        for k in range(config.failures):
            kind = config.failure_kind if config.failure_kind != "mixed" else ("random", "other-expert")[k % 2]
            if kind == "random":
                act = lambda obs: rng.uniform(-1.0, 1.0, size=dim)  # noqa: E731
            else:
                act = _fresh(suite.expert(env, others[int(rng.integers(len(others)))]))
            yield kind, rollout(env, act, rng, noise=0.0, max_steps=config.failure_length(), stop_after_success=None,
                                state=suite.state)
    finally:
        env.close()


def _fresh(policy):
    """The policy's `get_action`, its state (a kitchen expert's phase) reset at the episode's first step."""
    started = False

    def act(obs):
        nonlocal started
        if not started and hasattr(policy, "reset"):
            policy.reset()
        started = True
        return policy.get_action(obs)

    return act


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
    from ..jobs import claimed_folder

    config.validate()
    with claimed_folder(config.out, "demos", check=_refuse_a_dataset) as out:
        _remove_leftovers(out)
        return _generate(config, progress)


def _refuse_a_dataset(out: Path) -> None:
    if (out / "meta" / "info.json").exists():
        raise FileExistsError(f"{out}: a dataset is already there; pick a new --out (or remove it)")


def _remove_leftovers(out: Path) -> None:
    """The files of a `liv demos` run into `out` (claimed: its own folder) stopped before its end (no
    meta/info.json yet), removed, so that the new dataset holds only its own files and none is written
    through a link put among them."""
    import shutil

    for name in ("data", "videos", "meta"):
        leftover = out / name
        if leftover.is_symlink() or leftover.is_file():
            leftover.unlink()
        elif leftover.is_dir():
            shutil.rmtree(leftover)


def _generate(config: DemoConfig, progress: bool) -> DemoSummary:
    import os

    from tqdm.auto import tqdm

    suite = get_suite(config.suite)
    names = [suite.task(t).name for t in config.task_names()]
    workers = min(config.workers or os.cpu_count() or 1, len(names))
    render = {SUITE_INFO: suite.name}
    if "hide_goal_marker" in suite.options:
        render[GOAL_MARKER_INFO] = not config.hide_goal_marker
    writer = LeRobotWriter(config.out, fps=suite.fps, camera=f"observation.images.{config.camera_name()}",
                           state_dim=suite.state_dim, action_dim=suite.action_dim, success=True,
                           robot_type=suite.robot_type, video_info=render)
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
            writer.add_episode(frames, suite.task(name).instruction, state=states, action=actions, success=success,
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
