"""`liv train`'s configuration: a documented dataclass of every setting, and the named presets."""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

from ..jobs import SettingError

Objective = Literal["liv", "clip", "vip", "tcn+clip", "liv+vipl"]
# (clip_weight, vision_weight, lang_weight) of the LIV family; DESIGN.md "LIV".
OBJECTIVE_WEIGHTS = {"liv": (1.0, 1.0, 0.0), "clip": (1.0, 0.0, 0.0), "vip": (0.0, 1.0, 0.0),
                     "liv+vipl": (1.0, 1.0, 1.0)}
MAX_IMAGE_SIZE = 1024
"""The largest --image-size: over 2x the largest input of any released CLIP (448 px, RN50x64). A sample is
5+ frames, so batch 32 at 1024 px is about 0.5 GB of uint8 frames and some 20x a 224-px model's activations
per step; a larger size is a typo (10000 px would need hundreds of GB) rather than a setting to try."""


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
    """Initial weights: none (random), a released LIV model.pt / OpenAI CLIP file / open_clip file, a
    model directory, a `liv train` checkpoint (RUN/checkpoints/step_*.pt), or the tags liv (released LIV
    RN50) / openai. Presets: finetune starts from liv, pretrain from openai."""
    image_size: Optional[int] = None
    """Input size of a model built from --arch (default the architecture's: 112 for the tiny ones); frames
    are resized to it. Only with --init none: weights carry their own size."""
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
    """Whole episodes (start 0, goal last frame) or sub-clips (the EPIC rule); auto as the original:
    sub-clips for EPIC-KITCHENS, whole episodes for every other format."""
    text_alpha: float = 0.95
    """Sub-clips draw the text frame from the last (1 - text_alpha) of the episode."""
    vip_pairs: int = 1
    """Consecutive transitions per sample in the VIP terms: frames t, t+1, ..., t+vip_pairs of the
    sub-clip are encoded once and every consecutive pair is a transition (1: the paper's one per sample)."""
    progress_weight: float = 0.0
    """Add progress_weight x the progress term (departs from the paper): over the batch's task texts, the
    value's rise from the sample's start frame to its text frame must be largest under its own text
    (InfoNCE over texts, temperature progress_temperature). It is what tells drawer-open from drawer-close."""
    progress_temperature: float = 0.1
    """The progress term's temperature on cosine differences."""
    tcn_alpha: float = 0.5
    """tcn+clip mix."""
    tcn_weight: float = 0.0
    """Add tcn_weight x TCN (R3M's time-contrastive loss, 3 negatives) to a LIV-family objective; the
    sampler then also draws the three sorted frames TCN needs."""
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
    frame_offset: int = 0
    """EPIC-KITCHENS only: 1 reads every frame one index late, as the original release did."""
    strict_text: bool = False
    """Refuse captions longer than the 77-token context instead of warning once and cutting them."""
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

    def uses_tcn(self) -> bool:
        """The objective has a TCN term (so samples carry the TCN triplet)."""
        return self.objective == "tcn+clip" or self.tcn_weight > 0

    def weights(self) -> tuple[float, float, float]:
        base = OBJECTIVE_WEIGHTS.get(self.objective, (0.0, 0.0, 0.0))
        return tuple(b if o is None else o for b, o in zip(base, (self.clip_weight, self.vision_weight,
                                                                   self.lang_weight)))

    def validate(self) -> None:
        if self.data is None:
            raise SettingError("{} is required (or {} RUN)", "data", "resume")
        if self.objective not in OBJECTIVE_WEIGHTS and self.objective != "tcn+clip":
            raise ValueError(f"unknown objective {self.objective!r}; one of {', '.join(OBJECTIVE_WEIGHTS)}, tcn+clip")
        if self.objective != "tcn+clip" and not any(self.weights()):
            raise ValueError("all objective weights are 0: nothing to train")
        for name in ("batch_size", "steps", "eval_every", "checkpoint_every", "log_every", "keep_checkpoints"):
            if getattr(self, name) < 1:
                raise SettingError("{} must be >= 1", name)
        hints = typing.get_type_hints(TrainConfig)
        for f in dataclasses.fields(self):  # every float setting: nan or inf would surface steps later as a loss
            value = getattr(self, f.name)
            if hints[f.name] in (float, Optional[float]) and value is not None and not math.isfinite(value):
                raise SettingError("{} must be a finite number; got " + str(value), f.name)
        used = {"temperature_value": self.temperature != "none", "progress_temperature": bool(self.progress_weight)}
        for name, strict in (("lr", True), ("temperature_value", True), ("progress_temperature", True),
                             ("minutes", True), ("weight_decay", False), ("clip_weight", False),
                             ("vision_weight", False), ("lang_weight", False), ("tcn_weight", False),
                             ("progress_weight", False)):  # a weight below 0 would maximise its loss
            if not used.get(name, True):
                continue  # a setting its run does not use (an old run's record may hold anything there)
            value = getattr(self, name)
            if value is not None and (value <= 0 if strict else value < 0):
                raise SettingError("{} must be " + (">" if strict else ">=") + " 0; got " + str(value), name)
        for name in ("text_alpha", "tcn_alpha"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise SettingError("{} must lie in [0, 1]; got " + str(getattr(self, name)), name)
        if not 0.0 <= self.gamma < 1.0:
            raise SettingError("{} must lie in [0, 1); got " + str(self.gamma), "gamma")
        if self.tcn_weight and self.objective == "tcn+clip":
            raise SettingError("{} adds TCN to a LIV-family objective; tcn+clip mixes it with {}", "tcn_weight",
                               "tcn_alpha")
        if self.image_size is not None:
            if self.image_size < 32 or self.image_size % 16:  # the towers' downsampling (the model's own rule)
                raise SettingError("{} must be a multiple of 16 and at least 32; got " + str(self.image_size),
                                   "image_size")
            if self.image_size > MAX_IMAGE_SIZE:
                raise SettingError("{} must be at most " + f"{MAX_IMAGE_SIZE} (got {self.image_size}): over twice the "
                                   "largest released CLIP input (448), and memory grows with its square; frames are "
                                   "resized to it, so a smaller size loses little", "image_size")
        if self.image_size is not None and self.init != "none":
            raise SettingError("{} builds a model from --arch at another input size; --init " + str(self.init)
                               + " brings weights of their own size (leave {} out)", "image_size", "image_size")
        if self.vip_pairs < 1:
            raise SettingError("{} must be >= 1; got " + str(self.vip_pairs), "vip_pairs")
        if self.vip_pairs > 1 and not self.weights()[1] and not self.weights()[2]:
            raise SettingError("{} sets the VIP term's transitions per sample; objective " + self.objective
                               + " has no VIP term", "vip_pairs")
        if self.progress_weight and self.objective == "tcn+clip":
            raise SettingError("{} adds to a LIV-family objective, not tcn+clip", "progress_weight")

    def to_dict(self) -> dict:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        names = {f.name: f for f in dataclasses.fields(cls)}
        kwargs = {k: (Path(v) if v is not None and k in ("data", "out", "eval_data", "resume") else v)
                  for k, v in d.items() if k in names}
        return cls(**kwargs)


RESUMABLE = ("steps", "minutes", "workers", "progress", "eval_every", "log_every", "checkpoint_every",
             "keep_checkpoints")
"""The settings a resumed run may change; every other one is the run's own (`jobs.resume_with`)."""

PRESETS: dict[str, TrainConfig] = {
    # The paper's fine-tuning: LIV (1, 1, 0), batch 64, 10k steps, lr 1e-5, RN50.
    # Starts from the released LIV model, as the original's default config does.
    "finetune": TrainConfig(arch="RN50", init="liv", objective="liv", batch_size=64, steps=10_000, lr=1e-5,
                            augment="rctraj"),
    # The paper's pre-training: LIV + VIP-L (1, 1, 1) with 3 negatives, batch 512, 200k steps, from
    # OpenAI's CLIP.
    "pretrain": TrainConfig(arch="RN50", init="openai", objective="liv+vipl", num_negatives=3, batch_size=512,
                            steps=200_000, lr=1e-5, augment="rctraj"),
    # The reward study's choice for a CPU from random init (benchmarks/RESULTS.md, "The decision"): LIV
    # (1, 1, 0) on sub-clips, lr 1e-4, batch 32, about 600 steps in 10 minutes. Its value follows the
    # instruction: under another task's words it does not rise.
    "cpu-small": TrainConfig(arch="tiny-rn", objective="liv", sampling="subclip", batch_size=32, steps=600,
                             lr=1e-4, checkpoint_every=200, eval_every=100),
    # cpu-small until that decision (FINDINGS.md's best recipe): + VIP-L 1 with 3 negatives, InfoNCE at
    # temperature 0.1. Higher text VOC, but its value rises along an episode under any instruction.
    "cpu-small-vipl": TrainConfig(arch="tiny-rn", objective="liv+vipl", num_negatives=3, temperature="fixed",
                                  temperature_value=0.1, sampling="subclip", batch_size=32, steps=600, lr=1e-4,
                                  checkpoint_every=200, eval_every=100),
}
