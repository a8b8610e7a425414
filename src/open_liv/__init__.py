"""open-liv: LIV (Language-Image Value learning) as a library and the `liv` command.

The public names are loaded on first use, so `import open_liv.data` (or the CLI's `--help`) does not
pay for torch models and open_clip.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {"CheckpointError": "weights", "LIVModel": "model", "ModelConfig": "model", "create_model": "model",
            "list_models": "model", "RewardModel": "reward", "relabel": "reward", "transition_rewards": "reward",
            "encode_frames": "reward",
            "relabel_dataset": "relabelling", "ModelSpec": "modelspec"}
_SUBMODULES = ("data", "evaluation", "jobs", "metrics", "model", "modelspec", "objectives", "planning", "plots",
               "relabelling", "reward", "runs", "scoring", "tasks", "training", "transforms", "weights")
__all__ = sorted([*_EXPORTS, "objectives"])


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module 'open_liv' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
