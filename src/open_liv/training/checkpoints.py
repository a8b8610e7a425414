"""`liv train`'s checkpoints, through the run scaffold (`open_liv.runs`): what a state holds, the
newest readable one on resume, the config it carries."""

from __future__ import annotations

from pathlib import Path

from .. import runs
from ..model import LIVModel
from ..runs import checkpoint_paths, save_atomically
from .config import RESUMABLE, TrainConfig

FORMAT = "open_liv-train"
WHAT = "an open-liv training"

__all__ = ["FORMAT", "checkpoint_paths", "load_checkpoint", "resume_config", "save_atomically", "save_checkpoint"]


def save_checkpoint(run: Path, model: LIVModel, optimizer, config: TrainConfig, step: int, counters: dict) -> Path:
    """Atomic (temp file + rename); keeps the last `keep_checkpoints`."""
    import torch

    state = {"format": FORMAT, "config": config.to_dict(), "step": step,
             "model": {k: v.detach().cpu() for k, v in model.clip.state_dict().items()},
             "optimizer": optimizer.state_dict(), "rng": torch.get_rng_state(), "counters": counters}
    return runs.save_checkpoint(run, step, state, resume=f"liv train --resume {run}", keep=config.keep_checkpoints)


def resume_config(run: Path, steps: int | None = None, **changes) -> TrainConfig:
    """The config of the run in `run`, set to continue it (to `steps` total steps when given). Only the
    settings in RESUMABLE may change (`runs.resume_settings`); any other raises a SettingError."""
    state = load_checkpoint(run, quiet=True)
    config = TrainConfig.from_dict(state["config"])
    config.out, config.resume = Path(run), Path(run)
    if steps is not None:
        changes["steps"] = steps
    return runs.resume_settings(config, changes, RESUMABLE, run=run, done=int(state["step"]))


def load_checkpoint(run: Path, *, quiet: bool = False) -> dict:
    """The newest readable checkpoint of a run. A corrupt newest one (a disk that filled up, a copy cut
    short) is named in a warning and the one before it is used; raises when none can be read."""
    found = runs.last_good_checkpoint(run, FORMAT, WHAT, quiet=quiet)
    if found is None:
        raise FileNotFoundError(f"{run}: no checkpoints to resume from (looked in {Path(run) / runs.CHECKPOINTS})")
    return found[1]
