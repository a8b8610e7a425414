"""Planning with a reward: CEM and MPPI over the true simulator, scored by the final frame's value.

The paper's third use of LIV (its planning section; on MetaWorld, LOREL's protocol with the true
simulator in place of LOREL's learned video model). Dynamics are the simulator itself through exact
state save/restore: every imagined rollout starts from a snapshot of the real environment, which is
put back afterwards, so the real environment never advances while planning. A sequence's score is the
reward's value of its final frame toward the goal: with γ = 1 the sum of potential-based rewards
S(t+1) − S(t) telescopes to S(final) − S(start), the same ranking, so only final frames are rendered,
and they are encoded in one batch.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator, Literal, Protocol

import numpy as np

from .reward import RewardModel

ACTION_DIM = 4  # MetaWorld: hand displacement xyz and gripper


@dataclass
class Finals:
    """What a batch of imagined rollouts ends in."""

    frames: np.ndarray | None
    """(N,H,W,3) uint8 final frames (None when the scorer reads none)."""
    rewards: np.ndarray
    """(N,) MetaWorld's reward of each final state."""
    success: np.ndarray
    """(N,) MetaWorld's success flag of each final state."""
    reached: np.ndarray
    """(N,) the success flag at any step of the rollout."""


class Scorer(Protocol):
    """A sequence's score from what its rollout ends in (higher is better)."""

    name: str
    needs_frames: bool

    def __call__(self, finals: Finals) -> np.ndarray: ...


class OracleScorer:
    """MetaWorld's own shaped reward of the final state, plus 10 (its reward's range) when the final
    state is a success: a state-based reference that tests the planner. The success term matters:
    some shaped rewards peak before success (button-press: 1.61 two steps before the press, 1.59 at it)."""

    name = "oracle"
    needs_frames = False
    value_scale = 1.0  # MPPI's kappa applies to scores times this

    def __call__(self, finals: Finals) -> np.ndarray:
        return np.asarray(finals.rewards, dtype=np.float64) + 10.0 * np.asarray(finals.success, dtype=np.float64)


class ModelScorer:
    """A `RewardModel`'s value of each final frame toward its goal (text, or image without text)."""

    needs_frames = True

    def __init__(self, reward: RewardModel, name: str = "model"):
        self.reward, self.name = reward, name
        # MPPI weighs sequences by exp(kappa x score): on the paper's value scale S / (1 - gamma), not raw
        # cosines (a spread of ~0.05 across sequences would make the weights nearly uniform)
        self.value_scale = 1.0 / (1.0 - reward.model.gamma) / reward.scale

    def __call__(self, finals: Finals) -> np.ndarray:
        return self.values(finals.frames)

    def values(self, frames: np.ndarray) -> np.ndarray:
        values = np.asarray(self.reward.values(frames), dtype=np.float64)
        if not np.all(np.isfinite(values)):
            raise ValueError(f"the reward model returned non-finite values for {int((~np.isfinite(values)).sum())} "
                             f"of {len(values)} frames; its weights may be broken")
        return values


class SimulatorDynamics:
    """Imagined rollouts on an env with `get_state`/`set_state` (`MetaWorldEnv`): each sequence starts
    from the env's current state, and the env is restored to it afterwards, bit-exact."""

    def __init__(self, env):
        self.env = env
        self.seconds = {"physics": 0.0, "render": 0.0}
        self.sequences = 0

    def rollout(self, actions: np.ndarray, *, render: bool) -> Finals:
        """Run every sequence of `actions` (N,H,A) from the current state; only final frames are rendered."""
        actions = np.asarray(actions, dtype=np.float64)
        if actions.ndim != 3 or actions.shape[-1] != ACTION_DIM:
            raise ValueError(f"actions must be (sequences, horizon, {ACTION_DIM}); got {actions.shape}")
        env, start = self.env, self.env.get_state()
        n = len(actions)
        frames, rewards = [], np.zeros(n)
        success, reached = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        try:
            for i, sequence in enumerate(actions):
                tick = time.perf_counter()
                env.set_state(start)
                for action in sequence:
                    _, reward, _, truncated, info = env.step(action)
                    reached[i] |= bool(info["success"])
                    if truncated:  # the episode's step limit: MetaWorld refuses further steps
                        break
                rewards[i], success[i] = reward, bool(info["success"])
                tock = time.perf_counter()
                self.seconds["physics"] += tock - tick
                if render:
                    frames.append(env.render())
                    self.seconds["render"] += time.perf_counter() - tock
        finally:
            env.set_state(start)
        self.sequences += n
        return Finals(np.stack(frames) if render else None, rewards, success, reached)


def _scores(scorer: Scorer, finals: Finals, seconds: dict) -> np.ndarray:
    tick = time.perf_counter()
    scores = np.asarray(scorer(finals), dtype=np.float64)
    seconds["score"] = seconds.get("score", 0.0) + time.perf_counter() - tick
    if scores.shape != finals.rewards.shape:
        raise ValueError(f"the {scorer.name} scorer returned {scores.shape} scores for {len(finals.rewards)} sequences")
    return scores


@dataclass
class CEMConfig:
    """The cross-entropy method (LOREL's MetaWorld planner): the first iteration samples uniformly in
    [−1, 1], later ones from a Gaussian fitted to the previous iteration's elites."""

    horizon: int = 20
    population: int = 200
    elite_fraction: float = 0.1
    iterations: int = 1

    def validate(self) -> None:
        for name in ("horizon", "population", "iterations"):
            if getattr(self, name) < 1:
                raise ValueError(f"CEM {name} must be >= 1; got {getattr(self, name)}")
        if not 0 < self.elite_fraction <= 1:
            raise ValueError(f"CEM elite fraction must be in (0, 1]; got {self.elite_fraction}")


@dataclass
class MPPIConfig:
    """MPPI (VIP's defaults, from trajopt): K filtered-noise sequences around the running mean, which
    becomes their exp(kappa · score)-weighted average."""

    horizon: int = 12
    paths: int = 32
    kappa: float = 5.0
    beta: tuple[float, float, float] = (0.25, 0.8, 0.0)
    sigma: float = 1.0
    iterations: int = 1

    def validate(self) -> None:
        for name in ("horizon", "paths", "iterations"):
            if getattr(self, name) < 1:
                raise ValueError(f"MPPI {name} must be >= 1; got {getattr(self, name)}")
        if self.sigma <= 0 or self.kappa <= 0:
            raise ValueError(f"MPPI sigma and kappa must be > 0; got {self.sigma}, {self.kappa}")


@dataclass
class Plan:
    actions: np.ndarray
    """(H,A) the sequence to execute."""
    score: float
    """Its score (for MPPI, the best sampled sequence's)."""
    iteration_scores: list[float]
    """The best score of each iteration."""


def plan_cem(dynamics: SimulatorDynamics, scorer: Scorer, config: CEMConfig, rng: np.random.Generator,
             seconds: dict | None = None) -> Plan:
    """The best sequence CEM finds from the env's current state (the env is left as it was)."""
    config.validate()
    seconds = {} if seconds is None else seconds
    shape = (config.population, config.horizon, ACTION_DIM)
    elites = max(1, int(round(config.elite_fraction * config.population)))
    best, best_score, per_iteration = None, -np.inf, []
    mean = std = None
    for iteration in range(config.iterations):
        if iteration == 0:
            actions = rng.uniform(-1.0, 1.0, size=shape)
        else:
            actions = np.clip(mean + std * rng.standard_normal(shape), -1.0, 1.0)
        scores = _scores(scorer, dynamics.rollout(actions, render=scorer.needs_frames), seconds)
        order = np.argsort(scores)
        top = actions[order[-elites:]]
        mean, std = top.mean(axis=0), top.std(axis=0)
        if scores[order[-1]] > best_score:
            best, best_score = actions[order[-1]].copy(), float(scores[order[-1]])
        per_iteration.append(float(scores[order[-1]]))
    return Plan(best, best_score, per_iteration)


class MPPI:
    """The MPPI planner's state: the running mean sequence, shifted after each executed action."""

    def __init__(self, config: MPPIConfig):
        config.validate()
        self.config = config
        self.mean = np.zeros((config.horizon, ACTION_DIM))

    def perturbed(self, rng: np.random.Generator) -> np.ndarray:
        """(K,H,A) sequences: the mean plus temporally filtered Gaussian noise (trajopt's filter)."""
        c = self.config
        eps = c.sigma * rng.standard_normal((c.paths, c.horizon, ACTION_DIM))
        for t in range(2, c.horizon):
            eps[:, t] = c.beta[0] * eps[:, t] + c.beta[1] * eps[:, t - 1] + c.beta[2] * eps[:, t - 2]
        return np.clip(self.mean + eps, -1.0, 1.0)

    def plan(self, dynamics: SimulatorDynamics, scorer: Scorer, rng: np.random.Generator,
             seconds: dict | None = None) -> Plan:
        seconds = {} if seconds is None else seconds
        best_score, per_iteration = -np.inf, []
        for _ in range(self.config.iterations):
            actions = self.perturbed(rng)
            scores = _scores(scorer, dynamics.rollout(actions, render=scorer.needs_frames), seconds)
            scale = getattr(scorer, "value_scale", 1.0)
            weights = np.exp(self.config.kappa * scale * (scores - scores.max()))
            self.mean = np.tensordot(weights / weights.sum(), actions, axes=1)
            best_score = max(best_score, float(scores.max()))
            per_iteration.append(float(scores.max()))
        return Plan(self.mean.copy(), best_score, per_iteration)

    def advance(self) -> None:
        """After executing mean[0]: shift the mean one step, repeating its last action."""
        self.mean = np.concatenate([self.mean[1:], self.mean[-1:]])


PlannerName = Literal["cem", "mppi", "random"]


@dataclass
class EpisodeResult:
    """One planned episode in the real env."""

    success: bool
    first_success: int | None
    """Executed step (0-based) of the first success."""
    actions: np.ndarray
    env_rewards: list[float]
    """MetaWorld's reward after each executed step."""
    values: list[float] | None
    """The reward model's value of the start frame and of each executed frame (model scorers)."""
    plan_scores: list[float]
    """The best score of each plan (one for open-loop CEM, one per step with a receding horizon)."""
    seconds: dict[str, float]
    frames: np.ndarray | None = None
    """(T+1,H,W,3) the start frame and each executed frame, when recorded."""

    def summary(self) -> dict[str, Any]:
        return {"success": self.success, "first_success": self.first_success, "steps": len(self.actions),
                "env_rewards": [round(r, 4) for r in self.env_rewards],
                "values": None if self.values is None else [round(v, 5) for v in self.values],
                "plan_scores": [round(s, 5) for s in self.plan_scores],
                "seconds": {k: round(v, 3) for k, v in self.seconds.items()}}


def run_episode(env, scorer: Scorer | None, planner: PlannerName, rng: np.random.Generator, *,
                cem: CEMConfig | None = None, mppi: MPPIConfig | None = None, steps: int | None = None,
                receding: bool | None = None, record_frames: bool = False,
                stop_at_success: bool = True) -> EpisodeResult:
    """Plan from the env's current state and execute in it; success = MetaWorld's flag at any executed step.

    `cem`: one open-loop plan of `horizon` actions, all executed (the paper's protocol; with `steps`
    beyond the horizon the next plan starts where it ended), or with `receding=True` a new plan before
    every step. `mppi`: receding horizon (the default), or open-loop plans of its horizon one after
    another. `random`: uniform random actions, the baseline. `steps` (default: the CEM horizon, else 20)
    caps the executed steps; an episode stops at its first success unless told otherwise.
    """
    cem, mppi = cem or CEMConfig(), mppi or MPPIConfig()
    if planner not in ("cem", "mppi", "random"):
        raise ValueError(f"unknown planner {planner!r}; planners: cem, mppi, random")
    if planner != "random" and scorer is None:
        raise ValueError(f"the {planner} planner needs a scorer (a reward)")
    receding = (planner == "mppi") if receding is None else receding
    steps = (cem.horizon if planner == "cem" else 20) if steps is None else steps
    dynamics = SimulatorDynamics(env)
    seconds: dict[str, float] = {}
    model_values = isinstance(scorer, ModelScorer)
    frames = [env.render()] if (record_frames or model_values) else None
    actions, env_rewards, plan_scores = [], [], []
    success, first = False, None
    queue: list[np.ndarray] = []
    mppi_state = MPPI(mppi) if planner == "mppi" else None
    start = time.perf_counter()
    for t in range(steps):
        if not queue:
            if planner == "random":
                queue = list(rng.uniform(-1.0, 1.0, size=(steps, ACTION_DIM)))
            else:
                plan = (plan_cem(dynamics, scorer, cem, rng, seconds) if planner == "cem"
                        else mppi_state.plan(dynamics, scorer, rng, seconds))
                plan_scores.append(plan.score)
                queue = [plan.actions[0]] if receding else list(plan.actions)
        action = queue.pop(0)
        if mppi_state is not None:
            if receding:
                mppi_state.advance()
            elif not queue:  # an open-loop MPPI plan is spent
                mppi_state = MPPI(mppi)
        tick = time.perf_counter()
        _, reward, _, truncated, info = env.step(action)
        seconds["execute"] = seconds.get("execute", 0.0) + time.perf_counter() - tick
        actions.append(np.asarray(action, dtype=np.float32))
        env_rewards.append(float(reward))
        if frames is not None:
            frames.append(env.render())
        if info["success"] and not success:
            success, first = True, t
        if (success and stop_at_success) or truncated:
            break
    seconds["physics"] = dynamics.seconds["physics"]
    seconds["render"] = dynamics.seconds["render"]
    values = None
    if model_values:
        tick = time.perf_counter()
        values = scorer.values(np.stack(frames)).tolist()
        seconds["curve"] = time.perf_counter() - tick
    seconds["total"] = time.perf_counter() - start
    return EpisodeResult(success, first, np.stack(actions), env_rewards, values, plan_scores, seconds,
                         np.stack(frames) if record_frames else None)


def warm_start(env, seed: int, steps_before_success: int, *, max_steps: int = 300):
    """Reset the env to placement `seed`, run the scripted expert (noise-free) to its first success and
    put the env back to the state `steps_before_success` expert steps before it (never before the reset).

    Returns the expert's step count to success, or None (env left at the end) if it never succeeded.
    """
    import warnings

    from .envs.metaworld import expert_policy

    if steps_before_success < 1:
        raise ValueError(f"the warm start must be >= 1 step before success; got {steps_before_success}")
    warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")  # MetaWorld's experts
    obs, _ = env.reset(seed=seed)
    expert = expert_policy(env.task)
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


def warm_start_steps(task: str) -> int:
    """The default warm start of a task: the planning study's k, else DEFAULT_WARM_START."""
    from .tasks import get_task

    return WARM_STARTS.get(get_task(task).name, DEFAULT_WARM_START)


def oracle_ceiling(task: str, steps_before_success: int) -> tuple[int, float] | None:
    """What the oracle reached in the planning study from this warm start: (k, success rate) at this k,
    or at a smaller measured k where it already solved nothing (so this one is at least as hard); None
    when the study did not measure it."""
    from .tasks import get_task

    measured = ORACLE_SUCCESS.get(get_task(task).name, {})
    if steps_before_success in measured:
        return steps_before_success, measured[steps_before_success]
    hopeless = [k for k, rate in measured.items() if k < steps_before_success and rate == 0.0]
    return (max(hopeless), 0.0) if hopeless else None


# Episode i of a task plans from placement PLACEMENT_SEED + i: seeds no demo split uses (train 0..,
# heldout 1_000_003..), so planning never starts from a training placement.
PLACEMENT_SEED = 3_000_017


@dataclass
class PlanSettings:
    """Everything a worker process needs to plan episodes of one task (picklable)."""

    task: str
    planner: PlannerName = "cem"
    reward: Literal["model", "oracle", "none"] = "model"
    model_factory: Callable[[], Any] | None = None
    """Builds the LIVModel (a picklable callable: workers build their own)."""
    text: str | None = None
    """The goal text (default: the task's instruction)."""
    goal_image: np.ndarray | None = None
    """An image goal (H,W,3) instead of the text."""
    steps_before_success: int | None = None
    """The warm start (default: `warm_start_steps(task)`, the planning study's k for the task)."""
    size: int = 112
    camera: str = "corner"
    cem: CEMConfig = field(default_factory=CEMConfig)
    mppi: MPPIConfig = field(default_factory=MPPIConfig)
    receding: bool | None = None
    steps: int | None = None
    seed: int = 0
    """Placements are PLACEMENT_SEED + 10 000 x seed + episode; the planner's noise is seeded per episode too."""
    record_episodes: int = 0
    """Keep the frames of the first this many episodes (for videos)."""

    def __post_init__(self) -> None:
        if self.steps_before_success is None:
            self.steps_before_success = warm_start_steps(self.task)

    def validate(self) -> None:
        from .tasks import get_task

        get_task(self.task)  # an unknown task lists the table
        if self.planner not in ("cem", "mppi", "random"):
            raise ValueError(f"unknown planner {self.planner!r}; planners: cem, mppi, random")
        if self.text is not None and not self.text.strip():
            raise ValueError("--text is empty; give the instruction to plan for (or leave it out for the task's own)")
        if self.reward == "model" and self.model_factory is None:
            raise ValueError("a model reward needs a model")
        if self.planner != "random" and self.reward == "none":
            raise ValueError(f"the {self.planner} planner needs a reward (model or oracle)")
        if self.size < 8 or self.size % 2:
            raise ValueError(f"the render size must be even and >= 8 (videos are h264, 4:2:0); got {self.size}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"executed steps must be >= 1; got {self.steps}")
        if self.goal_image is not None:
            if self.text is not None:
                raise ValueError("give one goal: --text or --goal-image (a plan scores its final frames against one)")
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
        from .tasks import get_task

        if self.goal_image is not None:
            return None
        return self.text if self.text is not None else get_task(self.task).instruction


class EpisodeRunner:
    """One process's env and scorer, planning episodes of `settings` one after another."""

    def __init__(self, settings: PlanSettings):
        from .envs.metaworld import MetaWorldEnv

        settings.validate()
        self.settings = settings
        self.env = MetaWorldEnv(settings.task, size=settings.size, camera=settings.camera)
        self.scorer: Scorer | None = None
        if settings.reward == "oracle":
            self.scorer = OracleScorer()
        elif settings.reward == "model":
            model = settings.model_factory()
            self.scorer = ModelScorer(RewardModel(model, text=settings.goal_text(), image=settings.goal_image,
                                                  batch_size=max(settings.cem.population, settings.mppi.paths)))

    def run(self, episode: int) -> dict[str, Any]:
        """The episode's summary (and `frames` when recorded); None-success when the expert never got there."""
        s = self.settings
        seed = PLACEMENT_SEED + 10_000 * s.seed + episode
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


_runner: EpisodeRunner | None = None


def _init_worker(settings: PlanSettings, threads: int) -> None:
    global _runner
    import torch

    torch.set_num_threads(threads)
    _runner = EpisodeRunner(settings)


def _run_in_worker(episode: int) -> dict[str, Any]:
    return _runner.run(episode)


def plan_episodes(settings: PlanSettings, episodes: list[int], *, workers: int = 1) -> Iterator[dict[str, Any]]:
    """Plan each episode (index into the held-out placements) and yield its summary as it finishes, in
    any order with workers > 1 (one env and one model per process, each with cores / workers threads)."""
    import os

    settings.validate()
    if not episodes:
        return
    workers = max(1, min(workers, len(episodes)))
    if workers == 1:
        runner = EpisodeRunner(settings)
        try:
            for episode in episodes:
                yield runner.run(episode)
        finally:
            runner.close()
        return
    import multiprocessing as mp

    threads = max(1, (os.cpu_count() or 1) // workers)
    ctx = mp.get_context("spawn")  # a clean process per worker: no GL state inherited from the parent
    with ctx.Pool(workers, initializer=_init_worker, initargs=(settings, threads)) as pool:
        yield from pool.imap_unordered(_run_in_worker, episodes)


def settings_record(settings: PlanSettings, model_id: str | None) -> dict[str, Any]:
    """What a folder's episodes depend on (JSON): a rerun with other settings must not mix into it."""
    import dataclasses
    import hashlib

    record = {k: v for k, v in dataclasses.asdict(settings).items()
              if k not in ("model_factory", "goal_image", "record_episodes")}
    record["text"] = settings.goal_text() if settings.reward == "model" else settings.text
    record["mppi"]["beta"] = list(settings.mppi.beta)
    for planner in ("cem", "mppi"):  # only the planner in use
        if settings.planner != planner:
            del record[planner]
    record["model"] = model_id if settings.reward == "model" else None
    record["goal_image"] = (None if settings.goal_image is None
                            else hashlib.sha256(np.ascontiguousarray(settings.goal_image).tobytes()).hexdigest()[:16])
    return record


def plan_to_folder(settings: PlanSettings, episodes: int, out, *, model_id: str | None = None, workers: int = 1,
                   videos: int = 2, progress: bool = True, fps: int = 10) -> dict[str, Any]:
    """Plan `episodes` episodes and write OUT/episodes/episode_NNN.json as each finishes, then
    OUT/summary.json, OUT/values.png (per-episode value curves) and OUT/videos/episode_NNN.{mp4,gif} of
    the first `videos` episodes with the instruction on the frame. A rerun continues a killed one
    (finished episodes are kept); OUT must not hold episodes planned with other settings."""
    import dataclasses
    import json
    from pathlib import Path

    from tqdm.auto import tqdm

    from .data.video import write_video
    from .plots import captioned, episode_values, write_gif

    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1; got {episodes}")
    out = Path(out)
    record = settings_record(settings, model_id)
    settings_file = out / "settings.json"
    if settings_file.exists():
        try:
            saved = json.loads(settings_file.read_text())
        except ValueError:
            raise ValueError(f"{settings_file}: unreadable (cut short?), so the episodes beside it cannot be matched "
                             f"to these settings; delete {out} to start over or pick another --out") from None
        if saved != record:
            changed = sorted(k for k in record if saved.get(k) != record[k])
            hint = (f"; the default warm start is now the planning study's k for the task: pass "
                    f"--steps-before-success {saved['steps_before_success']} to continue this folder"
                    if "steps_before_success" in changed else "")
            raise ValueError(f"{out} holds episodes planned with other settings ({', '.join(changed)} differ); "
                             f"pick another --out or delete it" + hint)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    from .jobs import atomic_write_text

    atomic_write_text(settings_file, json.dumps(record, indent=2) + "\n")
    path = lambda i: out / "episodes" / f"episode_{i:03d}.json"  # noqa: E731
    todo = [i for i in range(episodes) if not path(i).exists()]
    videos = min(videos, episodes)
    lost = [i for i in range(videos) if i not in todo and not (out / "videos" / f"episode_{i:03d}.gif").exists()
            and "skipped" not in json.loads(path(i).read_text())]
    todo = sorted(set(todo) | set(lost))  # a video lost to a kill is planned again
    settings = dataclasses.replace(settings, record_episodes=videos)
    if settings.reward == "oracle":
        caption = f"oracle: {settings.task}"
    else:
        caption = settings.goal_text() or f"goal image ({settings.task})"
    bar = tqdm(total=episodes, initial=episodes - len(todo), desc=f"plan {settings.task} ({settings.planner})",
               unit="episode", disable=not progress)
    try:
        for result in plan_episodes(settings, todo, workers=workers):
            frames = result.pop("frames", None)
            if frames is not None:
                (out / "videos").mkdir(exist_ok=True)
                flags = [""] + ["success" if result["first_success"] is not None and t >= result["first_success"]
                                else "" for t in range(len(frames) - 1)]
                shown = captioned(frames, caption, flags=flags)
                stem = out / "videos" / f"episode_{result['episode']:03d}"
                write_video(stem.with_suffix(".mp4"), shown, fps=fps)
                write_gif(shown, stem.with_suffix(".gif"), fps=fps)
            tmp = path(result["episode"]).with_suffix(".tmp")
            tmp.write_text(json.dumps(result) + "\n")
            tmp.replace(path(result["episode"]))
            bar.update(1)
    finally:
        bar.close()
    results = [json.loads(path(i).read_text()) for i in range(episodes)]
    played = [r for r in results if "skipped" not in r]
    summary = {**{k: record[k] for k in ("task", "planner", "reward", "text", "steps_before_success", "model")},
               "episodes": len(played), "successes": sum(r["success"] for r in played),
               "success_rate": float(np.mean([r["success"] for r in played])) if played else None,
               "skipped": len(results) - len(played),
               "seconds_per_episode": float(np.mean([r["seconds"]["total"] for r in played])) if played else None,
               "seconds_split": {k: float(np.mean([r["seconds"].get(k, 0.0) for r in played]))
                                 for k in ("physics", "render", "score", "execute")} if played else {},
               "settings": record}
    ceiling = oracle_ceiling(settings.task, settings.steps_before_success)
    summary["oracle_ceiling"] = None if ceiling is None else {"steps_before_success": ceiling[0],
                                                              "success_rate": ceiling[1], "episodes": 20}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    curves = [{"values": r["values"] if r["values"] is not None else r["env_rewards"], "success": r["success"],
               "first_success": r["first_success"] if r["values"] is not None else
               (None if r["first_success"] is None else r["first_success"] - 1)} for r in played]
    if curves:
        episode_values(curves, out / "values.png", title=f"{settings.task}: \"{caption}\" ({settings.planner}, "
                       f"{summary['successes']}/{summary['episodes']} solved)",
                       ylabel="value S(frame, goal)" if settings.reward == "model" else "MetaWorld reward")
    return summary
