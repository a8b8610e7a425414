"""`liv rl train`'s settings (RLConfig), the run's record (rl.json) and its reward model."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Literal, Optional

import numpy as np

from .. import runs
from ..jobs import SettingError, SettingFileMissing, literal
from ..modelspec import ModelSpec, model_fingerprint
from .vector import RewardMix

FORMAT = "open_liv-rl"
WHAT = "a `liv rl train`"
SETTINGS = "rl.json"
RL_RESUMABLE = ("steps", "progress", "threads")
"""The settings a resumed run may change; every other one is the run's own (`jobs.resume_with`)."""


def _suite_steps(suite: str) -> int:
    from ..envs.suite import get_suite

    try:
        return get_suite(suite).episode_steps
    except ValueError:  # an unknown suite: validate() names it
        return 1


@dataclass
class RLConfig:
    """`liv rl train`: SAC on a suite's task state (MetaWorld, the kitchen), learning from `--reward`."""

    task: Optional[str] = None
    """The suite's task (see its task table). Required unless --resume."""
    suite: str = "metaworld"
    """The simulated suite: metaworld or kitchen."""
    out: Path = Path("runs/rl")
    """Run folder: rl.json, checkpoints/, metrics.jsonl, curves.png, videos/."""
    reward: Literal["model", "oracle-dense", "sparse", "model+sparse"] = "model"
    """model: the model's reward of the rendered frames (--model-term); oracle-dense: the suite's shaped
    reward (no model; MetaWorld's is the upper reference, the kitchen's has no reaching term); sparse:
    success - 1 per step; model+sparse: the sum (FuRL's mix)."""
    reward_model: ModelSpec = field(default_factory=ModelSpec)
    """The reward's model (--model DIR: a LIV model, or any model directory)."""
    text: Optional[str] = None
    """The text goal (default: the task's instruction)."""
    goal_image: Optional[Path] = None
    """An image goal (a PNG or JPEG) instead of the text."""
    model_term: Literal["potential", "value"] = "potential"
    """potential: value(t+1) - value(t), the project's convention; value: the new frame's value (FuRL's)."""
    units: Literal["similarity", "value"] = "value"
    """The model's values as cosine similarities or scaled by 1/(1 - gamma) (the paper's eq. 2)."""
    model_weight: float = 1.0
    """The model term's weight."""
    success_weight: float = 1.0
    """The sparse term's weight (sparse and model+sparse)."""
    steps: int = 20_000
    """Env steps in all (rounded up to whole rounds: one episode per sub-env)."""
    envs: int = 1
    """Sub-envs stepped together; their frames are scored in one batched call per step."""
    vec_env: Literal["dummy", "subproc"] = "dummy"
    """dummy: sub-envs in this process; subproc: one process each (they render in parallel)."""
    episode_steps: int = 0
    """Steps per episode (0: the suite's default, MetaWorld 200 of the 500 it allows, its experts needing about
    100-150; the kitchen 80)."""
    seed: int = 0
    """Seeds SAC and the training placements (the table's rl/train range)."""
    learning_starts: int = 1000
    """Env steps of random actions before the first update."""
    batch_size: int = 256
    buffer_size: Optional[int] = None
    """Replay buffer transitions (default: --steps, every transition kept)."""
    updates_per_step: float = 1.0
    """Gradient steps per env step (summed over the sub-envs; `update_schedule` says how SB3 runs them)."""
    gamma: float = 0.99
    lr: float = 3e-4
    hidden: list[int] = field(default_factory=lambda: [256, 256])
    """Actor and critic MLP widths."""
    eval_every: int = 5000
    """Env steps between evaluations (at the round that crosses each multiple)."""
    eval_episodes: int = 10
    """Held-out evaluation episodes (the table's rl/eval range; the same for every run); 0: none."""
    eval_reward: Literal["final", "every"] = "final"
    """Where evaluations score the model's reward (return, final value): at the run's last evaluation only
    (the others record success and the env's return, rendering and encoding nothing), or at every one."""
    size: Optional[int] = None
    """Render size in pixels (default: the model's input size; 112 without a model)."""
    camera: Optional[str] = None
    """The suite's camera (default: MetaWorld corner, the kitchen default)."""
    hide_goal_marker: bool = False
    """MetaWorld only: hide its goal sites in the frames (as `liv demos --hide-goal-marker` data)."""
    checkpoint_every: int = 5000
    """Env steps between checkpoints (at round ends; with the replay buffer)."""
    keep_checkpoints: int = 1
    threads: Optional[int] = None
    """Torch threads (default: torch's)."""
    progress: bool = True

    record_keeps_unknown: ClassVar[bool] = True  # from_dict leaves out a setting of another version (runs.check_record)

    def __post_init__(self) -> None:
        if isinstance(self.reward_model, dict):
            self.reward_model = ModelSpec.from_dict(self.reward_model)

    @property
    def mix(self) -> RewardMix:
        return RewardMix(self.reward, self.model_term, self.model_weight, self.success_weight)

    @property
    def round_steps(self) -> int:
        return self.episode_steps * self.envs

    @property
    def rounds(self) -> int:
        return math.ceil(self.steps / self.round_steps)

    def filled(self) -> "RLConfig":
        """The config with --episode-steps 0 made the suite's default (recorded so: a resumed run keeps it)."""
        if self.episode_steps:
            return self
        return dataclasses.replace(self, episode_steps=200 if self.suite == "metaworld" else _suite_steps(self.suite))

    def validate(self) -> None:
        """SettingErrors for settings that cannot run, before any work."""
        if self.task is None:
            raise SettingError("{} is required: a task of the suite (or continue a run with {})", "task", "resume")
        from ..envs.suite import suite_task, suite_tasks

        try:
            suite_tasks(self.suite)
        except ValueError as e:
            raise SettingError("{} " + literal(e), "suite") from None
        try:
            suite_task(self.task, self.suite)
        except ValueError as e:
            raise SettingError("{}: " + literal(str(e)), "task") from e
        self.mix.validate()
        for name in ("steps", "envs", "batch_size", "eval_every", "checkpoint_every", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise SettingError("{} must be >= 1; got " + str(getattr(self, name)), name)
        for name in ("learning_starts", "eval_episodes", "episode_steps"):
            if getattr(self, name) < 0:
                raise SettingError("{} must be >= 0; got " + str(getattr(self, name)), name)
        from ..envs.suite import get_suite

        suite = get_suite(self.suite)
        if self.filled().episode_steps > suite.episode_steps:
            raise SettingError("{} must be <= " + str(suite.episode_steps) + f" (the {suite.name} suite's episode "
                               "limit); got " + str(self.episode_steps), "episode_steps")
        for name, low, high in (("lr", 0.0, math.inf), ("updates_per_step", 0.0, math.inf), ("gamma", 0.0, 1.0)):
            value = getattr(self, name)
            if not (math.isfinite(value) and low < value and (value < high if high < math.inf else True)):
                raise SettingError("{} must be a finite number in (" + f"{low:g}, {high:g}); got {value}", name)
        if self.buffer_size is not None and self.buffer_size < self.batch_size:
            raise SettingError("{} must hold a batch ({} " + str(self.batch_size) + "); got " + str(self.buffer_size),
                               "buffer_size", "batch_size")
        if any(h < 1 for h in self.hidden):
            raise SettingError("{} widths must be >= 1; got " + str(self.hidden), "hidden")
        suite.check_camera(self.camera_name())  # a SettingError naming --camera
        try:
            suite.check_options(hide_goal_marker=self.hide_goal_marker)
        except ValueError as e:
            raise SettingError("{}: " + literal(e), "suite") from None
        if self.size is not None and self.size < 8:
            raise SettingError("{} must be >= 8 pixels; got " + str(self.size), "size")
        if self.threads is not None and self.threads < 1:
            raise SettingError("{} must be >= 1; got " + str(self.threads), "threads")
        check_train_placements(self)
        if self.mix.uses_model:
            self.reward_model.check()
            if self.text is not None and self.goal_image is not None:
                raise SettingError("give one goal: {} or {}, not both", "text", "goal_image")
            if self.text is not None and not self.text.strip():
                raise SettingError("{} is empty; give the instruction (default: the task's own)", "text")
            if self.goal_image is not None and not Path(self.goal_image).is_file():
                raise SettingError("{} " + literal(self.goal_image) + ": no such file", "goal_image")
            if self.goal_image is not None:
                goal_image(self.goal_image)  # read whole: a video or a text file named .png is refused here
        else:
            given = [name for name, value in (("model", self.reward_model.model), ("text", self.text),
                                              ("goal_image", self.goal_image)) if value is not None]
            if given:
                raise SettingError("the " + literal(self.reward) + " reward reads no model; leave out "
                                   + " ".join("{}" for _ in given) + " (or use --reward model or model+sparse)",
                                   *given)

    def update_schedule(self) -> "UpdateSchedule":
        """How SB3 meets --updates-per-step with --envs sub-envs (`update_schedule`)."""
        return update_schedule(self.updates_per_step, self.envs, self.filled().episode_steps)

    def camera_name(self) -> str:
        from ..envs.suite import get_suite

        return self.camera or get_suite(self.suite).default_camera

    def goal_text(self) -> str | None:
        if self.goal_image is not None:
            return None
        from ..envs.suite import suite_task

        return self.text if self.text is not None else suite_task(self.task or "", self.suite).instruction

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return {**d, "out": str(self.out), "goal_image": None if self.goal_image is None else str(self.goal_image)}

    @classmethod
    def from_dict(cls, d: dict) -> "RLConfig":
        d = {k: v for k, v in d.items() if k in {f.name for f in dataclasses.fields(cls)}}
        if "out" in d:
            d["out"] = Path(d["out"])
        d["goal_image"] = None if d.get("goal_image") is None else Path(d["goal_image"])
        return cls(**d)


TRAIN_ROOM, EVAL_ROOM = 1_000_000, 1_000
"""The placement table's room (`envs.placements`): training episodes per run seed (rl/train), episodes per
evaluation placement set (rl/eval)."""


def _sets(use: str, room: int) -> int:
    from ..envs.placements import PLACEMENT_RANGES

    return len(PLACEMENT_RANGES[use]) // room


def check_train_placements(config: RLConfig) -> None:
    """SettingErrors, naming the flag, for a run the placement table has no room for: its seed, its
    training episodes (every sub-env's rounds and the reset after the last) and its evaluations."""
    from ..envs.placements import rl_train_seed

    seeds = _sets("rl/train", TRAIN_ROOM)
    if not 0 <= config.seed < seeds:
        raise SettingError("{} must be in 0.." + f"{seeds - 1} (the placement table's rl/train range has room for "
                           f"{seeds} run seeds); got {config.seed}", "seed")
    filled = config.filled()
    episodes = (filled.rounds + 1) * filled.envs
    if episodes > TRAIN_ROOM:
        raise SettingError("{} " + f"{filled.steps} takes {episodes} training episodes of " + "{} "
                           + f"{filled.episode_steps} (with " + "{} " + f"{filled.envs}); the placement table has "
                           f"room for {TRAIN_ROOM} per run seed: give fewer " + "{}", "steps", "episode_steps", "envs",
                           "steps")
    if config.eval_episodes:
        check_eval_placements(config.eval_episodes, 0, "eval_episodes")
    rl_train_seed(config.seed, episodes - 1)  # the table itself, the authority: a ValueError if it disagrees


def check_eval_placements(episodes: int, placement_set: int, setting: str = "episodes",
                          set_setting: str = "placement_set") -> None:
    """SettingErrors, naming the flags, for an evaluation of `episodes` episodes on `placement_set` that the
    placement table's rl/eval range has no room for."""
    from ..envs.placements import rl_eval_seeds

    sets = _sets("rl/eval", EVAL_ROOM)
    if episodes < 1:
        raise SettingError("{} must be >= 1; got " + str(episodes), setting)
    if episodes > EVAL_ROOM:
        raise SettingError("{} must be <= " + f"{EVAL_ROOM} (a placement set of the table's rl/eval range holds "
                           f"{EVAL_ROOM}); got {episodes}", setting)
    if not 0 <= placement_set < sets:
        raise SettingError("{} must be in 0.." + f"{sets - 1} (the placement table's rl/eval range has {sets} sets "
                           f"of {EVAL_ROOM}); got {placement_set}", set_setting)
    rl_eval_seeds(episodes, placement_set)  # the table itself, the authority


def goal_image(path: str | Path) -> np.ndarray:
    """The goal image at `path` as uint8 (H,W,3) (`data.base.read_image`); a file that is no image (a
    video, text) is a SettingError naming --goal-image."""
    from ..data.base import DatasetError, read_image

    try:
        return read_image(Path(path))
    except DatasetError as e:
        raise SettingError("{} " + literal(e) + "; give a PNG or JPEG image", "goal_image") from None


@dataclass
class RLResult:
    run: Path
    step: int
    """Env steps trained."""
    seconds: float
    stopped_by: str | None = None
    last_eval: dict | None = None

    @property
    def exit_code(self) -> int:
        return runs.EXIT_CODES.get(self.stopped_by or "", 0)


@dataclass(frozen=True)
class UpdateSchedule:
    """SAC's updates as SB3 runs them: `gradient_steps` updates after every `train_freq` calls of the
    VecEnv's step (each call is one env step of every sub-env)."""

    train_freq: int
    gradient_steps: int
    envs: int
    record_keeps_unknown: ClassVar[bool] = True  # rl.json's per_env_step, derived (runs.check_record)

    @property
    def per_env_step(self) -> float:
        """The updates per env step (summed over the sub-envs) this schedule runs."""
        return self.gradient_steps / (self.train_freq * self.envs)

    def to_dict(self) -> dict:
        return {"train_freq": self.train_freq, "gradient_steps": self.gradient_steps, "envs": self.envs,
                "per_env_step": self.per_env_step}


def update_schedule(updates_per_step: float, envs: int, episode_steps: int) -> UpdateSchedule:
    """The schedule nearest `updates_per_step` updates per env step with `envs` sub-envs: `gradient_steps`
    updates every `train_freq` VecEnv steps, `train_freq` a divisor of `episode_steps` (a run's rounds end
    with their episodes, so a round holds whole update periods). 0.5 with one sub-env: one update every
    second step; 1 with four: four updates after each step of the four. Where no divisor meets the ratio
    exactly, the nearest one (the fewest steps among equals) is taken and `liv rl train` says what it is."""
    ratio = updates_per_step * envs  # updates per VecEnv step
    best = None
    for freq in [f for f in range(1, episode_steps + 1) if episode_steps % f == 0]:
        steps = max(1, round(ratio * freq))
        error = abs(steps / freq - ratio)
        if best is None or error < best[0] - 1e-12:
            best = (error, freq, steps)
    assert best is not None
    return UpdateSchedule(best[1], best[2], envs)


LEGACY_SCHEDULE = "the schedule of runs from before `update_schedule`: one update period per VecEnv step"


def legacy_schedule(updates_per_step: float, envs: int) -> UpdateSchedule:
    """What runs recorded without an update schedule ran: max(1, round(updates_per_step * envs)) updates
    after every VecEnv step, so a ratio below one sub-env's 1 (0.5) ran 1 update per env step."""
    return UpdateSchedule(1, max(1, round(updates_per_step * envs)), envs)


def read_settings(run: str | Path, setting: str = "resume") -> dict:
    """A run's rl.json; a missing or unreadable one names the file (and `setting`, the one that gave `run`)."""
    path = Path(run) / SETTINGS
    if not path.is_file():
        raise SettingFileMissing("{} " + literal(run) + " holds no `liv rl train` run (no rl.json)", setting)
    try:
        record = json.loads(path.read_text())
    except ValueError as e:
        raise ValueError(f"{path}: unreadable ({e}); the run's settings are lost: start a new run") from e
    return runs.check_record(path, record, RECORD)


RECORD = {"config": RLConfig, "render_size": int, "model": Optional[dict], "run_id": Optional[str],
          "updates": Optional[UpdateSchedule]}
"""What rl.json holds (`runs.check_record`): the run's settings, its frames' size, the reward model's
fingerprint (null without a model), the run's identity and the update schedule it runs (both absent in
runs from before them)."""


def load_reward_model(config: RLConfig):
    """The RewardModel of a run's goal (None when the reward reads no model) and the model's fingerprint."""
    if not config.mix.uses_model:
        return None, None
    from ..reward import RewardModel

    model = config.reward_model.load()
    image = None if config.goal_image is None else goal_image(config.goal_image)
    return RewardModel(model, text=config.goal_text(), image=image, units=config.units), model_fingerprint(model)
