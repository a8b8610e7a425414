"""LIV training: the config and presets, distributed plumbing, checkpoint I/O and the loop.

One code path for one process and for N processes under torchrun; `train(config)` runs it.
"""

from .checkpoints import checkpoint_paths, load_checkpoint, resume_config, save_checkpoint
from .config import OBJECTIVE_WEIGHTS, PRESETS, RESUMABLE, Objective, TrainConfig
from .distributed import Dist, gather, setup_distributed
from .loop import TrainResult, batch_loss, build_model, build_optimizer, build_sampler, train

__all__ = ["OBJECTIVE_WEIGHTS", "PRESETS", "RESUMABLE", "Dist", "Objective", "TrainConfig", "TrainResult", "batch_loss",
           "build_model", "build_optimizer", "build_sampler", "checkpoint_paths", "gather", "load_checkpoint",
           "resume_config", "save_checkpoint", "setup_distributed", "train"]
