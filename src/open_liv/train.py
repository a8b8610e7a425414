"""LIV training: one code path for one process and for N processes under torchrun (DDP).

The InfoNCE negatives and the VIP log-mean-exp run over the global batch: embeddings are gathered
across ranks with gradient, every rank computes the same global loss, and DDP's gradient average
then equals the gradient of one process on the whole batch. Checkpoints are atomic and carry the
config, step, optimiser and RNG state; the sampler is a pure function of the step, so a resumed run
continues exactly where it stopped.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

import torch
import torch.distributed as dist
from torch import nn

from . import objectives
from .data import LIVSampler, SamplerConfig, open_dataset
from .model import LIVModel, create_model, is_model_directory

Objective = Literal["liv", "clip", "vip", "tcn+clip", "liv+vipl"]
# (clip_weight, vision_weight, lang_weight) of the LIV family; DESIGN.md "LIV".
OBJECTIVE_WEIGHTS = {"liv": (1.0, 1.0, 0.0), "clip": (1.0, 0.0, 0.0), "vip": (0.0, 1.0, 0.0),
                     "liv+vipl": (1.0, 1.0, 1.0)}


@dataclass
class TrainConfig:
    """`liv train`: LIV pre-training and fine-tuning on CPU, one GPU or many (torchrun)."""

    data: Optional[Path] = None
    """Training dataset (any format `liv data check` reads). Required unless --resume."""
    out: Path = Path("runs/liv")
    """Run folder: checkpoints/, metrics.jsonl, TensorBoard events, final/."""
    arch: str = "tiny-rn"
    """Architecture (see `liv models`); ignored when --init is a model directory."""
    init: str = "none"
    """Initial weights: none, a released LIV model.pt / OpenAI CLIP file / open_clip file, a model
    directory, or the tags liv / openai."""
    allow_torchscript: bool = False
    """Allow a TorchScript --init file (OpenAI's CLIP downloads); unpickling runs code."""
    objective: Objective = "liv"
    """liv (InfoNCE + VIP image goal), clip (InfoNCE), vip (VIP image goal), liv+vipl (+ VIP text goal),
    tcn+clip (tcn_alpha TCN + (1 - tcn_alpha) InfoNCE)."""
    clip_weight: Optional[float] = None
    """Override the objective's InfoNCE weight."""
    vision_weight: Optional[float] = None
    """Override the objective's VIP (image goal) weight."""
    lang_weight: Optional[float] = None
    """Override the objective's VIP (text goal) weight."""
    gamma: float = 0.98
    """Discount: V = S / (1 - gamma)."""
    num_negatives: int = 0
    """VIP negatives: one extra log-mean-exp over k permutations of (ot, ot1); TCN negatives for tcn+clip."""
    temperature: Literal["none", "fixed", "learnable"] = "none"
    """InfoNCE temperature: none (the original's raw cosines), fixed, or learnable (CLIP's logit_scale)."""
    temperature_value: float = 0.1
    """The fixed temperature, or the learnable one's start."""
    mask_duplicate_texts: bool = False
    """Samples with the same caption are not InfoNCE negatives of each other."""
    sampling: Literal["auto", "episode", "subclip"] = "auto"
    """Whole episodes (start 0, goal last frame) or sub-clips (the EPIC rule); auto as the original."""
    text_alpha: float = 0.95
    """Sub-clips draw the text frame from the last (1 - text_alpha) of the episode."""
    tcn_alpha: float = 0.5
    """tcn+clip mix."""
    freeze: Literal["none", "text", "image"] = "none"
    """Freeze a tower (`text` is the original's grad_text=False)."""
    batch_size: int = 32
    """Samples per step, per process (the global batch is batch_size x processes)."""
    steps: int = 1000
    """Total optimiser steps."""
    minutes: Optional[float] = None
    """Also stop (checkpointed, with final/) once training has run this many minutes in all, resumes
    included, so a slower machine still finishes on time."""
    lr: float = 1e-5
    """Adam learning rate."""
    weight_decay: float = 1e-3
    """Adam's coupled L2 weight decay (the original's; not AdamW)."""
    augment: Literal["none", "rctraj", "metaworld"] = "none"
    """Frame augmentation (see the sampler)."""
    camera: Optional[str] = None
    """LeRobot camera key."""
    seed: int = 0
    """Seeds the model init, the sampler and the negatives."""
    precision: Literal["auto", "bf16", "fp32"] = "auto"
    """Tower numerics: auto (bf16 autocast + channels_last where fast), bf16, fp32."""
    workers: int = 0
    """DataLoader worker processes per training process."""
    cache_mb: int = 2048
    """Keep decoded frames in memory when the (per-process share of the) dataset fits in this many MiB
    (not with augmentation); 0 turns it off."""
    skip_bad: bool = False
    """Skip broken episodes (counted and reported) instead of stopping."""
    eval_data: Optional[Path] = None
    """Held-out dataset: its loss is logged as eval/... every eval_every steps."""
    eval_every: int = 100
    """Steps between evaluations (and reward-value dumps of held-out episodes)."""
    eval_batches: int = 4
    """Batches per evaluation (fixed: the same samples every time)."""
    curve_episodes: int = 3
    """Held-out episodes whose per-frame values are written to curves/ at each evaluation."""
    eval_metrics: bool = True
    """Also compute the reward-quality metrics (VOC, goal accuracy, success AUC) on --eval-data."""
    best_metric: str = "voc_text"
    """Keep RUN/best: the model with the highest eval/<best_metric> so far (e.g. voc_text, goal_accuracy)."""
    checkpoint_every: int = 500
    """Steps between checkpoints (and one at the end)."""
    keep_checkpoints: int = 3
    """How many recent checkpoints to keep."""
    log_every: int = 10
    """Steps between metrics.jsonl / TensorBoard records."""
    max_nonfinite: int = 10
    """Stop after this many non-finite losses in a row (each is skipped, counted and reported)."""
    sync_batchnorm: bool = False
    """SyncBatchNorm across ranks (CUDA only; BatchNorm statistics are per rank otherwise)."""
    resume: Optional[Path] = None
    """Continue the run in this folder at its last checkpoint (with --steps N: up to N total steps)."""
    progress: bool = True
    """Show a progress bar."""

    def weights(self) -> tuple[float, float, float]:
        base = OBJECTIVE_WEIGHTS.get(self.objective, (0.0, 0.0, 0.0))
        return tuple(b if o is None else o for b, o in zip(base, (self.clip_weight, self.vision_weight,
                                                                   self.lang_weight)))

    def validate(self) -> None:
        if self.data is None:
            raise ValueError("--data is required (or --resume RUN)")
        if self.objective not in OBJECTIVE_WEIGHTS and self.objective != "tcn+clip":
            raise ValueError(f"unknown objective {self.objective!r}; one of {', '.join(OBJECTIVE_WEIGHTS)}, tcn+clip")
        if self.objective != "tcn+clip" and not any(self.weights()):
            raise ValueError("all objective weights are 0: nothing to train")
        for name in ("batch_size", "steps", "eval_every", "checkpoint_every", "log_every", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1")
        if self.minutes is not None and not self.minutes > 0:
            raise ValueError(f"--minutes must be > 0; got {self.minutes}")

    def to_dict(self) -> dict:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        names = {f.name: f for f in dataclasses.fields(cls)}
        kwargs = {k: (Path(v) if v is not None and k in ("data", "out", "eval_data", "resume") else v)
                  for k, v in d.items() if k in names}
        return cls(**kwargs)


PRESETS: dict[str, TrainConfig] = {
    # The paper's fine-tuning: LIV (1, 1, 0), batch 64, 10k steps, lr 1e-5, RN50.
    "finetune": TrainConfig(arch="RN50", objective="liv", batch_size=64, steps=10_000, lr=1e-5,
                            augment="rctraj"),
    # The paper's pre-training: LIV + VIP-L (1, 1, 1) with 3 negatives, batch 512, 200k steps.
    "pretrain": TrainConfig(arch="RN50", objective="liv+vipl", num_negatives=3, batch_size=512, steps=200_000,
                            lr=1e-5, augment="rctraj"),
    # FINDINGS.md's best CPU recipe from random init: sub-clips, VIP-L 1 with 3 negatives, InfoNCE at
    # temperature 0.1, lr 1e-4, batch 32, about 600 steps in 10 minutes.
    "cpu-small": TrainConfig(arch="tiny-rn", objective="liv+vipl", num_negatives=3, temperature="fixed",
                             temperature_value=0.1, sampling="subclip", batch_size=32, steps=600, lr=1e-4,
                             checkpoint_every=200, eval_every=100),
}


# ----------------------------------------------------------------------------------------------------
# Distributed plumbing


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed() -> Dist:
    """Join the torchrun process group when launched by torchrun (gloo on CPU, nccl on CUDA)."""
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return Dist()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))


class _GatherWithGrad(torch.autograd.Function):
    """all_gather whose backward sums every rank's gradient and returns this rank's slice."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        ctx.rank, ctx.rows = dist.get_rank(), x.shape[0]
        parts = [torch.empty_like(x) for _ in range(dist.get_world_size())]
        dist.all_gather(parts, x.contiguous())
        return torch.cat(parts, dim=0)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        grad = grad.contiguous()
        dist.all_reduce(grad)
        return grad[ctx.rank * ctx.rows:(ctx.rank + 1) * ctx.rows]


def gather(x: torch.Tensor) -> torch.Tensor:
    """Concatenate a tensor over all ranks along dim 0 (equal sizes), keeping the gradient to the local part."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return x
    if x.requires_grad:
        return _GatherWithGrad.apply(x)
    parts = [torch.empty_like(x) for _ in range(dist.get_world_size())]
    dist.all_gather(parts, x.contiguous())
    return torch.cat(parts, dim=0)


def text_ids(texts: list[str], device: torch.device) -> torch.Tensor:
    """Stable ids of captions (the same on every rank) for duplicate masking."""
    return torch.tensor([zlib.crc32(t.encode()) for t in texts], dtype=torch.int64, device=device)


# ----------------------------------------------------------------------------------------------------
# The loss of one batch


def _temperature(model: LIVModel, config: TrainConfig):
    if config.temperature == "none":
        return None
    if config.temperature == "fixed":
        return config.temperature_value
    return 1.0 / model.clip.logit_scale.exp()


def step_generator(config: TrainConfig, step: int) -> torch.Generator:
    """Negatives' permutations: one generator per step, identical on every rank."""
    return torch.Generator().manual_seed(config.seed * 1_000_003 + step)


def uses_text(config: TrainConfig) -> bool:
    return config.objective == "tcn+clip" or bool(config.weights()[0] or config.weights()[2])


def batch_loss(model: nn.Module, batch: dict, config: TrainConfig, step: int,
               distributed: bool = True) -> objectives.LossTerms:
    """Encode a batch, gather it over ranks (unless `distributed=False`) and apply the objective (fp32)."""
    live = model.module if hasattr(model, "module") else model
    collect = gather if distributed else (lambda x: x)
    frames = batch["frames"]  # (B, K, 3, S, S) uint8
    b, k = frames.shape[:2]
    captions = list(batch["text"])
    unique = sorted(set(captions))  # a batch repeats few task texts: encode each once
    z_image, z_unique = model(frames.flatten(0, 1), unique if uses_text(config) else None)
    z = collect(z_image.view(b, k, -1))
    text = None
    if z_unique is not None:
        text = collect(z_unique[torch.tensor([unique.index(c) for c in captions], device=z_unique.device)])
    ids = collect(text_ids(captions, z.device)) if config.mask_duplicate_texts else None
    generator = step_generator(config, step)
    temperature = _temperature(live, config)
    if config.objective == "tcn+clip":
        return objectives.tcn_clip_loss(z[:, 5], z[:, 6], z[:, 7], z[:, 4], text, tcn_alpha=config.tcn_alpha,
                                        num_negatives=config.num_negatives or 3, temperature=temperature,
                                        texts=ids, mask_duplicate_texts=config.mask_duplicate_texts,
                                        generator=generator)
    clip_w, vision_w, lang_w = config.weights()
    return objectives.liv_loss(*z[:, :5].unbind(1), text, clip_weight=clip_w, vision_weight=vision_w,
                               lang_weight=lang_w, gamma=config.gamma, num_negatives=config.num_negatives,
                               temperature=temperature, texts=ids,
                               mask_duplicate_texts=config.mask_duplicate_texts, generator=generator)


# ----------------------------------------------------------------------------------------------------
# Building blocks


def build_model(config: TrainConfig, device: torch.device) -> LIVModel:
    torch.manual_seed(config.seed)  # the same initial weights on every rank
    if config.init != "none" and is_model_directory(config.init):
        model = create_model(config.init, precision=config.precision, device=device)
    else:
        pretrained = None if config.init == "none" else config.init
        model = create_model(config.arch, pretrained=pretrained, precision=config.precision, device=device,
                             allow_torchscript=config.allow_torchscript, gamma=config.gamma)
    if config.temperature == "learnable":
        with torch.no_grad():
            model.clip.logit_scale.fill_(math.log(1.0 / config.temperature_value))
    else:
        model.clip.logit_scale.requires_grad_(False)  # unused: keep it out of the optimiser
    freeze = "text" if not uses_text(config) else config.freeze  # an unused tower gets no gradient anyway
    if freeze != "none":
        for name, p in model.clip.named_parameters():
            is_image = name.startswith("visual.")
            if (freeze == "image") == is_image and name != "logit_scale":
                p.requires_grad_(False)
    return model.train()


def build_optimizer(model: nn.Module, config: TrainConfig) -> torch.optim.Optimizer:
    """The original's optimiser: Adam with coupled L2 weight decay on every trained parameter."""
    params = [p for p in model.parameters() if p.requires_grad]
    kwargs = dict(lr=config.lr, betas=(0.9, 0.98), eps=1e-6, weight_decay=config.weight_decay)
    try:  # the same update in one fused kernel: 1.25x faster steps for tiny-rn on this CPU
        return torch.optim.Adam(params, fused=True, **kwargs)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, **kwargs)


def build_sampler(path: Path, config: TrainConfig, image_size: int, d: Dist, seed: int) -> LIVSampler:
    dataset = open_dataset(path, camera=config.camera)
    sampler_config = SamplerConfig(image_size=image_size, sampling=config.sampling, text_alpha=config.text_alpha,
                                   tcn=config.objective == "tcn+clip", augment=config.augment, seed=seed,
                                   skip_bad=config.skip_bad, cache_mb=config.cache_mb)
    return LIVSampler(dataset, sampler_config, rank=d.rank, world_size=d.world)


# ----------------------------------------------------------------------------------------------------
# Checkpoints


def checkpoint_paths(run: Path) -> list[Path]:
    return sorted((run / "checkpoints").glob("step_*.pt"))


def save_checkpoint(run: Path, model: LIVModel, optimizer, config: TrainConfig, step: int, counters: dict) -> Path:
    """Atomic (temp file + rename); keeps the last `keep_checkpoints`."""
    folder = run / "checkpoints"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"step_{step:08d}.pt"
    tmp = folder / f".{path.name}.tmp"
    state = {"format": "open_liv-train", "config": config.to_dict(), "step": step,
             "model": {k: v.detach().cpu() for k, v in model.clip.state_dict().items()},
             "optimizer": optimizer.state_dict(), "rng": torch.get_rng_state(), "counters": counters}
    torch.save(state, tmp)
    os.replace(tmp, path)
    for old in checkpoint_paths(run)[:-config.keep_checkpoints]:
        old.unlink()
    return path


def resume_config(run: Path, steps: int | None = None, **overrides) -> TrainConfig:
    """The config of the run in `run`, set to continue it (to `steps` total steps when given)."""
    config = TrainConfig.from_dict(load_checkpoint(run)["config"])
    config.out, config.resume = Path(run), Path(run)
    if steps is not None:
        config.steps = steps
    for k, v in overrides.items():
        setattr(config, k, v)
    return config


def load_checkpoint(run: Path) -> dict:
    paths = checkpoint_paths(run)
    if not paths:
        raise FileNotFoundError(f"{run}: no checkpoints to resume from (looked in {run / 'checkpoints'})")
    state = torch.load(paths[-1], map_location="cpu", weights_only=True)
    if state.get("format") != "open_liv-train":
        raise ValueError(f"{paths[-1]}: not an open-liv training checkpoint")
    return state


# ----------------------------------------------------------------------------------------------------
# Logging


class Logger:
    """metrics.jsonl and TensorBoard on rank 0."""

    def __init__(self, run: Path, enabled: bool):
        self.enabled = enabled
        self.tb = None
        if enabled:
            run.mkdir(parents=True, exist_ok=True)
            self.file = open(run / "metrics.jsonl", "a")
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(run / "tensorboard"))
            except ImportError:
                self.tb = None

    def log(self, step: int, metrics: dict[str, float]) -> None:
        if not self.enabled:
            return
        self.file.write(json.dumps({"step": step, **metrics}) + "\n")
        self.file.flush()
        if self.tb is not None:
            for k, v in metrics.items():
                self.tb.add_scalar(k, v, step)

    def close(self) -> None:
        if self.enabled:
            self.file.close()
            if self.tb is not None:
                self.tb.close()


@torch.no_grad()
def evaluate(model: LIVModel, batches: list[dict], config: TrainConfig, step: int) -> dict[str, float]:
    """The objective on fixed held-out batches, in eval mode (BatchNorm running statistics)."""
    was_training = model.training
    model.eval()
    totals: dict[str, float] = {}
    for batch in batches:
        for k, v in batch_loss(model, batch, config, step, distributed=False).metrics().items():
            totals[f"eval/{k}"] = totals.get(f"eval/{k}", 0.0) + v / len(batches)
    model.train(was_training)
    return totals


@torch.no_grad()
def reward_values(model: LIVModel, sampler: LIVSampler, episodes: int) -> list[dict]:
    """Per-frame S(frame, text) and S(frame, last frame) of the first held-out episodes."""
    was_training = model.training
    model.eval()
    out = []
    dataset = sampler.dataset
    for index in sampler.good[:episodes]:
        ep = dataset.episodes[index]
        frames = dataset.read_frames(index, range(ep.length))
        z = torch.cat([model.encode_image(frames[i:i + 64]) for i in range(0, len(frames), 64)])
        text = model.encode_text([ep.text])
        out.append({"episode": index, "text": ep.text, "value_text": model.similarity(z, text).tolist(),
                    "value_image": model.similarity(z, z[-1:]).tolist()})
    model.train(was_training)
    return out


def reward_metrics(model: LIVModel, sampler: LIVSampler) -> dict[str, float]:
    """The scalar reward-quality metrics of `liv eval-reward` on the held-out dataset."""
    from .metrics import evaluate_dataset

    was_training = model.training
    result = evaluate_dataset(model, sampler.dataset, progress=False)
    model.train(was_training)
    keys = ("voc_text", "voc_image", "goal_accuracy", "correct_minus_random", "success_auc")
    return {k: float(result[k]) for k in keys if k in result and math.isfinite(result[k])}  # no AUC without failures


# ----------------------------------------------------------------------------------------------------
# The loop


@dataclass
class TrainResult:
    run: Path
    step: int
    final: Path | None
    skipped_nonfinite: int = 0
    metrics: dict = field(default_factory=dict)
    out_of_time: bool = False
    """Stopped by --minutes before --steps."""
    seconds: float = 0.0
    """Training wall time in all (resumes included)."""


def _any_rank(flag: bool, d: Dist) -> bool:
    """True on every rank when it is true on one (ranks must stop at the same step)."""
    if d.world == 1:
        return flag
    t = torch.tensor([float(flag)])
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item())


def train(config: TrainConfig) -> TrainResult:
    """Train as `config` says (resuming `config.resume` when set); returns where things went."""
    d = setup_distributed()
    start_step, state = 0, None
    if config.resume is not None:
        state = load_checkpoint(config.resume)
        start_step = int(state["step"])
    config.validate()
    run = config.out
    if state is None and (checkpoint_paths(run) or (run / "final").exists()):
        raise FileExistsError(f"{run} already holds a run; continue it with --resume {run}, or pick another --out")
    device = torch.device(f"cuda:{d.local_rank}" if torch.cuda.is_available() else "cpu")
    model = build_model(config, device)
    if state is not None:
        model.clip.load_state_dict(state["model"])
    optimizer = build_optimizer(model, config)
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["rng"])
    sampler = build_sampler(config.data, config, model.image_size, d, config.seed)
    sampler.resume(start_step, config.batch_size)
    loader = torch.utils.data.DataLoader(sampler, batch_size=config.batch_size, num_workers=config.workers,
                                         persistent_workers=config.workers > 0)
    wrapped: nn.Module = model
    if d.world > 1:
        if config.sync_batchnorm:
            if device.type != "cuda":
                raise ValueError("--sync-batchnorm needs CUDA (PyTorch has no CPU SyncBatchNorm)")
            wrapped = nn.SyncBatchNorm.convert_sync_batchnorm(wrapped)
        wrapped = nn.parallel.DistributedDataParallel(wrapped, device_ids=[d.local_rank] if device.type == "cuda"
                                                      else None)
    eval_batches, curve_sampler = [], None
    if config.eval_data is not None and d.main:
        curve_sampler = build_sampler(config.eval_data, config, model.image_size, Dist(), config.seed + 1)
        stream = iter(curve_sampler)
        eval_batches = [torch.utils.data.default_collate([next(stream) for _ in range(config.batch_size)])
                        for _ in range(config.eval_batches)]

    if d.main:
        run.mkdir(parents=True, exist_ok=True)
        (run / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    logger = Logger(run, d.main)
    counters = dict(state["counters"]) if state is not None else {"nonfinite": 0}
    counters.setdefault("train_seconds", 0.0)
    budget = None if config.minutes is None else 60.0 * config.minutes
    seconds_before, loop_start = counters["train_seconds"], time.perf_counter()
    out_of_time = budget is not None and seconds_before >= budget  # a resumed run that had used its budget
    in_a_row = 0
    from tqdm.auto import tqdm

    bar = tqdm(total=config.steps, initial=start_step, desc="train", disable=not (d.main and config.progress),
               dynamic_ncols=True)
    step, last_metrics = start_step, {}
    window_start, window_samples = time.perf_counter(), 0
    batches = iter(loader)
    try:
        while step < config.steps and not out_of_time:
            batch = next(batches)
            terms = batch_loss(wrapped, batch, config, step)
            if not torch.isfinite(terms.total):
                counters["nonfinite"] += 1
                in_a_row += 1
                optimizer.zero_grad(set_to_none=True)
                if d.main:
                    bar.write(f"step {step}: non-finite loss ({terms.metrics()}); step skipped "
                              f"({counters['nonfinite']} so far)")
                if in_a_row >= config.max_nonfinite:
                    raise RuntimeError(f"{in_a_row} non-finite losses in a row at step {step}; stopping. "
                                       f"Try a lower --lr, --precision fp32, or check the data with liv data check")
                step += 1
                continue
            in_a_row = 0
            optimizer.zero_grad(set_to_none=True)
            terms.total.backward()
            optimizer.step()
            step += 1
            window_samples += len(batch["text"]) * d.world
            counters["train_seconds"] = seconds_before + time.perf_counter() - loop_start
            out_of_time = budget is not None and _any_rank(counters["train_seconds"] >= budget, d)
            last = step == config.steps or out_of_time
            if step % config.log_every == 0 or last:
                elapsed = time.perf_counter() - window_start
                last_metrics = {**terms.metrics(), "perf/samples_per_s": window_samples / max(elapsed, 1e-9),
                                "lr": optimizer.param_groups[0]["lr"], "nonfinite": counters["nonfinite"]}
                if config.temperature == "learnable":
                    last_metrics["temperature"] = float(1.0 / model.clip.logit_scale.detach().exp())
                logger.log(step, last_metrics)
                window_start, window_samples = time.perf_counter(), 0
            if d.main:
                bar.update(1)
                bar.set_postfix(loss=f"{terms.total.item():.3f}",
                                sps=f"{last_metrics.get('perf/samples_per_s', 0):.1f}", refresh=False)
            if eval_batches and (step % config.eval_every == 0 or last):
                logger.log(step, evaluate(model, eval_batches, config, step))
                curves = reward_values(model, curve_sampler, config.curve_episodes)
                (run / "curves").mkdir(exist_ok=True)
                (run / "curves" / f"step_{step:08d}.json").write_text(json.dumps(curves) + "\n")
                if config.eval_metrics:
                    scores = reward_metrics(model, curve_sampler)
                    logger.log(step, {f"eval/{k}": v for k, v in scores.items()})
                    score = scores.get(config.best_metric)
                    if score is not None and math.isfinite(score) and score > counters.get("best", -math.inf):
                        counters["best"], counters["best_step"] = score, step
                        model.save_pretrained(run / "best")
                        (run / "best" / "eval.json").write_text(json.dumps({"step": step, **scores}) + "\n")
            if d.main and (step % config.checkpoint_every == 0 or last):
                save_checkpoint(run, model, optimizer, config, step, counters)
            if out_of_time:
                if d.main:
                    bar.write(f"time budget of {config.minutes:g} min reached at step {step} of {config.steps}")
                break
    finally:
        bar.close()
        logger.close()
    final = None
    if d.main:
        final = model.save_pretrained(run / "final")
    if d.world > 1:
        dist.barrier()
    return TrainResult(run, step, final, counters["nonfinite"], last_metrics, out_of_time,
                       counters["train_seconds"])
