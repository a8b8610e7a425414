"""The planning protocol: each episode starts from the scripted expert's state k steps before its first
success on a held-out placement of the suite's task, and the planning study's k per task."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ..jobs import SettingError, check_text_goal
from ..modelspec import ModelSpec
from ..reward import RewardModel
from .planners import CEMConfig, MPPIConfig, PlannerName
from .simulator import ModelScorer, OracleScorer, Scorer, run_episode


def warm_start(env, seed: int, steps_before_success: int, *, max_steps: int = 300):
    """Reset the env to placement `seed`, run the scripted expert (noise-free) to its first success and
    put the env back to the state `steps_before_success` expert steps before it (never before the reset).

    Returns the expert's step count to success, or None (env left at the end) if it never succeeded.
    """
    import warnings

    from ..envs.suite import get_suite

    if steps_before_success < 1:
        raise ValueError(f"the warm start must be >= 1 step before success; got {steps_before_success}")
    warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")  # MetaWorld's experts
    obs, _ = env.reset(seed=seed)
    expert = get_suite(env.task.suite).expert(env)
    states = [env.get_state()]
    for _ in range(min(max_steps, env.max_path_length - 1)):
        obs, _, _, truncated, info = env.step(expert.get_action(obs))
        states.append(env.get_state())
        if info["success"]:
            env.set_state(states[max(len(states) - 1 - steps_before_success, 0)])
            return len(states) - 1
        if truncated:
            break
    return None


# The planning study's warm starts (benchmarks/study_planning/k/*.json, 20 episodes per point): per task,
# the oracle's success (MetaWorld's shaped reward, one CEM plan of 200 x 20 actions) from k expert steps
# before success, and the k its rule chose (the largest with random actions <= 10 % and the oracle >= 80 %).
ORACLE_SUCCESS: dict[str, dict[int, float]] = {
    "drawer-close": {5: 1.0, 10: 1.0, 15: 0.85, 20: 0.95, 30: 0.0},
    "button-press": {5: 1.0, 6: 1.0, 7: 1.0, 8: 1.0, 9: 1.0, 10: 0.6},
    "faucet-open": {5: 1.0, 10: 0.9, 15: 0.0},
    "drawer-open": {5: 1.0, 10: 1.0, 15: 0.0},
    "door-open": {5: 1.0, 10: 0.95, 15: 0.0},
}
WARM_STARTS = {"drawer-close": 20, "button-press": 9, "faucet-open": 10, "drawer-open": 10, "door-open": 10}
DEFAULT_WARM_START = 10
"""Tasks the planning study did not measure."""


def warm_start_steps(task: str, suite: str = "metaworld") -> int:
    """The default warm start of a task: the planning study's k, else DEFAULT_WARM_START."""
    from ..envs.suite import suite_task

    return WARM_STARTS.get(suite_task(task, suite).name, DEFAULT_WARM_START) if suite == "metaworld" else \
        DEFAULT_WARM_START


def oracle_reference(task: str, steps_before_success: int, suite: str = "metaworld") -> tuple[int, float] | None:
    """What the oracle (MetaWorld's shaped reward of the final state: a reference, not a ceiling, since
    success counts any step) reached in the planning study from this warm start: (k, success rate) at this k,
    or at a smaller measured k where it already solved nothing (so this one is at least as hard); None
    when the study did not measure it."""
    from ..tasks import get_task

    if suite != "metaworld":
        return None
    measured = ORACLE_SUCCESS.get(get_task(task).name, {})
    if steps_before_success in measured:
        return steps_before_success, measured[steps_before_success]
    hopeless = [k for k, rate in measured.items() if k < steps_before_success and rate == 0.0]
    return (max(hopeless), 0.0) if hopeless else None


oracle_ceiling = oracle_reference  # its name before 2026-12-17 (the oracle is no ceiling: success counts any step)


@dataclass
class PlanSettings:
    """Everything a worker process needs to plan episodes of one task (picklable)."""

    task: str
    suite: str = "metaworld"
    planner: PlannerName = "cem"
    reward: Literal["model", "oracle", "none"] = "model"
    model: ModelSpec | None = None
    """The reward's model (workers build their own from it)."""
    text: str | None = None
    """The goal text (default: the task's instruction)."""
    goal_image: np.ndarray | None = None
    """An image goal (H,W,3) instead of the text."""
    steps_before_success: int | None = None
    """The warm start (default: `warm_start_steps(task)`, the planning study's k for the task)."""
    size: int = 112
    camera: str | None = None
    """The suite's camera (None: its default)."""
    hide_goal_marker: bool = False
    """MetaWorld only: render without its goal-site marker (as the model's training demos were, if they were)."""
    cem: CEMConfig = field(default_factory=CEMConfig)
    mppi: MPPIConfig = field(default_factory=MPPIConfig)
    receding: bool | None = None
    steps: int | None = None
    seed: int = 0
    """Placements are `envs.placements.planning_seed(seed, episode)`; the planner's noise is seeded per episode too."""
    record_episodes: int = 0
    """Keep the frames of the first this many episodes (for videos)."""

    def __post_init__(self) -> None:
        if self.steps_before_success is None:
            self.steps_before_success = warm_start_steps(self.task, self.suite)

    def validate(self) -> None:
        from ..envs.suite import suite_task

        suite_task(self.task, self.suite)  # an unknown task (or another suite's) lists the suite's table
        if self.planner not in ("cem", "mppi", "random"):
            raise ValueError(f"unknown planner {self.planner!r}; planners: cem, mppi, random")
        check_text_goal(self.text)
        if self.reward == "model" and self.model is None:
            raise ValueError("a model reward needs a model")
        if self.planner != "random" and self.reward == "none":
            raise ValueError(f"the {self.planner} planner needs a reward (model or oracle)")
        if self.size < 8 or self.size % 2:
            raise ValueError(f"the render size must be even and >= 8 (videos are h264, 4:2:0); got {self.size}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"executed steps must be >= 1; got {self.steps}")
        if self.goal_image is not None:
            if self.text is not None:
                raise SettingError("give one goal: {} or {} (a plan scores its final frames against one)", "text",
                                   "goal_image")
            shape = np.shape(self.goal_image)
            if len(shape) != 3 or shape[2] != 3:
                raise ValueError(f"the goal image must be (H, W, 3) RGB; got shape {shape}")
            if tuple(shape[:2]) != (self.size, self.size):
                raise ValueError(f"the goal image is {shape[1]}x{shape[0]} px but the planner renders "
                                 f"{self.size}x{self.size} px frames ({self.camera} camera); give a goal image of "
                                 f"the render's size (e.g. a frame of `liv demos metaworld --size {self.size}`)")
        if self.steps_before_success < 1:
            raise ValueError(f"steps before success must be >= 1; got {self.steps_before_success}")
        (self.cem if self.planner == "cem" else self.mppi).validate()

    def goal_text(self) -> str | None:
        """The text the reward scores toward (None with an image goal)."""
        from ..envs.suite import suite_task

        if self.goal_image is not None:
            return None
        return self.text if self.text is not None else suite_task(self.task, self.suite).instruction


class EpisodeRunner:
    """One process's env and scorer, planning episodes of `settings` one after another."""

    def __init__(self, settings: PlanSettings, *, model=None):
        """`settings` validated by the caller (once, not in every worker); `model`: the reward's model
        when the caller has it loaded already."""
        from ..envs.suite import get_suite

        self.settings = settings
        options = {"hide_goal_marker": True} if settings.hide_goal_marker else {}
        self.env = get_suite(settings.suite).env(settings.task, size=settings.size, camera=settings.camera, **options)
        self.scorer: Scorer | None = None
        if settings.reward == "oracle":
            self.scorer = OracleScorer()
        elif settings.reward == "model":
            model = model if model is not None else settings.model.load()
            self.scorer = ModelScorer(RewardModel(model, text=settings.goal_text(), image=settings.goal_image,
                                                  batch_size=max(settings.cem.population, settings.mppi.paths)))

    def run(self, episode: int) -> dict[str, Any]:
        """The episode's summary (and `frames` when recorded); None-success when the expert never got there."""
        s = self.settings
        from ..envs.placements import planning_seed  # here: the envs need the [sim] extra

        seed = planning_seed(s.seed, episode)
        expert_steps = warm_start(self.env, seed, s.steps_before_success)
        if expert_steps is None:
            return {"episode": episode, "placement_seed": seed, "skipped": "the scripted expert did not succeed"}
        rng = np.random.default_rng([s.seed, episode])
        result = run_episode(self.env, self.scorer, s.planner, rng, cem=s.cem, mppi=s.mppi, steps=s.steps,
                             receding=s.receding, record_frames=episode < s.record_episodes)
        out = {"episode": episode, "placement_seed": seed, "expert_steps_to_success": expert_steps,
               "start_steps_before_success": min(s.steps_before_success, expert_steps), **result.summary()}
        if result.frames is not None:
            out["frames"] = result.frames
        return out

    def close(self) -> None:
        self.env.close()
