"""Rollouts on the true simulator: imagined ones from an exact state snapshot (the real env never
advances while planning), the scorers that rank them, and one planned episode executed for real."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..reward import RewardModel
from .planners import MPPI, CEMConfig, Finals, MPPIConfig, PlannerName, Scorer, plan_cem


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
    """Imagined rollouts on an env with `get_state`/`set_state` (a suite's env): each sequence starts
    from the env's current state, and the env is restored to it afterwards, bit-exact."""

    def __init__(self, env):
        self.env = env
        self.action_dim = int(env.action_space.shape[0])
        self.seconds = {"physics": 0.0, "render": 0.0}
        self.sequences = 0

    def rollout(self, actions: np.ndarray, *, render: bool) -> Finals:
        """Run every sequence of `actions` (N,H,A) from the current state; only final frames are rendered."""
        actions = np.asarray(actions, dtype=np.float64)
        if actions.ndim != 3 or actions.shape[-1] != self.action_dim:
            raise ValueError(f"actions must be (sequences, horizon, {self.action_dim}); got {actions.shape}")
        env, start = self.env, self.env.get_state()
        n = len(actions)
        frames, rewards = [], np.zeros(n)
        success, reached = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        first = np.full(n, -1, dtype=np.int64)
        try:
            for i, sequence in enumerate(actions):
                tick = time.perf_counter()
                env.set_state(start)
                for t, action in enumerate(sequence):
                    _, reward, _, truncated, info = env.step(action)
                    if info["success"] and not reached[i]:
                        reached[i], first[i] = True, t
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
        return Finals(np.stack(frames) if render else None, rewards, success, reached, first)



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
    candidate_reached: bool | None = None
    """The search's ceiling for this episode: some sequence a plan rolled out reached success within the
    steps the episode had left when it was planned, or the episode succeeded (MPPI executes a weighted
    mean no candidate equals); None for random actions."""

    def summary(self) -> dict[str, Any]:
        return {"success": self.success, "first_success": self.first_success, "steps": len(self.actions),
                "env_rewards": [round(r, 4) for r in self.env_rewards],
                "values": None if self.values is None else [round(v, 5) for v in self.values],
                "plan_scores": [round(s, 5) for s in self.plan_scores],
                "candidate_reached": self.candidate_reached,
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
    success, first, reached = False, None, None
    queue: list[np.ndarray] = []
    mppi_state = MPPI(mppi, dynamics.action_dim) if planner == "mppi" else None
    start = time.perf_counter()
    for t in range(steps):
        if not queue:
            if planner == "random":
                queue = list(rng.uniform(-1.0, 1.0, size=(steps, dynamics.action_dim)))
            else:
                plan = (plan_cem(dynamics, scorer, cem, rng, seconds) if planner == "cem"
                        else mppi_state.plan(dynamics, scorer, rng, seconds))
                plan_scores.append(plan.score)
                reached = bool(reached) or (plan.earliest_success is not None and plan.earliest_success < steps - t)
                queue = [plan.actions[0]] if receding else list(plan.actions)
        action = queue.pop(0)
        if mppi_state is not None:
            if receding:
                mppi_state.advance()
            elif not queue:  # an open-loop MPPI plan is spent
                mppi_state = MPPI(mppi, dynamics.action_dim)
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
    if reached is not None:
        reached = reached or success
    seconds["physics"] = dynamics.seconds["physics"]
    seconds["render"] = dynamics.seconds["render"]
    values = None
    if model_values:
        tick = time.perf_counter()
        values = scorer.values(np.stack(frames)).tolist()
        seconds["curve"] = time.perf_counter() - tick
    seconds["total"] = time.perf_counter() - start
    return EpisodeResult(success, first, np.stack(actions), env_rewards, values, plan_scores, seconds,
                         np.stack(frames) if record_frames else None, reached)
