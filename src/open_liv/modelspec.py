"""What model a job uses: `ModelSpec` names it (picklable, so worker processes build their own copy),
and `model_fingerprint` says which weights and numerics a loaded model runs, for the records that
must refuse a rerun with another model (plan folders, relabel parts, embedding caches, BC runs)."""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Optional

RANDOM_INIT_SEED = 0
"""The seed of an architecture's random weights when no weights are given: the same baseline every time."""


@dataclass
class ModelSpec:
    """The model: an architecture at random init, the same with a weights file, or a model directory."""

    model: Optional[str] = None
    """A model directory (`liv train`'s RUN/final, `liv convert`'s output), or an architecture name (see
    `liv models`) with --pretrained weights; an architecture alone is random weights (a baseline: its
    values mean nothing)."""
    pretrained: Optional[str] = None
    """Weights for the architecture: a released LIV model.pt, an OpenAI CLIP / open_clip file, a
    `liv train` checkpoint (RUN/checkpoints/step_*.pt), or the tags liv / openai."""
    allow_torchscript: bool = False
    """Allow TorchScript --pretrained files (OpenAI's CLIP downloads); unpickling them runs code."""
    precision: Literal["auto", "bf16", "fp32"] = "auto"
    """Tower numerics: auto (bf16 + channels_last where this machine runs it fast), bf16, fp32."""
    backend: Literal["auto", "torch", "compile", "openvino"] = "auto"
    """Who runs inference: auto (OpenVINO on a CPU where it is installed, else torch; $OPEN_LIV_BACKEND
    pins it), torch (eager), compile (torch.compile, compiled per batch size on first use), openvino."""
    strict_text: bool = False
    """Refuse texts longer than the 77-token context instead of warning and cutting them."""

    def load(self, seed: int | None = None):
        """The LIVModel this spec names (`create_model` with its settings). An architecture without weights
        is said to be random, and built from `seed` (default RANDOM_INIT_SEED: the same random model every
        time) without touching the caller's random stream; `seed=-1` draws from the caller's stream."""
        import logging

        import torch

        from .model import create_model

        self.check()
        assert self.model is not None  # (checked: for the type checker)
        seed = RANDOM_INIT_SEED if seed is None else seed
        with contextlib.ExitStack() as scope:
            if seed >= 0:  # random init runs on the CPU: its generator only, the caller's CUDA state untouched
                scope.enter_context(torch.random.fork_rng(devices=[]))
                torch.default_generator.manual_seed(seed)
            model = create_model(self.model, pretrained=self.pretrained, allow_torchscript=self.allow_torchscript,
                                 precision=self.precision, backend=self.backend)
        model.strict_text = self.strict_text
        if self.random_init():
            logging.getLogger("open_liv").warning(
                "model %s: random weights (%s; no --pretrained), so its values are meaningless: a baseline "
                "only", self.model, f"seed {seed}" if seed >= 0 else "the run's seed")
        return model

    def check(self) -> None:
        """A SettingError unless a model is named (before a command claims its folder or reads anything)."""
        from .jobs import SettingError

        if self.model is None or not str(self.model).strip():
            raise SettingError("give the model: {} DIR (a trained model: RUN/final, `liv convert`'s output), or {} "
                               "ARCH {} WEIGHTS; {} ARCH alone scores with random weights (a baseline)", "model",
                               "model", "pretrained", "model")

    def name(self) -> str:
        """The model as the user named it: its directory or file, or the architecture (with its weights)."""
        return "no model" if self.model is None else self.model + (f" with {self.pretrained}" if self.pretrained
                                                                    else "")

    def describe(self) -> str:
        """What the model is, in words: its directory or file, or the architecture with random weights."""
        if self.random_init():
            return f"{self.model}, random weights (seed {RANDOM_INIT_SEED}): values are meaningless"
        return self.name()

    def fingerprint(self, model=None) -> dict[str, Any]:
        """`model_fingerprint` of the model this spec loads (pass `model` when it is loaded already)."""
        return model_fingerprint(self.load() if model is None else model)

    def random_init(self) -> bool:
        """An architecture name without weights (not a model directory or file)."""
        return self.model is not None and not Path(self.model).exists() and not self.pretrained

    def resolved(self) -> "ModelSpec":
        """The same spec with a model directory or file named by its absolute path (valid from any folder)."""
        if self.model is not None and Path(self.model).exists():
            return dataclasses.replace(self, model=str(Path(self.model).resolve()))
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, record: dict[str, Any]) -> "ModelSpec":
        """A spec from `to_dict` (a run's record); missing keys take their defaults, unknown ones are refused."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(record) - names)
        if unknown:
            raise ValueError(f"a model spec has no setting {', '.join(unknown)} (it has {', '.join(sorted(names))})")
        return cls(**record)


def model_fingerprint(model) -> dict[str, Any]:
    """Which model a result came from: architecture, a hash of its weights, input size, the requested
    precision, the autocast dtype it runs (None: fp32), the resolved backend and the device. Backends and
    precisions differ in the 3rd decimal, so they are part of the identity."""
    from .backends import weights_hash

    dtype = model.autocast_dtype()
    return {"arch": model.config.arch, "weights": weights_hash(model), "image_size": model.image_size,
            "precision": model.precision, "autocast": None if dtype is None else str(dtype),
            "backend": model.resolved_backend(), "device": model.device.type}
