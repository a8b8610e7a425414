"""Language-conditioned behaviour cloning on frozen LIV embeddings (the paper's LCBC), scored by rollouts
in MetaWorld. Imports the model and the envs; nothing in the core imports it."""

from .cloning import BC_RESUMABLE, PRESETS, BCConfig, BCPolicy, load_policy, policy_inputs, resume_bc, train_bc
from .embeddings import dataset_embeddings
from .rollouts import evaluate_run, rollout_task

__all__ = ["BC_RESUMABLE", "BCConfig", "BCPolicy", "PRESETS", "dataset_embeddings", "evaluate_run", "load_policy",
           "policy_inputs", "resume_bc", "rollout_task", "train_bc"]
