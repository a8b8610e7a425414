"""`liv plan`'s settings: `PlanArgs`, the command's flags and the library's config in one (imports
no torch, so `liv --help` stays fast); `settings()` builds the workers' `PlanSettings` from it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

from ..jobs import SettingError, check_text_goal, literal
from ..modelspec import ModelSpec
from .planners import CEMConfig, MPPIConfig


@dataclass
class PlanArgs:
    """Plan with a reward in a simulated suite (MetaWorld, or the kitchen with --suite kitchen): each episode
    starts from the scripted expert's state some steps before its first success on a held-out placement; CEM
    (one open-loop plan, the paper's protocol) or MPPI (receding horizon) searches action sequences on the true
    simulator, scored by the reward's value of their final frame toward the goal, and the plan is executed.
    Success = the suite's success flag
    at any executed step. Writes OUT/summary.json, OUT/episodes/*.json, OUT/values.png and videos; a
    killed run continues where it stopped (`liv plan`; `run_plan`)."""

    task: str
    """The suite's task (see its task table, e.g. drawer-close, or microwave with --suite kitchen)."""
    out: Path
    """Output folder."""
    suite: str = "metaworld"
    """The simulated suite: metaworld or kitchen."""
    model: ModelSpec = field(default_factory=ModelSpec)
    """The reward's model (with --reward model)."""
    text: Optional[str] = None
    """The goal text (default: the task's instruction). Another task's instruction is the random-goal control."""
    goal_image: Optional[Path] = None
    """An image goal (PNG/JPEG of the render's size) instead of --text."""
    reward: Literal["model", "oracle"] = "model"
    """model: the LIV value of the final frame; oracle: the suite's shaped reward of the final state (MetaWorld's
    own; the kitchen's minus the task joints' distance from their goal)."""
    planner: Literal["cem", "mppi", "random"] = "cem"
    """cem, mppi, or random actions (the baseline; no reward)."""
    episodes: int = 20
    """Episodes (held-out placements 0..N-1)."""
    steps_before_success: Optional[int] = None
    """The warm start: this many expert steps before its first success (default: the planning study's k
    for the task: drawer-close 20, button-press 9, faucet-open, drawer-open and door-open 10; 10 for
    tasks it did not measure)."""
    iterations: int = 1
    """CEM iterations (1 or 3 in the paper) or MPPI iterations per step."""
    population: Optional[int] = None
    """CEM sequences per iteration (default: 200)."""
    elite_fraction: Optional[float] = None
    """CEM elites (default: 0.1)."""
    horizon: Optional[int] = None
    """Planning horizon (default: CEM 20, MPPI 12)."""
    paths: Optional[int] = None
    """MPPI sequences per step (K) (default: 32)."""
    receding: bool = False
    """CEM: plan again before every step (MPPI always does)."""
    cem_select: Optional[Literal["best", "last"]] = None
    """CEM: execute the best sequence of all iterations (best, the default) or the last one's best (last: LOREL's)."""
    cem_clip_samples: bool = True
    """CEM: clip samples to [-1, 1] before refitting; --no-cem-clip-samples refits them unclipped (LOREL's)."""
    mppi_shift_fill: Optional[Literal["repeat", "mean"]] = None
    """MPPI: the shifted mean's new last action repeats the one before (repeat, the default), or is the prior
    mean, zero (mean: VIP's default_act)."""
    steps: Optional[int] = None
    """Executed steps (default: the CEM horizon; 20 for MPPI and random)."""
    size: Optional[int] = None
    """Render size (default: the model's input size; 112 with --reward oracle)."""
    camera: Optional[str] = None
    """The suite's camera, the one the model was trained on (default: MetaWorld corner, the kitchen default)."""
    hide_goal_marker: bool = False
    """MetaWorld only: render without its goal-site marker (use it where the model's demos were made with
    `liv demos metaworld --hide-goal-marker`)."""
    seed: int = 0
    """Shifts the placements and seeds the planner's noise."""
    workers: int = 1
    """Processes planning different episodes (one env and one model each)."""
    videos: int = 2
    """MP4 + GIF of the first N episodes with the instruction on the frame."""

    def validate(self) -> None:
        """Every setting checked before anything is written: SettingErrors name the settings."""
        from ..envs.suite import suite_task, suite_tasks

        try:
            suite_tasks(self.suite)
        except ValueError as e:
            raise SettingError("{} " + literal(e), "suite") from None
        try:
            suite_task(self.task, self.suite)  # an unknown task (or another suite's) lists the suite's table
        except ValueError as e:
            raise SettingError("{} " + literal(e), "task") from None
        check_text_goal(self.text)
        if self.reward == "oracle" or self.planner == "random":
            what = "{} oracle" if self.reward == "oracle" else "{} random"
            which = "reward" if self.reward == "oracle" else "planner"
            if dataclasses.asdict(self.model) != dataclasses.asdict(ModelSpec()):
                raise SettingError(what + " uses no model; leave out {}/{}/{}/{}", which, "model", "pretrained",
                                   "precision", "backend")
            if self.text is not None or self.goal_image is not None:
                raise SettingError(what + " has no goal to give: {} and {} go with {} model", which, "text",
                                   "goal_image", "reward")
        if self.planner == "random" and (self.iterations != 1 or self.receding):
            raise SettingError("{} and {} do not apply to {} random", "iterations", "receding", "planner")
        defaults = PlanArgs(task=self.task, out=self.out)
        own = {"cem": {"population", "elite_fraction", "horizon", "iterations", "receding", "cem_select",
                       "cem_clip_samples"},
               "mppi": {"paths", "horizon", "iterations", "mppi_shift_fill"}, "random": set()}[self.planner]
        # given = not None (a flag given at its default value too); the two on/off flags only when changed
        foreign = [name for name in ("population", "elite_fraction", "paths", "horizon", "receding", "cem_select",
                                     "cem_clip_samples", "mppi_shift_fill")
                   if name not in own and getattr(self, name) != getattr(defaults, name)]
        if foreign:
            why = {"cem": "", "mppi": " (MPPI plans again before every step; {} sets its sequences)",
                   "random": " (random actions, no search)"}[self.planner]
            raise SettingError("{} do" + ("es" if len(foreign) == 1 else "") + " not apply to {} " + self.planner
                               + why, foreign, "planner", *(["paths"] if self.planner == "mppi" else []))
        lorel = [name for name in ("cem_select", "cem_clip_samples")
                 if getattr(self, name) != getattr(defaults, name)]
        if self.planner == "cem" and self.iterations == 1 and lorel:
            raise SettingError("{} act" + ("s" if len(lorel) == 1 else "") + " from the second CEM iteration on; give "
                               "{} 2 or more", lorel, "iterations")
        for name in ("horizon", "population", "paths", "steps", "size", "workers", "episodes"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise SettingError("{} must be >= 1; got " + str(value), name)
        from ..envs.suite import MAX_EPISODES, MAX_RENDER_SIZE, check_at_most

        check_at_most(self, {"episodes": (MAX_EPISODES, "per run"), "size": (MAX_RENDER_SIZE, "pixels")})
        if self.elite_fraction is not None and not 0 < self.elite_fraction <= 1:  # (nan too)
            raise SettingError("{} must lie in (0, 1]; got " + str(self.elite_fraction), "elite_fraction")
        if self.videos < 0:
            raise SettingError("{} must be >= 0 (0: none); got " + str(self.videos), "videos")
        from ..envs.placements import planning_seed  # (imports torch: here, not when `liv --help` loads this)

        try:  # a seed past planning's range would start from another use's placements
            planning_seed(self.seed, self.episodes - 1)
        except ValueError as e:
            raise SettingError("{} " + str(self.seed) + " with {} " + str(self.episodes) + ": " + literal(e), "seed",
                               "episodes") from None
        from ..envs.suite import get_suite

        suite = get_suite(self.suite)
        if self.camera is not None:
            suite.check_camera(self.camera)  # a SettingError naming --camera
        try:
            suite.check_options(hide_goal_marker=self.hide_goal_marker)
        except ValueError as e:
            raise SettingError("{}: " + literal(e), "suite") from None
        if self.reward == "model" and self.planner != "random" and self.model.model is None:
            raise SettingError("{} model scores plans with a model: give {} DIR (a trained model), or {} ARCH "
                               "{} WEIGHTS; {} oracle plans on the suite's own shaped reward", "reward", "model",
                               "model", "pretrained", "reward")

    def settings(self, image_size: int | None = None):
        """The worker-side settings (the goal image read, the planners' configs built); `image_size`: the
        model's input size, the default render size."""
        from ..envs.suite import get_suite
        from .protocol import PlanSettings

        goal = None
        if self.goal_image is not None:
            from ..data.base import read_image

            goal = read_image(self.goal_image)
        reward = "none" if self.planner == "random" else self.reward
        size = self.size if self.size is not None else (image_size if reward == "model" and image_size else 112)
        def given(value, default):  # a setting left out (None) is the planner's default
            return default if value is None else value

        cem = CEMConfig(horizon=given(self.horizon, 20), population=given(self.population, CEMConfig.population),
                        elite_fraction=given(self.elite_fraction, CEMConfig.elite_fraction),
                        iterations=self.iterations, select=given(self.cem_select, CEMConfig.select),
                        clip_samples=self.cem_clip_samples)
        mppi = dataclasses.replace(MPPIConfig(), horizon=given(self.horizon, 12),
                                   paths=given(self.paths, MPPIConfig.paths), iterations=self.iterations,
                                   shift_fill=given(self.mppi_shift_fill, MPPIConfig.shift_fill))
        settings = PlanSettings(task=self.task, suite=self.suite, planner=self.planner, reward=reward,
                                model=self.model if reward == "model" else None,
                                text=self.text, goal_image=goal, steps_before_success=self.steps_before_success,
                                size=size, camera=self.camera or get_suite(self.suite).default_camera,
                                hide_goal_marker=self.hide_goal_marker, cem=cem,
                                mppi=mppi,
                                receding=True if self.receding else None, steps=self.steps, seed=self.seed)
        try:
            settings.validate()
        except ValueError as e:
            if goal is not None and "goal image" in str(e):
                raise ValueError(f"{self.goal_image}: {e}") from None
            raise
        return settings


def training_render(model: ModelSpec) -> tuple[str, Path, dict] | None:
    """(the model as given, its training dataset, that dataset's render info) of a model that a `liv train`
    run made (RUN/final, RUN/best, or RUN/checkpoints/step_*.pt as --pretrained), where the run's
    config.json names a dataset that is still there; None where that is not known."""
    import json

    for given, run in ((model.pretrained, lambda p: p.parents[1]), (model.model, lambda p: p.parent)):
        if not given or not Path(given).exists():
            continue
        try:
            folder = run(Path(given).resolve())
            record = json.loads((folder / "config.json").read_text())
            if record.get("format") != "open_liv-run" or not record.get("data"):
                return None
            from ..data import open_dataset  # (imports torch: only where a run's model is given)

            dataset = open_dataset(record["data"], camera=record.get("camera"))
            return given, Path(record["data"]), dict(getattr(dataset, "render_info", {}) or {})
        except (OSError, ValueError, IndexError, TypeError):  # no run folder, or its dataset gone or unreadable
            return None
    return None


def check_training_suite(config: PlanArgs) -> None:
    """Refuse to plan in one suite with a model trained on another suite's demos (where its run records them)."""
    from ..envs.suite import check_same_suite, suite_of_dataset

    if config.reward != "model" or config.planner == "random":
        return
    found = training_render(config.model)
    if found is not None:
        given, data, info = found
        check_same_suite(config.suite, suite_of_dataset(info), f"the model {given} (trained on {data})")


def goal_marker_warning(config: PlanArgs) -> None:
    """Say (a warning through the `open_liv` logger) where the plan renders MetaWorld's goal marker
    otherwise than the frames the model was trained on, when the model's training data records it
    (`liv demos metaworld` writes render.goal_marker into the camera feature's info)."""
    import logging

    if config.reward != "model" or config.planner == "random":
        return
    found = training_render(config.model)
    if found is None or not isinstance(found[2].get("render.goal_marker"), bool):
        return
    given, data, info = found
    shown = info["render.goal_marker"]
    if shown == (not config.hide_goal_marker):
        return
    setting = f"render.goal_marker: {str(shown).lower()}"
    if shown:
        text = (f"--hide-goal-marker: the model {given} was trained on {data}, whose frames show MetaWorld's goal "
                f"marker ({setting}); the plan renders without it, so its frames differ from the model's training "
                f"frames (leave --hide-goal-marker out to render as they were)")
    else:
        text = (f"the model {given} was trained on {data}, whose frames hide MetaWorld's goal marker ({setting}); "
                f"the plan renders it, so its frames differ from the model's training frames (give "
                f"--hide-goal-marker to render as they were)")
    logging.getLogger("open_liv").warning(text)


PlanConfig = PlanArgs
"""The old name of `PlanArgs` (user code that builds `liv plan`'s flags in Python keeps working)."""
