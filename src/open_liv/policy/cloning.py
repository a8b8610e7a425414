"""Language-conditioned behaviour cloning (the paper's LCBC) on frozen embeddings: an MLP from
[image embedding, task encoding, proprioception] to the demo's action, trained with MSE.

Proprioception is the hand position and gripper opening only (`state[:4]`, `--proprio hand`, the
paper's FrankaKitchen setting) or nothing (`none`, its MetaWorld setting). Object and goal positions are
never an input: with them a policy needs no vision.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, ClassVar, Literal, Optional, get_type_hints

import numpy as np
import torch
import tyro
from torch import nn

from .. import runs
from ..jobs import SettingError, SettingFileExists, SettingFileMissing, atomic_write_json, literal
from ..modelspec import ModelSpec, model_fingerprint
from ..runs import checkpoint_paths, read_metrics  # noqa: F401 (checkpoint_paths: the old import path)

PROPRIO_DIMS = {"hand": 4, "none": 0}  # MetaWorld's state: hand xyz, gripper, then object poses


@dataclass
class BCConfig:
    """`liv bc train`: an MLP policy on a frozen encoder's embeddings of a demo dataset."""

    data: Optional[Path] = None
    """Demo dataset with actions and states (e.g. `liv demos metaworld`); only expert episodes are used,
    failures are skipped. Required unless --resume."""
    out: Path = Path("runs/bc")
    """Run folder: policy.json, checkpoints/, metrics.jsonl."""
    encoder: ModelSpec = field(default_factory=ModelSpec)
    """The frozen encoder."""
    task_encoding: Literal["text", "onehot"] = "text"
    """The encoder's text embedding of the instruction, or one-hot per task."""
    proprio: Literal["hand", "none"] = "hand"
    """hand: hand position and gripper (state[:4]); none: no proprioception."""
    no_image: Annotated[bool, tyro.conf.FlagCreatePairsOff] = False  # one flag, --no-image: no --no-no-image
    """Leave the image embedding out (the baseline that shows what vision adds)."""
    hidden: list[int] = field(default_factory=lambda: [256, 256])
    """MLP hidden widths (ReLU)."""
    batchnorm: bool = True
    """BatchNorm on the input, as R3M's policies (without it raw embeddings, whose frames differ little,
    learn far slower: on two demos, loss 0.09 vs 0.011 after 400 steps)."""
    lr: float = 1e-3
    batch_size: int = 32
    steps: int = 20000
    seed: int = 0
    checkpoint_every: int = 2000
    """Steps between checkpoints (all kept: each is a few hundred KB; `liv bc eval` scores them)."""
    log_every: int = 100
    camera: Optional[str] = None
    """LeRobot camera key."""
    progress: bool = True

    record_keeps_unknown: ClassVar[bool] = True  # from_dict leaves out a setting of another version (runs.check_record)

    def __post_init__(self) -> None:
        if isinstance(self.encoder, dict):  # a run's record, or create_model's arguments
            self.encoder = ModelSpec.from_dict(self.encoder)

    def validate(self) -> None:
        if not math.isfinite(self.lr):
            raise SettingError("{} must be a finite number; got " + str(self.lr), "lr")
        if not self.lr > 0:
            raise SettingError("{} must be > 0; got " + str(self.lr), "lr")
        for name in ("batch_size", "steps", "checkpoint_every", "log_every"):
            if getattr(self, name) < 1:
                raise SettingError("{} must be >= 1; got " + str(getattr(self, name)), name)
        if any(h < 1 for h in self.hidden):
            raise SettingError("{} widths must be >= 1; got " + str(self.hidden), "hidden")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return {**d, "data": None if self.data is None else str(self.data), "out": str(self.out)}

    @classmethod
    def from_dict(cls, d: dict) -> "BCConfig":
        d = dict(d)
        d["data"] = None if d.get("data") is None else Path(d["data"])
        if "out" in d:
            d["out"] = Path(d["out"])
        return cls(**{k: v for k, v in d.items() if k in {f.name for f in dataclasses.fields(cls)}})


# The paper's MetaWorld policy (its LCBC table): tested for a few steps, never run by the study.
PRESETS = {"default": BCConfig(), "metaworld-paper": BCConfig(hidden=[1024, 1024, 1024], batch_size=4096)}
BC_RESUMABLE = ("steps", "progress")
"""The settings a resumed run may change; every other one is the run's own (`jobs.resume_with`)."""


class BCPolicy(nn.Module):
    """MLP [input] -> hidden (ReLU) -> action, optional BatchNorm on the input."""

    def __init__(self, in_dim: int, action_dim: int, hidden: list[int], batchnorm: bool = True):
        super().__init__()
        layers: list[nn.Module] = [nn.BatchNorm1d(in_dim)] if batchnorm else []
        width = in_dim
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, action_dim))
        self.net = nn.Sequential(*layers)
        self.in_dim, self.action_dim = in_dim, action_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


@dataclass
class InputLayout:
    """How a policy input is assembled: what each part is and the task table."""

    image_dim: int
    task_encoding: str
    tasks: list[str]
    """The instructions, in one-hot order."""
    task_dim: int
    proprio: str

    @property
    def dim(self) -> int:
        return self.image_dim + self.task_dim + PROPRIO_DIMS[self.proprio]


def task_codes(layout: InputLayout, texts: list[str], model=None) -> np.ndarray:
    """(n, task_dim) encodings of instructions: the model's text embeddings, or one-hot rows."""
    if layout.task_encoding == "onehot":
        unknown = sorted(set(texts) - set(layout.tasks))
        if unknown:
            raise ValueError(f"no one-hot code for {unknown}: the policy was trained on {layout.tasks}")
        return np.eye(len(layout.tasks), dtype=np.float32)[[layout.tasks.index(t) for t in texts]]
    from ..reward import inference

    with inference(model):
        return model.encode_text(list(texts)).numpy().astype(np.float32)


def policy_inputs(layout: InputLayout, image: np.ndarray | None, task: np.ndarray, state: np.ndarray) -> np.ndarray:
    """(n, dim) policy inputs from image embeddings (n, D) (None with no image), task codes (n, task_dim)
    and MetaWorld states (n, >=4): only the proprioceptive part of the state is read."""
    proprio = np.asarray(state, dtype=np.float32)[:, :PROPRIO_DIMS[layout.proprio]]
    parts = ([] if layout.image_dim == 0 else [np.asarray(image, dtype=np.float32)]) + [task, proprio]
    return np.concatenate(parts, axis=1)


def demo_episodes(dataset, config: BCConfig) -> tuple[list, dict]:
    """The dataset's expert episodes that a policy imitates and what was skipped; each checked: it has
    actions and states, and every value the policy reads (the action, the proprioceptive part of the
    state) is finite, so a NaN or inf is named here, not found steps later as a loss blamed on --lr."""
    experts = [ep for ep in dataset.episodes if ep.kind in (None, "expert")]
    episodes = [ep for ep in experts if ep.success is not False]  # an expert that timed out is no demo
    skipped = {"not expert": len(dataset.episodes) - len(experts), "unsuccessful": len(experts) - len(episodes)}
    skipped = {k: v for k, v in skipped.items() if v}
    if not episodes:
        raise ValueError(f"{dataset.root}: no expert episodes to imitate ({len(dataset.episodes)} episodes, all "
                         f"failures)")
    for ep in episodes:
        for name in ("action", "state"):
            if name not in ep.fields:
                raise ValueError(f"{dataset.root}: episode {ep.index} has no {name} (behaviour cloning needs "
                                 f"actions and states, e.g. a `liv demos metaworld` dataset)")
        for name, read in (("action", None), ("state", PROPRIO_DIMS[config.proprio])):
            values = np.asarray(ep.fields[name], dtype=np.float64)
            values = values.reshape(len(values), -1)[:, :read]  # the state's object poses are never read
            bad = np.argwhere(~np.isfinite(values))
            if len(bad):
                frame, column = (int(i) for i in bad[0])
                raise ValueError(f"{dataset.root}: episode {ep.index} ({ep.source}): {name}[{column}] is "
                                 f"{float(values[frame, column])} at frame {frame} ({len(bad)} non-finite value"
                                 f"{'s' if len(bad) > 1 else ''} in its {name}s); behaviour cloning needs finite "
                                 f"actions and states: fix the dataset or leave that episode out")
    return episodes, skipped


def demo_arrays(dataset, config: BCConfig, model) -> tuple[np.ndarray, np.ndarray, InputLayout, dict]:
    """Inputs and actions of every frame of the dataset's expert episodes, and what was skipped."""
    from .embeddings import dataset_embeddings

    episodes, skipped = demo_episodes(dataset, config)
    image = None
    image_dim = 0
    if not config.no_image:
        z, skipped["embedding_key"] = dataset_embeddings(model, dataset, progress=config.progress)
        starts, start = {}, 0  # rows of z follow dataset.episodes (indices may skip skipped episodes)
        for ep in dataset.episodes:
            starts[id(ep)], start = start, start + ep.length
        image = np.concatenate([z[starts[id(ep)]:starts[id(ep)] + ep.length] for ep in episodes])
        image_dim = z.shape[1]
    tasks = sorted({ep.text for ep in episodes})
    task_dim = len(tasks) if config.task_encoding == "onehot" else model.embed_dim
    layout = InputLayout(image_dim, config.task_encoding, tasks, task_dim, config.proprio)
    codes = task_codes(layout, tasks, model)
    task = np.concatenate([np.repeat(codes[tasks.index(ep.text)][None], ep.length, 0) for ep in episodes])
    state = np.concatenate([ep.fields["state"] for ep in episodes])
    actions = np.concatenate([ep.fields["action"] for ep in episodes]).astype(np.float32)
    return policy_inputs(layout, image, task, state), actions, layout, skipped


FORMAT = "open_liv-bc"
WHAT = "a `liv bc train`"


def _save(run: Path, policy, optimizer, generator, step: int, window: list[float]) -> Path:
    # the losses since the last log line: a resumed run logs the same mean as an uninterrupted one
    return runs.save_checkpoint(run, step, {"format": FORMAT, "step": step, "policy": policy.state_dict(),
                                            "optimizer": optimizer.state_dict(), "generator": generator.get_state(),
                                            "window": torch.tensor(window, dtype=torch.float64)},
                                resume=f"liv bc train --out {run} --resume",
                                restart=f"continue with `liv bc train --out {run} --resume` (from step 0)")


def _load_checkpoint(path: Path) -> dict:
    """A `liv bc train` checkpoint; anything else (a pickle of arbitrary objects, a cut-short file) is a
    CheckpointError (a ValueError) naming the file."""
    return runs.read_checkpoint(path, FORMAT, WHAT)


def _last_good_checkpoint(run: Path) -> tuple[Path, dict] | None:
    """The newest readable checkpoint of a run; a cut-short newer one is reported and skipped."""
    from ..weights import CheckpointError

    try:
        return runs.last_good_checkpoint(run, FORMAT, WHAT)
    except CheckpointError:  # none readable: the run starts over from step 0, as before
        return None


POLICY_RECORD = {"config": BCConfig, "layout": {**get_type_hints(InputLayout), "dim": int}, "action_dim": int,
                 "image_size": int, "camera": str, "encoder_weights": Optional[str], "goal_marker": Optional[bool],
                 "suite": Optional[str]}
"""What policy.json holds that a run's evaluation and resume read (`runs.check_record`): the settings, the
input layout, the frames' size and camera, the encoder's weights hash (null without an encoder), and
what runs from before them lack: the goal marker shown and the suite."""


def read_policy_meta(run: Path, *, checked: bool = True) -> dict:
    """A run's policy.json; a missing, cut-short or damaged one is an error naming it (and the key).
    `checked=False`: only a JSON object, unchecked against POLICY_RECORD (what a run says of itself, such
    as its suite, read before a refusal that names it rather than the keys a record lacks)."""
    meta_file = Path(run) / "policy.json"
    if not meta_file.is_file():
        raise FileNotFoundError(f"{run}: no policy.json; is it a `liv bc train` run folder?")
    try:
        meta = json.loads(meta_file.read_text())
    except ValueError as e:
        raise ValueError(f"{meta_file}: unreadable ({e}); the run's settings are lost: start a new run") from e
    return runs.check_record(meta_file, meta, POLICY_RECORD if checked else {})


def load_policy(run: Path, checkpoint: Path | None = None) -> tuple[BCPolicy, dict, int]:
    """The policy of a run (its last checkpoint unless given), the run's policy.json and the step."""
    run = Path(run)
    meta = read_policy_meta(run)
    if checkpoint is not None:
        state = _load_checkpoint(Path(checkpoint))
    else:
        found = _last_good_checkpoint(run)
        if found is None:
            raise FileNotFoundError(f"{run}/checkpoints: no readable checkpoint; train first (liv bc train)")
        state = found[1]
    config = BCConfig.from_dict(meta["config"])
    policy = BCPolicy(meta["layout"]["dim"], meta["action_dim"], config.hidden, config.batchnorm)
    policy.load_state_dict(state["policy"])
    policy.eval()
    return policy, meta, int(state["step"])



def _weights(model) -> str:
    return model_fingerprint(model)["weights"]


def resume_bc(run: str | os.PathLike, *, steps: int | None = None, progress: bool = True, **changes) -> dict:
    """Continue the run in `run` from its last checkpoint (to `steps` in all when given). Only the
    settings in BC_RESUMABLE may change (`jobs.resume_with`); any other raises a SettingError."""
    run = Path(run)
    if not (run / "policy.json").is_file():
        raise SettingFileMissing("{} " + literal(run) + " holds no `liv bc train` run (no policy.json) to continue",
                                 "resume")
    saved = BCConfig.from_dict(read_policy_meta(run)["config"])
    found = _last_good_checkpoint(run)
    config = runs.resume_settings(saved, {**changes, **({} if steps is None else {"steps": steps})}, BC_RESUMABLE,
                                  run=run, done=0 if found is None else int(found[1]["step"]))
    return train_bc(dataclasses.replace(config, out=run, progress=progress), resume=True)


def train_bc(config: BCConfig, *, resume: bool = False) -> dict:
    """Train a policy (`resume`: continue the one in config.out, see `resume_bc`); returns
    {"run", "step", "loss", "seconds", "frames", "skipped"}.

    Checkpoints are atomic; a resumed run draws the same batches as an uninterrupted one.
    """
    config.validate()
    if config.data is None:
        raise SettingError("{} is required: the demo dataset to imitate (or resume the run in {})", "data", "out")
    uses_encoder = not config.no_image or config.task_encoding == "text"
    if uses_encoder:  # the encoder is used: named before the claim
        config.encoder.check()

    def check_new(run: Path) -> None:
        if (run / "policy.json").exists():
            raise SettingFileExists("{} " + literal(run) + " holds a policy run already; continue it with {} or "
                                    "pick another {}", "out", "resume", "out")

    with runs.claimed_run(config.out, "bc train", own_files=("policy.json",),
                          inputs=(config.data, config.encoder if uses_encoder else None),
                          check_new=None if resume else check_new, flag="--resume" if resume else "--out"):
        return _train_bc(config, resume)


def _train_bc(config: BCConfig, resume: bool) -> dict:
    from ..data import open_dataset

    run = Path(config.out)
    meta_file = run / "policy.json"
    dataset = open_dataset(config.data, camera=config.camera)
    demo_episodes(dataset, config)  # refused before any work: missing or non-finite actions and states
    torch.manual_seed(config.seed)
    config = dataclasses.replace(config, encoder=config.encoder.resolved())  # a model folder: found from anywhere
    model = config.encoder.load(seed=-1) if (not config.no_image or config.task_encoding == "text") else None
    if model is not None and config.encoder.random_init():
        # an architecture at random init exists only in this process: keep it, so evaluation rolls out
        # with the very weights the policy was trained on
        model.save_pretrained(run / "encoder")
        config = dataclasses.replace(config, encoder=dataclasses.replace(
            config.encoder, model=str((run / "encoder").resolve()), pretrained=None))
    x, y, layout, skipped = demo_arrays(dataset, config, model)
    embedding_key = skipped.pop("embedding_key", None)
    inputs_key = _inputs_key(x, y, layout)
    if resume and meta_file.is_file():
        before = read_policy_meta(run)
        weights = None if model is None else _weights(model)  # the text codes too, where no frame is embedded
        if before.get("embedding_key") != embedding_key or before.get("encoder_weights") != weights:
            raise SettingError("{} " + literal(run) + ": the frozen embeddings differ from the ones this run was "
                               "trained on (the dataset or the encoder changed); start a new run", "resume")
        if before.get("inputs_key", inputs_key) != inputs_key:
            raise SettingError("{} " + literal(run) + ": the training inputs differ from the ones this run was "
                               "trained on (" + literal(f"{before.get('frames')} frames then, {len(x)} now: the "
                                                         f"dataset {config.data} changed") + "); start a new run",
                               "resume")
    policy = BCPolicy(layout.dim, y.shape[1], config.hidden, config.batchnorm)
    optimizer = torch.optim.Adam(policy.parameters(), lr=config.lr)
    generator = torch.Generator().manual_seed(config.seed)
    step, window = 0, []
    found = _last_good_checkpoint(run) if resume else None
    if found is not None:
        state = found[1]
        policy.load_state_dict(state["policy"])
        optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
        step = int(state["step"])
        window = [float(v) for v in state.get("window", torch.zeros(0)).tolist()]
        runs.drop_checkpoints_after(run, found[0])  # cut short: redone
    run.mkdir(parents=True, exist_ok=True)
    meta = {"config": config.to_dict(), "layout": {**dataclasses.asdict(layout), "dim": layout.dim},
            "action_dim": int(y.shape[1]), "frames": int(len(x)), "skipped": skipped, "embedding_key": embedding_key,
            "inputs_key": inputs_key, "encoder_weights": None if model is None else _weights(model),
            "image_size": int(dataset.read_frames(0, [0]).shape[1]),
            "camera": str(getattr(dataset, "camera", None) or "corner").removeprefix("observation.images."),
            # rollouts render as the demos were: a dataset that does not say showed MetaWorld's goal marker
            "goal_marker": bool(getattr(dataset, "render_info", {}).get("render.goal_marker", True)),
            # and in the suite they were made in (datasets from before the suite interface: MetaWorld's)
            "suite": str(getattr(dataset, "render_info", {}).get("render.suite", "metaworld"))}
    atomic_write_json(meta_file, meta)
    log_file = run / runs.METRICS
    if resume:  # lines past the checkpoint resumed from were lost with the kill: drop them
        runs.truncate_metrics(log_file, step)
    elif log_file.exists():  # a new run in a folder of ours that never reached policy.json
        log_file.unlink()
    records = read_metrics(log_file)
    xs, ys = torch.from_numpy(x), torch.from_numpy(y)
    losses = [r["loss"] for r in records if "loss" in r]
    start, loss_value, start_step = time.perf_counter(), (losses[-1] if losses else math.nan), step
    bar = runs.progress_bar(config.steps, step, "bc train", enabled=config.progress)
    policy.train()
    with runs.MetricsLog(run) as metrics, runs.Stop() as stop:
        while step < config.steps and not stop.requested:
            index = torch.randint(len(xs), (config.batch_size,), generator=generator)
            loss = nn.functional.mse_loss(policy(xs[index]), ys[index])
            if not torch.isfinite(loss):
                raise SettingError("the BC loss is " + f"{loss.item()} at step {step + 1}; lower " + "{}", "lr")
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            step += 1
            window.append(loss.item())
            if step % config.log_every == 0 or step == config.steps:
                loss_value = float(np.mean(window))
                window = []
                metrics.log(step, {"loss": loss_value})
                bar.set_postfix(loss=f"{loss_value:.4f}")
            if step % config.checkpoint_every == 0 or step == config.steps or stop.requested:
                _save(run, policy, optimizer, generator, step, window)
            bar.update(1)
        if stop.requested:
            bar.write(f"stopped by {stop.requested}: checkpoint of step {step} written to {run / runs.CHECKPOINTS}")
    bar.close()
    return {"run": run, "step": step, "loss": loss_value, "seconds": time.perf_counter() - start,
            "frames": len(x), "skipped": skipped, "trained": step - start_step, "stopped_by": stop.requested}


def _inputs_key(x: np.ndarray, y: np.ndarray, layout: InputLayout) -> str:
    """What a run trains on: the demos' actions and proprioception and the task table, exactly. The
    embeddings are left out (the embedding key and the encoder's weights cover them): recomputed on
    another CPU they may differ in the last bit, which must not refuse a resume."""
    import hashlib

    proprio = x[:, x.shape[1] - PROPRIO_DIMS[layout.proprio]:]
    digest = hashlib.sha256(json.dumps([list(x.shape), list(y.shape), layout.tasks]).encode())
    digest.update(np.ascontiguousarray(proprio).tobytes())
    digest.update(np.ascontiguousarray(y).tobytes())
    return digest.hexdigest()[:24]
