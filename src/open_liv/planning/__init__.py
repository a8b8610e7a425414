"""Planning with a reward: CEM and MPPI over the true simulator, scored by the final frame's value.

The paper's third use of LIV (its planning section; on MetaWorld, LOREL's protocol with the true
simulator in place of LOREL's learned video model). Dynamics are the simulator itself through exact
state save/restore: every imagined rollout starts from a snapshot of the real environment, which is
put back afterwards, so the real environment never advances while planning. A sequence's score is the
reward's value of its final frame toward the goal: with γ = 1 the sum of potential-based rewards
S(t+1) − S(t) telescopes to S(final) − S(start), the same ranking, so only final frames are rendered,
and they are encoded in one batch.

The package: `planners` (CEM, MPPI; any action dimension), `simulator` (the simulator's imagined rollouts,
the scorers, one executed episode), `protocol` (the MetaWorld warm-start protocol and the study's k per task)
and `job` (`plan_to_folder`, `liv plan`'s resumable folder).
"""

import importlib

_EXPORTS = {
    "config": ["PlanArgs", "PlanConfig"],
    "job": ["plan_episodes", "plan_model_id", "plan_to_folder", "run_plan", "settings_record"],
    "protocol": ["DEFAULT_WARM_START", "ORACLE_SUCCESS", "WARM_STARTS", "EpisodeRunner", "PlanSettings",
                 "oracle_ceiling", "oracle_reference", "warm_start", "warm_start_steps"],
    "planners": ["MPPI", "CEMConfig", "Dynamics", "Finals", "MPPIConfig", "Plan", "PlannerName", "Scorer", "plan_cem",
                 "score_rollouts"],
    "simulator": ["EpisodeResult", "ModelScorer", "OracleScorer", "SimulatorDynamics", "run_episode"],
}
_HOME = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_HOME)


def __getattr__(name: str):
    """Names load their submodule on first use: `planning.config` imports no torch, the rest do."""
    if name in _HOME:
        return getattr(importlib.import_module(f".{_HOME[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
