"""open-liv: LIV (Language-Image Value learning) as a library and the `liv` command."""

from . import objectives
from .checkpoints import CheckpointError
from .model import LIVModel, ModelConfig, create_model, list_models
from .reward import RewardModel, relabel

__version__ = "0.1.0"
__all__ = ["CheckpointError", "LIVModel", "ModelConfig", "RewardModel", "create_model", "list_models", "objectives",
           "relabel"]
