"""Training checkpoints: atomic writes, the newest readable one on resume, the config they carry."""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from ..jobs import atomic_path, naming_disk_full, resume_with
from ..model import LIVModel
from ..weights import CheckpointError
from .config import RESUMABLE, TrainConfig

log = logging.getLogger(__name__)


def checkpoint_paths(run: Path) -> list[Path]:
    """A run's checkpoints, oldest first."""
    return sorted((run / "checkpoints").glob("step_*.pt"))


def save_atomically(state: dict, path: Path, *, resume: str, restart: str = "run the same command again") -> Path:
    """`torch.save(state)` to `path` atomically (`jobs.atomic_path`: the partial file is removed on any
    error). A full disk or quota is a `jobs.DiskFullError` naming `path`, the checkpoint before it (never
    written over, so intact) and `resume`, the command that continues from it (`restart` where there is
    none yet)."""
    previous = [p for p in sorted(path.parent.glob("step_*.pt")) if p.name < path.name]
    then = (f"the previous checkpoint, {previous[-1]}, is intact: free some space and continue with `{resume}`"
            if previous else f"there is no earlier checkpoint: free some space and {restart}")
    with naming_disk_full(path, then), atomic_path(path) as tmp:
        torch.save(state, tmp)
    return path


def save_checkpoint(run: Path, model: LIVModel, optimizer, config: TrainConfig, step: int, counters: dict) -> Path:
    """Atomic (temp file + rename); keeps the last `keep_checkpoints`."""
    folder = run / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"step_{step:08d}.pt"
    state = {"format": "open_liv-train", "config": config.to_dict(), "step": step,
             "model": {k: v.detach().cpu() for k, v in model.clip.state_dict().items()},
             "optimizer": optimizer.state_dict(), "rng": torch.get_rng_state(), "counters": counters}
    save_atomically(state, path, resume=f"liv train --resume {run}")
    for old in checkpoint_paths(run)[:-config.keep_checkpoints]:
        old.unlink()
    return path


def resume_config(run: Path, steps: int | None = None, **changes) -> TrainConfig:
    """The config of the run in `run`, set to continue it (to `steps` total steps when given). Only the
    settings in RESUMABLE may change (`jobs.resume_with`); any other raises a SettingError."""
    config = TrainConfig.from_dict(load_checkpoint(run, quiet=True)["config"])
    config.out, config.resume = Path(run), Path(run)
    if steps is not None:
        changes["steps"] = steps
    return resume_with(config, changes, RESUMABLE, run=run)


def _read(path: Path) -> dict:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a file cut short fails anywhere in torch.load's readers
        raise CheckpointError(f"{path}: unreadable checkpoint ({str(e).splitlines()[0]})") from e
    if not isinstance(state, dict) or state.get("format") != "open_liv-train":
        raise CheckpointError(f"{path}: not an open-liv training checkpoint")
    return state


def load_checkpoint(run: Path, *, quiet: bool = False) -> dict:
    """The newest readable checkpoint of a run. A corrupt newest one (a disk that filled up, a copy cut
    short) is named in a warning and the one before it is used; raises when none can be read."""
    paths = checkpoint_paths(run)
    if not paths:
        raise FileNotFoundError(f"{run}: no checkpoints to resume from (looked in {run / 'checkpoints'})")
    errors = []
    for path in reversed(paths):
        try:
            state = _read(path)
        except CheckpointError as e:
            errors.append(str(e))
            continue
        if errors and not quiet:
            log.warning("%s; resuming from the previous one, %s (step %d)", "; ".join(errors), path.name, state["step"])
        return state
    raise CheckpointError(f"{run}: no readable checkpoint:\n  " + "\n  ".join(errors))
