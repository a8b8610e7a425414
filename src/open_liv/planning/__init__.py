"""Planning with a reward: CEM and MPPI over the true simulator, scored by the final frame's value.

The paper's third use of LIV (its planning section; on MetaWorld, LOREL's protocol with the true
simulator in place of LOREL's learned video model). Dynamics are the simulator itself through exact
state save/restore: every imagined rollout starts from a snapshot of the real environment, which is
put back afterwards, so the real environment never advances while planning. A sequence's score is the
reward's value of its final frame toward the goal: with γ = 1 the sum of potential-based rewards
S(t+1) − S(t) telescopes to S(final) − S(start), the same ranking, so only final frames are rendered,
and they are encoded in one batch.

The package: `planners` (CEM, MPPI; any action dimension), `rollout` (the simulator's imagined rollouts,
the scorers, one executed episode), `metaworld` (the warm-start protocol and the study's k per task)
and `job` (`plan_to_folder`, `liv plan`'s resumable folder).
"""

from .job import plan_episodes, plan_model_id, plan_to_folder, settings_record
from .metaworld import (DEFAULT_WARM_START, ORACLE_SUCCESS, WARM_STARTS, EpisodeRunner, PlanSettings, oracle_ceiling,
                        warm_start, warm_start_steps)
from .planners import MPPI, CEMConfig, Dynamics, Finals, MPPIConfig, Plan, PlannerName, Scorer, plan_cem, score_rollouts
from .rollout import EpisodeResult, ModelScorer, OracleScorer, SimulatorDynamics, run_episode

__all__ = ["CEMConfig", "DEFAULT_WARM_START", "Dynamics", "EpisodeResult", "EpisodeRunner", "Finals", "MPPI",
           "MPPIConfig", "ModelScorer", "ORACLE_SUCCESS", "OracleScorer", "Plan", "PlanSettings", "PlannerName",
           "Scorer", "SimulatorDynamics", "WARM_STARTS", "oracle_ceiling", "plan_cem", "plan_episodes",
           "plan_model_id", "plan_to_folder", "run_episode", "score_rollouts", "settings_record", "warm_start",
           "warm_start_steps"]
