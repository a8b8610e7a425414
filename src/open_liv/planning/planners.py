"""The planners, for any action space in [-1, 1]^A: CEM (LOREL's), MPPI (VIP's) and the pieces they share.

A planner asks a `Dynamics` to roll out (N, H, A) action sequences from its current state and a
`Scorer` to rank what they end in (`Finals`); it never steps anything for real.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np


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
    first_success: np.ndarray | None = None
    """(N,) the step of each rollout's first success, -1 for none (None: not tracked; `reached` counts)."""

    def earliest_success(self) -> int | None:
        """The earliest step at which some rollout succeeded (None: none did)."""
        if not np.any(self.reached):
            return None
        if self.first_success is None:
            return 0
        return int(self.first_success[self.first_success >= 0].min())


class Scorer(Protocol):
    """A sequence's score from what its rollout ends in (higher is better)."""

    name: str
    needs_frames: bool

    def __call__(self, finals: Finals) -> np.ndarray: ...


class Dynamics(Protocol):
    """Imagined rollouts from a current state that they leave as it was (`rollout.SimulatorDynamics`)."""

    action_dim: int

    def rollout(self, actions: np.ndarray, *, render: bool) -> Finals: ...


def score_rollouts(scorer: Scorer, finals: Finals, seconds: dict) -> np.ndarray:
    """The scorer's scores of a batch of rollouts, its time added to `seconds['score']`."""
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
    select: Literal["best", "last"] = "best"
    """best: the best-scoring sequence of all iterations; last: the last iteration's best (LOREL's)."""
    clip_samples: bool = True
    """Clip the Gaussian's samples to [-1, 1] before scoring and refitting; False fits the elites unclipped,
    as LOREL does (the simulator clips what it executes either way)."""

    def validate(self) -> None:
        for name in ("horizon", "population", "iterations"):
            if getattr(self, name) < 1:
                raise ValueError(f"CEM {name} must be >= 1; got {getattr(self, name)}")
        if not 0 < self.elite_fraction <= 1:
            raise ValueError(f"CEM elite fraction must be in (0, 1]; got {self.elite_fraction}")
        if self.select not in ("best", "last"):
            raise ValueError(f"CEM select must be best or last; got {self.select!r}")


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
    shift_fill: Literal["repeat", "mean"] = "repeat"
    """After each executed step the mean shifts by one: repeat its last action, or start the new last step
    from the prior mean, zero (VIP's `default_act: mean`)."""

    def validate(self) -> None:
        for name in ("horizon", "paths", "iterations"):
            if getattr(self, name) < 1:
                raise ValueError(f"MPPI {name} must be >= 1; got {getattr(self, name)}")
        if self.sigma <= 0 or self.kappa <= 0:
            raise ValueError(f"MPPI sigma and kappa must be > 0; got {self.sigma}, {self.kappa}")
        if self.shift_fill not in ("repeat", "mean"):
            raise ValueError(f"MPPI shift fill must be repeat or mean; got {self.shift_fill!r}")


@dataclass
class Plan:
    actions: np.ndarray
    """(H,A) the sequence to execute."""
    score: float
    """Its score (for MPPI, the best sampled sequence's)."""
    iteration_scores: list[float]
    """The best score of each iteration."""
    earliest_success: int | None = None
    """The earliest step at which some sequence the planner rolled out reached success (None: none did):
    what a perfect scorer of these candidates could have picked (the search's ceiling, whatever the reward),
    counted by the caller against the steps an episode has left."""


def _earliest(a: int | None, b: int | None) -> int | None:
    return b if a is None else a if b is None else min(a, b)


def plan_cem(dynamics: Dynamics, scorer: Scorer, config: CEMConfig, rng: np.random.Generator,
             seconds: dict | None = None) -> Plan:
    """The best sequence CEM finds from the dynamics' current state (which is left as it was)."""
    config.validate()
    seconds = {} if seconds is None else seconds
    shape = (config.population, config.horizon, dynamics.action_dim)
    elites = max(1, int(round(config.elite_fraction * config.population)))
    best: np.ndarray | None = None
    best_score, per_iteration, earliest = -np.inf, [], None
    mean = std = np.zeros(0)
    for iteration in range(config.iterations):
        if iteration == 0:
            actions = rng.uniform(-1.0, 1.0, size=shape)
        else:
            actions = mean + std * rng.standard_normal(shape)
            if config.clip_samples:
                actions = np.clip(actions, -1.0, 1.0)
        finals = dynamics.rollout(np.clip(actions, -1.0, 1.0), render=scorer.needs_frames)
        earliest = _earliest(earliest, finals.earliest_success())
        scores = score_rollouts(scorer, finals, seconds)
        order = np.argsort(scores)
        top = actions[order[-elites:]]
        mean, std = top.mean(axis=0), top.std(axis=0)
        if scores[order[-1]] > best_score or config.select == "last":
            best, best_score = actions[order[-1]].copy(), float(scores[order[-1]])
        per_iteration.append(float(scores[order[-1]]))
    assert best is not None  # the first iteration's best beats -inf (scores are finite)
    return Plan(np.clip(best, -1.0, 1.0), best_score, per_iteration, earliest)


class MPPI:
    """The MPPI planner's state: the running mean sequence, shifted after each executed action."""

    def __init__(self, config: MPPIConfig, action_dim: int):
        config.validate()
        self.config, self.action_dim = config, action_dim
        self.mean = np.zeros((config.horizon, action_dim))

    def perturbed(self, rng: np.random.Generator) -> np.ndarray:
        """(K,H,A) sequences: the mean plus temporally filtered Gaussian noise (trajopt's filter)."""
        c = self.config
        eps = c.sigma * rng.standard_normal((c.paths, c.horizon, self.action_dim))
        for t in range(2, c.horizon):
            eps[:, t] = c.beta[0] * eps[:, t] + c.beta[1] * eps[:, t - 1] + c.beta[2] * eps[:, t - 2]
        return np.clip(self.mean + eps, -1.0, 1.0)

    def plan(self, dynamics: Dynamics, scorer: Scorer, rng: np.random.Generator,
             seconds: dict | None = None) -> Plan:
        seconds = {} if seconds is None else seconds
        best_score, per_iteration, earliest = -np.inf, [], None
        for _ in range(self.config.iterations):
            actions = self.perturbed(rng)
            finals = dynamics.rollout(actions, render=scorer.needs_frames)
            earliest = _earliest(earliest, finals.earliest_success())
            scores = score_rollouts(scorer, finals, seconds)
            scale = getattr(scorer, "value_scale", 1.0)
            weights = np.exp(self.config.kappa * scale * (scores - scores.max()))
            self.mean = np.tensordot(weights / weights.sum(), actions, axes=1)
            best_score = max(best_score, float(scores.max()))
            per_iteration.append(float(scores.max()))
        return Plan(self.mean.copy(), best_score, per_iteration, earliest)

    def advance(self) -> None:
        """After executing mean[0]: shift the mean one step, its new last action by `shift_fill`."""
        fill = self.mean[-1:] if self.config.shift_fill == "repeat" else np.zeros_like(self.mean[-1:])
        self.mean = np.concatenate([self.mean[1:], fill])


PlannerName = Literal["cem", "mppi", "random"]
