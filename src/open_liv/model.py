"""The LIV model: an open_clip CLIP with LIV's preprocessing, similarity and value; save and load.

One file to read top to bottom: the architecture registry, preprocessing (the original
`LIV.forward` on tensors), the `LIVModel` module and `create_model`.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import json
import logging
import os
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

import open_clip
import torch
import torch.nn.functional as F
from open_clip.model import CLIP
from open_clip.tokenizer import SimpleTokenizer
from torch import nn

from . import backends, weights
from .backends import fold_batchnorm  # noqa: F401  (public here since the first release)
from .cpu import cpu_isa, native_bf16_cpu  # noqa: F401  (public here, with fast_dtype)
from .transforms import preprocess_frames

DEFAULT_GAMMA = 0.98
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"
FORMAT_NAME = "open_liv"
FORMAT_VERSION = 1

log = logging.getLogger(__name__)


@functools.lru_cache(maxsize=None)
def clip_tokenizer(context_length: int = 77) -> SimpleTokenizer:
    """open_clip's CLIP tokenizer for `context_length`, made once per length: building one reads its
    vocabulary anew (~0.1 s), which a check per goal text would pay thousands of times."""
    return SimpleTokenizer(context_length=context_length)


def check_text_length(text: str, context_length: int = 77, *, strict: bool = False, tokenizer=None) -> None:
    """Warn (`strict`: raise a ValueError) when `text` has more CLIP tokens than `context_length`, start
    and end included: the model reads only that many and cuts the rest. The message names the text
    (shortened) and the limit. The one check of every text a model encodes (`LIVModel.check_text`),
    and of a goal text checked where no model is loaded (a Ray driver)."""
    count = len((tokenizer or clip_tokenizer(context_length)).encode(text)) + 2
    if count <= context_length:
        return
    shown = text if len(text) <= 80 else text[:77] + "..."
    message = (f"text {shown!r} has {count} tokens; the model reads only the first {context_length} (start and end "
               f"tokens included), so the rest is cut")
    if strict:
        raise ValueError(message + " (shorten it, or drop --strict-text / strict_text to allow cutting)")
    log.warning("%s", message)


_TINY_TEXT = {"context_length": 77, "vocab_size": 49408, "width": 256, "heads": 4, "layers": 2}

# Architectures by name. RN50 and ViT-B-32 are OpenAI's (QuickGELU) so released LIV and OpenAI CLIP
# weights load; the tiny ones are for CPU training from scratch. Both tiny models take 112 px frames:
# the MetaWorld suite renders at 112 px (no resampling blur), and it costs 1.3x less than 128 px.
_ARCHITECTURES: dict[str, dict[str, Any]] = {
    "RN50": {"open_clip_name": "RN50-quickgelu"},
    "ViT-B-32": {"open_clip_name": "ViT-B-32-quickgelu"},
    "tiny-rn": {
        "embed_dim": 256,
        "quick_gelu": True,
        "vision_cfg": {"image_size": 112, "layers": [1, 1, 1, 1], "width": 32, "patch_size": None},
        "text_cfg": _TINY_TEXT,
    },
    "tiny-vit": {
        "embed_dim": 256,
        "quick_gelu": True,
        "vision_cfg": {"image_size": 112, "layers": 4, "width": 256, "patch_size": 16, "head_width": 64},
        "text_cfg": _TINY_TEXT,
    },
}


def list_models() -> list[str]:
    """Names accepted by `create_model` (any other open_clip CLIP config name works too)."""
    return list(_ARCHITECTURES)


def architecture_config(arch: str) -> dict[str, Any]:
    """The open_clip CLIP config (embed_dim, quick_gelu, vision_cfg, text_cfg) of an architecture."""
    if arch in _ARCHITECTURES:
        entry = _ARCHITECTURES[arch]
        name = entry.get("open_clip_name")
        cfg = copy.deepcopy(open_clip.get_model_config(name) if name else entry)
    elif arch in open_clip.list_models():
        cfg = copy.deepcopy(open_clip.get_model_config(arch))
    else:
        raise ValueError(f"unknown architecture {arch!r}; known: {', '.join(list_models())} "
                         f"(or any open_clip CLIP config name)")
    if "custom_text" in cfg or "hf_model_name" in cfg.get("text_cfg", {}) or "timm_model_name" in cfg.get(
            "vision_cfg", {}):
        raise ValueError(f"architecture {arch!r} is not an OpenAI-style CLIP (custom/HF/timm towers are "
                         f"not supported)")
    cfg.pop("open_clip_name", None)
    return cfg


@dataclass
class ModelConfig:
    """Everything needed to rebuild a model: written to config.json by `save_pretrained`."""

    arch: str
    open_clip: dict[str, Any] = field(default_factory=dict)
    gamma: float = DEFAULT_GAMMA

    @classmethod
    def from_arch(cls, arch: str, gamma: float = DEFAULT_GAMMA, image_size: int | None = None) -> "ModelConfig":
        """The architecture's config; `image_size` replaces its input size (a ResNet's attention pool
        and a ViT's position table are sized from it, so weights of another size do not load)."""
        cfg = architecture_config(arch)
        if image_size is not None:
            if image_size < 32 or image_size % 16:
                raise ValueError(f"image_size must be a multiple of 16 and at least 32; got {image_size}")
            cfg["vision_cfg"]["image_size"] = image_size
        return cls(arch=arch, open_clip=cfg, gamma=gamma)

    @property
    def image_size(self) -> int:
        size = self.open_clip["vision_cfg"].get("image_size", 224)
        return int(size if isinstance(size, int) else size[0])

    @property
    def embed_dim(self) -> int:
        return int(self.open_clip["embed_dim"])

    @property
    def context_length(self) -> int:
        return int(self.open_clip["text_cfg"].get("context_length", 77))


# ----------------------------------------------------------------------------------------------------
# Numerics


def fast_dtype(device: torch.device) -> torch.dtype | None:
    """The autocast dtype that is fast and safe on `device`, or None for plain fp32.

    On a CPU, bf16 only where it runs natively: elsewhere (AVX2) it is emulated, slower than fp32.
    """
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    if device.type == "cpu":
        return torch.bfloat16 if native_bf16_cpu() else None
    return None


def numerics_path(device: torch.device, dtype: torch.dtype | None) -> str:
    """How a timing or a result was computed, e.g. "AMX-BF16 bf16" or "AVX2 fp32" (the CPU's ISA as
    `cpu_isa` sees it, then the tower dtype); on a GPU, its name."""
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_isa()
    return f"{where} {'bf16' if dtype == torch.bfloat16 else 'fp32'}"


PRECISIONS = ("auto", "bf16", "fp32")

# what forced bf16 costs where the CPU has no bf16 instructions (benchmarks/RESULTS.md, "bf16 without
# native bf16")
EMULATED_BF16 = ("precision bf16 on this CPU ({isa}: no native bf16) is emulated: {cost}; --precision auto "
                 "(or fp32) runs fp32 here")
EMULATED_BF16_COST = ("about 5x slower than fp32 (image encoding on the AVX2 kernels: tiny-rn 54 vs 284 frames/s, "
                      "RN50 2.1 vs 11.6), with the same rounding error as on a bf16 CPU")
_said: set[str] = set()
_said_lock = threading.Lock()


def say_once(level: int, message: str) -> None:
    """Log `message` once per process: which numerics and engine a run resolved, what a forced choice costs."""
    with _said_lock:  # RewardModel encodes from a thread of its own while the caller's thread may too
        if message in _said:
            return
        _said.add(message)
    log.log(level, "%s", message)


# ----------------------------------------------------------------------------------------------------
# The model


class LIVModel(nn.Module):
    """An open_clip CLIP used as LIV: image/text embeddings whose cosine similarity is a value.

    `precision` selects the tower numerics: "auto" (bf16 autocast + channels_last where the device
    runs bf16 fast, else fp32), "bf16" or "fp32" (the original's eager path). `backend` selects who
    runs them outside training and autograd (`open_liv.backends`): "auto", "torch", "compile" or
    "openvino". Outputs are always fp32.
    """

    def __init__(self, config: ModelConfig, precision: str = "auto", backend: str = "auto"):
        super().__init__()
        self.config = config
        self.clip = CLIP(**config.open_clip)
        self.tokenizer = clip_tokenizer(config.context_length)
        self._precision = "fp32"
        self._engine: tuple[tuple, Any] | None = None
        self.precision = precision
        self.backend = backend
        self.strict_text = False
        """Raise on a text longer than the context instead of warning once and cutting it."""
        self._warned_texts: set[str] = set()

    # --- properties -----------------------------------------------------------------------------
    @property
    def image_size(self) -> int:
        return self.config.image_size

    @property
    def embed_dim(self) -> int:
        return self.config.embed_dim

    @property
    def gamma(self) -> float:
        return self.config.gamma

    @property
    def device(self) -> torch.device:
        return self.clip.logit_scale.device

    @property
    def precision(self) -> str:
        return self._precision

    @precision.setter
    def precision(self, value: str) -> None:
        if value not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}; got {value!r}")
        self._precision = value
        self._apply_memory_format()

    @property
    def backend(self) -> str:
        return self._backend

    @backend.setter
    def backend(self, value: str) -> None:
        if value not in backends.BACKENDS:
            raise ValueError(f"backend must be one of {backends.BACKENDS}; got {value!r}")
        self._backend = value

    def resolved_backend(self) -> str:
        """The backend that runs inference here ("auto" resolved for this device and install)."""
        return backends.resolve_backend(self._backend, self.device)

    def autocast_dtype(self) -> torch.dtype | None:
        """The dtype the towers run in under autocast (None: fp32)."""
        if self._precision == "fp32":
            return None
        if self._precision == "bf16":
            if self.device.type == "cpu" and not native_bf16_cpu() and self.resolved_backend() == "torch":
                # (openvino and compile run fp32 there, and say so when their engine is built)
                say_once(logging.WARNING, EMULATED_BF16.format(isa=cpu_isa(), cost=EMULATED_BF16_COST))
            return torch.bfloat16
        return fast_dtype(self.device)

    def autocast(self) -> contextlib.AbstractContextManager:
        """Autocast context for the towers (a no-op for fp32)."""
        dtype = self.autocast_dtype()
        if dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=dtype)

    def tower_context(self) -> contextlib.ExitStack:
        """Autocast, and on CPU under autograd the math attention kernel: the CPU flash-attention
        backward costs ~70 ms per call on the tiny towers (a training step is 1.2x faster without it)."""
        stack = contextlib.ExitStack()
        stack.enter_context(self.autocast())
        if self.device.type == "cpu" and torch.is_grad_enabled():
            from torch.nn.attention import SDPBackend, sdpa_kernel

            stack.enter_context(sdpa_kernel([SDPBackend.MATH]))
        return stack

    def uses_channels_last(self) -> bool:
        """A conv tower runs channels_last in bf16, and in fp32 on a CPU too (oneDNN's fp32 convolutions:
        training steps 1.2-1.3x faster on AVX2 and AVX-512, benchmarks/RESULTS.md)."""
        return hasattr(self.clip.visual, "layer1") and (self.autocast_dtype() is not None or self.device.type == "cpu")

    def _apply_memory_format(self) -> None:
        fmt = torch.channels_last if self.uses_channels_last() else torch.contiguous_format
        self.clip.visual.to(memory_format=fmt)

    # --- encoding -------------------------------------------------------------------------------
    def preprocess(self, frames: Any) -> torch.Tensor:
        """Frames (any accepted layout) to normalised (B,3,S,S) float tensors on the model's device."""
        return preprocess_frames(frames, self.image_size, self.device)

    def tokenize(self, texts: str | Sequence[str]) -> torch.Tensor:
        """CLIP BPE token ids (B, context_length); works offline."""
        if isinstance(texts, str):
            texts = [texts]
        texts = list(texts)
        if not texts:
            raise ValueError("no texts given (empty list)")
        for i, text in enumerate(texts):
            if not isinstance(text, str):
                raise TypeError(f"text {i} is {type(text).__name__}, not a string")
            if not text.strip():
                raise ValueError(f"text {i} is empty; every goal needs words")
            self.check_text(text)
        return self.tokenizer(texts)

    def check_text(self, text: str) -> None:
        """CLIP reads at most `context_length` tokens (start and end included); the rest is cut: said once
        per text (`check_text_length`), or refused with `strict_text`."""
        if text not in self._warned_texts:
            check_text_length(text, self.config.context_length, strict=self.strict_text, tokenizer=self.tokenizer)
            self._warned_texts.add(text)

    def encode_image(self, frames: Any, *, preprocess: bool = True) -> torch.Tensor:
        """(B,D) float32 image embeddings, not normalised.

        With `preprocess=False`, `frames` must already be normalised (B,3,S,S) float tensors.
        """
        x = self.preprocess(frames) if preprocess else frames.to(self.device)
        engine = self.inference_engine()
        if engine is not None:
            return engine.encode_image(x)
        if self.uses_channels_last():
            x = x.contiguous(memory_format=torch.channels_last)
        with self.tower_context():
            return self.clip.encode_image(x).float()

    def inference_engine(self):
        """Outside training and autograd, the backend's engine for the current weights (None inside).

        Rebuilt whenever a weight changes (an optimiser step or a load bumps the tensor versions), the
        precision, the backend or the device changes.
        """
        if self.training or torch.is_grad_enabled():
            return None
        backend = self.resolved_backend()
        key = (self._backend, backend, self.autocast_dtype(), self.device, backends.weights_version(self))
        if self._engine is None or self._engine[0] != key:
            self._engine = None  # free the old engine's copy first
            try:
                engine = backends.ENGINES[backend](self)
            except Exception as e:
                if self._backend != "auto" or backend == "torch":
                    raise
                # "auto" never fails where the eager path works: say why, and run eager
                log.warning("the %s backend failed to build for %s (%s: %s); running the torch backend instead",
                            backend, self.config.arch, type(e).__name__, e)
                engine = backends.ENGINES["torch"](self)
            self._engine = (key, engine)
            say_once(logging.INFO, f"inference: {engine.name} backend, {numerics_path(self.device, engine.dtype)}")
            if self._precision == "bf16" and engine.dtype is None:  # a forced bf16 the engine cannot run: said
                say_once(logging.WARNING, f"--precision bf16: the {engine.name} backend runs fp32 on this CPU "
                                          f"({cpu_isa()}: no native bf16), so results are fp32's; --backend torch "
                                          f"emulates bf16 (slowly)")
        return self._engine[1]

    def encode_text(self, texts: str | Sequence[str] | torch.Tensor) -> torch.Tensor:
        """(B,D) float32 text embeddings, not normalised; `texts` are strings or token ids."""
        tokens = texts if isinstance(texts, torch.Tensor) else self.tokenize(texts)
        engine = self.inference_engine()
        if engine is not None:
            return engine.encode_text(tokens.to(self.device))
        with self.tower_context():
            z = self.clip.encode_text(tokens.to(self.device))
        return z.float()

    def forward(self, frames: Any = None, texts: Any = None) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """(image embeddings, text embeddings); either may be None. One call for DDP."""
        z_image = None if frames is None else self.encode_image(frames)
        z_text = None if texts is None else self.encode_text(texts)
        return z_image, z_text

    @staticmethod
    def similarity(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Cosine similarity S over the last dimension, broadcasting over rows (computed in fp32)."""
        return F.cosine_similarity(a.float(), b.float(), dim=-1)

    def value(self, a: torch.Tensor, b: torch.Tensor, gamma: float | None = None) -> torch.Tensor:
        """The LIV value V = S / (1 - gamma)."""
        gamma = self.gamma if gamma is None else gamma
        return self.similarity(a, b) / (1.0 - gamma)

    # --- persistence ----------------------------------------------------------------------------
    def save_pretrained(self, directory: str | os.PathLike) -> Path:
        """Write `config.json` + `model.safetensors` (atomically) to `directory`."""
        from safetensors.torch import save_file

        from .jobs import atomic_path, atomic_write_json

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().to("cpu").contiguous() for k, v in self.clip.state_dict().items()}
        config = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, **asdict(self.config)}
        with atomic_path(directory / WEIGHTS_NAME) as weights_tmp:
            save_file(state, str(weights_tmp), metadata={"format": "pt", "open_liv_arch": self.config.arch})
        atomic_write_json(directory / CONFIG_NAME, config)
        return directory


def is_model_directory(path: str | os.PathLike) -> bool:
    """True when `path` is a directory written by `save_pretrained`."""
    p = Path(path)
    return p.is_dir() and (p / CONFIG_NAME).is_file()


def _read_model_config(directory: Path) -> ModelConfig:
    try:
        raw = json.loads((directory / CONFIG_NAME).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{directory / CONFIG_NAME}: not valid JSON ({e})") from e
    if raw.get("format") == "open_liv-run":
        raise ValueError(f"{directory} is a `liv train` run folder, not a model: pass {directory / 'final'} (or "
                         f"best/, or one of its checkpoints/step_*.pt as weights)")
    if raw.get("format") != FORMAT_NAME:
        raise ValueError(f"{directory / CONFIG_NAME}: not an open-liv model config (format={raw.get('format')!r})")
    if raw.get("format_version", 0) > FORMAT_VERSION:
        raise ValueError(f"{directory / CONFIG_NAME}: written by a newer open-liv (format_version "
                         f"{raw['format_version']} > {FORMAT_VERSION})")
    path = directory / CONFIG_NAME
    arch, block, gamma = raw.get("arch"), raw.get("open_clip"), raw.get("gamma", DEFAULT_GAMMA)
    if (not isinstance(arch, str) or not isinstance(block, dict)
            or not {"embed_dim", "vision_cfg", "text_cfg"} <= set(block)):
        raise ValueError(f"{path}: needs `arch` and an `open_clip` block with embed_dim, vision_cfg and text_cfg "
                         f"(written by save_pretrained / `liv convert`); this one has {sorted(raw)}")
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or not 0.0 <= gamma < 1.0:
        raise ValueError(f"{path}: gamma must be a number in [0, 1) (the value is S / (1 - gamma)); got {gamma!r}")
    if arch in list_models() and _shape_of(block) != _shape_of(ModelConfig.from_arch(arch).open_clip):
        matches = [a for a in list_models() if _shape_of(ModelConfig.from_arch(a).open_clip) == _shape_of(block)]
        raise ValueError(f"{path}: says arch {arch!r}, but its open_clip block is not {arch}'s"
                         + (f" (it is {matches[0]}'s)" if matches else "") + "; the name is what records and "
                         f"metadata report, so fix `arch` in {path} (or save the model again with save_pretrained)")
    return ModelConfig(arch=arch, open_clip=block, gamma=float(gamma))


def _shape_of(block: dict) -> str:
    """An open_clip block without its input size (an architecture may be built at another size)."""
    block = json.loads(json.dumps(block))
    block.get("vision_cfg", {}).pop("image_size", None)
    return json.dumps(block, sort_keys=True)


def expected_shapes(config: ModelConfig) -> dict[str, torch.Size]:
    """Parameter and buffer shapes of an architecture, computed without allocating memory."""
    with torch.device("meta"):
        clip = CLIP(**config.open_clip)
    return {k: v.shape for k, v in clip.state_dict().items()}


def guess_architecture(state) -> str | None:
    """The registered architecture whose keys and shapes match `state` exactly, if any."""
    for arch in list_models():
        shapes = expected_shapes(ModelConfig.from_arch(arch))
        if set(shapes) == set(state) and all(tuple(state[k].shape) == tuple(s) for k, s in shapes.items()):
            return arch
    return None


def create_model(
    name_or_path: str | os.PathLike,
    pretrained: str | os.PathLike | None = None,
    *,
    precision: str = "auto",
    device: str | torch.device | None = None,
    allow_torchscript: bool = False,
    gamma: float = DEFAULT_GAMMA,
    backend: str = "auto",
    image_size: int | None = None,
) -> LIVModel:
    """Build a model by architecture name, or load a `save_pretrained` directory.

    `pretrained` loads weights into an architecture: a released LIV `model.pt`, a LIV training
    snapshot, an OpenAI CLIP file, an open_clip state dict or a safetensors file; or a tag
    (`"liv"`, `"openai"`) fetched into the cache. TorchScript files need `allow_torchscript=True`.
    `backend` picks the inference engine (see `LIVModel`); `image_size` builds an architecture at another
    input size (not with a model directory, whose size is its own). The model is returned in eval mode.
    """
    if is_model_directory(name_or_path):
        if image_size is not None:
            raise ValueError(f"{name_or_path} is a model directory with its own input size; it cannot take "
                             f"image_size={image_size}")
        if pretrained is not None:
            raise ValueError(f"{name_or_path} is a model directory; it cannot take pretrained={pretrained!r}")
        directory = Path(name_or_path)
        config = _read_model_config(directory)
        model = LIVModel(config, precision="fp32")
        state = weights.read_model_directory_weights(directory / WEIGHTS_NAME)
    else:
        if Path(name_or_path).exists():
            raise ValueError(f"{name_or_path} exists but is not a model directory (no {CONFIG_NAME}); "
                             f"to load a weights file pass it as --pretrained {name_or_path} with --model ARCH "
                             f"(Python: create_model(ARCH, pretrained={str(name_or_path)!r}))")
        arch = str(name_or_path)
        config = ModelConfig.from_arch(arch, gamma=gamma, image_size=image_size)
        model = LIVModel(config, precision="fp32")
        if pretrained is None:
            state = None
        else:
            path = weights.resolve_pretrained(arch, pretrained)
            state = weights.read_state_dict(path, allow_torchscript=allow_torchscript)
    if state is not None:
        weights.load_strict(model.clip, state, target=config.arch, source=str(pretrained or name_or_path),
                            guess_architecture=guess_architecture)
    if device is not None:
        model.to(device)
    model.precision = precision
    model.backend = backend
    return model.eval()
