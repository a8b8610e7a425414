"""Inference backends for the two towers: eager torch, torch.compile (inductor, frozen weights), OpenVINO.

A backend only runs outside training and autograd; training always runs the open_clip modules
themselves. Each engine is built from the model's current weights and thrown away when a weight
changes (`weights_version`). `backend` and `precision` are independent: precision picks the
numerics (fp32, or bf16 where the CPU runs it fast), backend picks who runs them.

- `torch`: eager PyTorch. In bf16 a conv tower runs as a bf16 copy with BatchNorm folded into the
  convolutions, channels_last; other towers run under autocast.
- `compile`: the same tower through `torch.compile` with inductor's weight freezing, compiled once per
  batch bucket (1, 2, 4, ..., 64; a batch is padded up to its bucket, larger ones run in chunks of 64)
  and kept for the engine's life; inductor's on-disk cache makes a later process compile faster.
  The text tower stays eager (goals are encoded once).
- `openvino` (extra `open-liv[openvino]`): both towers converted from the PyTorch modules, cached on
  disk keyed by a hash of the weights, bf16 where the precision asks for it; batches of 2 or more
  streams' worth run on one stream per core, smaller ones on one latency-tuned stream.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import importlib.util
import json
import logging
import os
import shutil
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from .cpu import native_bf16_cpu
from .jobs import atomic_folder

log = logging.getLogger(__name__)

BACKENDS = ("auto", "torch", "compile", "openvino")
COMPILE_BUCKETS = (1, 2, 4, 8, 16, 32, 64)


def fold_batchnorm(module: nn.Module) -> nn.Module:
    """Fold every eval-mode BatchNorm2d into the Conv2d before it, in place (inference only).

    Covers ModifiedResNet's `convN`/`bnN` siblings and `downsample` Sequentials (conv, then bn).
    """
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    for child in module.children():
        fold_batchnorm(child)
    children = dict(module.named_children())
    pairs = [(f"conv{n[2:]}", n) for n in children if n.startswith("bn")]
    if isinstance(module, nn.Sequential):
        pairs += list(zip(children, list(children)[1:]))
    for conv_name, bn_name in pairs:
        conv, bn = children.get(conv_name), children.get(bn_name)
        if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
            setattr(module, conv_name, fuse_conv_bn_eval(conv, bn))
            setattr(module, bn_name, nn.Identity())
    return module


def unavailable_reason(backend: str) -> str | None:
    """Why `backend` cannot run here (None: it can)."""
    if backend == "openvino" and importlib.util.find_spec("openvino") is None:
        return "OpenVINO is not installed: pip install 'open-liv[openvino]'"
    return None


def auto_backend(device: torch.device) -> str:
    """What "auto" runs: $OPEN_LIV_BACKEND when set, else a fixed rule from the backend table in
    benchmarks/RESULTS.md ("Inference backends"): OpenVINO on a CPU where it is installed, else torch."""
    pinned = os.environ.get("OPEN_LIV_BACKEND")
    if pinned:
        if pinned not in BACKENDS[1:]:
            raise ValueError(f"OPEN_LIV_BACKEND={pinned!r}: must be one of {BACKENDS[1:]}")
        return pinned
    return "openvino" if device.type == "cpu" and unavailable_reason("openvino") is None else "torch"


def resolve_backend(backend: str, device: torch.device) -> str:
    """The concrete backend for `backend` on `device` ("auto": `auto_backend`)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}; got {backend!r}")
    if backend == "auto":
        backend = auto_backend(device)
    reason = unavailable_reason(backend)
    if reason:
        raise RuntimeError(f"backend {backend!r}: {reason}")
    if backend == "openvino" and device.type != "cpu":
        raise ValueError(f"the openvino backend runs on the CPU; this model is on {device} (use backend='torch' "
                         f"or 'compile' there)")
    return backend


def weights_version(model) -> tuple:
    """Changes whenever a weight or buffer of the model changes in place or is replaced (optimiser
    steps and loads bump tensor versions), or the model moves."""
    tensors = list(model.clip.parameters()) + list(model.clip.buffers())
    return tuple((t.data_ptr(), t._version) for t in tensors)


def weights_hash(model) -> str:
    """SHA-256 of the architecture config and every weight's bytes: names a converted model on disk."""
    digest = hashlib.sha256(json.dumps(model.config.open_clip, sort_keys=True).encode())
    for name, tensor in sorted(model.clip.state_dict().items()):
        digest.update(name.encode())
        digest.update(str(tensor.dtype).encode())
        digest.update(tensor.detach().to("cpu").contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()[:24]


def _is_conv_tower(model) -> bool:
    return hasattr(model.clip.visual, "layer1")


class TorchEngine:
    """Eager PyTorch: the open_clip modules, and in bf16 a folded, channels_last bf16 conv tower."""

    name = "torch"

    def __init__(self, model):
        self.model = model
        self.dtype = self.engine_dtype(model)
        self.tower = None
        if self.dtype is not None and _is_conv_tower(model):
            tower = fold_batchnorm(copy.deepcopy(model.clip.visual).eval())
            self.tower = tower.to(dtype=self.dtype, memory_format=torch.channels_last).requires_grad_(False)

    @staticmethod
    def engine_dtype(model) -> torch.dtype | None:
        """The dtype this engine computes in for `model`'s precision (None: fp32)."""
        return model.autocast_dtype()

    def encode_image(self, x: torch.Tensor) -> torch.Tensor:
        if self.tower is not None:
            return self.tower(x.to(self.dtype).contiguous(memory_format=torch.channels_last)).float()
        if self.model.uses_channels_last():
            x = x.contiguous(memory_format=torch.channels_last)
        with self.model.autocast():
            return self.model.clip.encode_image(x).float()

    def encode_text(self, tokens: torch.Tensor) -> torch.Tensor:
        cast = contextlib.nullcontext() if self.dtype is None else torch.autocast(tokens.device.type, self.dtype)
        with cast:
            return self.model.clip.encode_text(tokens).float()


class CompiledEngine(TorchEngine):
    """`torch.compile` (inductor, weights frozen into the graph) of the image tower, one graph per
    batch bucket; the first call of a bucket compiles (logged with its time)."""

    name = "compile"

    @staticmethod
    def engine_dtype(model) -> torch.dtype | None:
        # without bf16 instructions inductor's bf16 graph is slower than fp32 and, with the kernels capped to
        # AVX2 on a newer CPU, gave NaN: compile the fp32 tower there (the log line says which ran)
        if model.device.type == "cpu" and not native_bf16_cpu():
            return None
        return model.autocast_dtype()

    def __init__(self, model):
        super().__init__(model)
        if self.tower is None:  # fp32, or a transformer tower: compile the module itself, autocast inside
            tower = copy.deepcopy(model.clip.visual).eval().requires_grad_(False)
            self.tower = fold_batchnorm(tower) if _is_conv_tower(model) else tower
        # inductor imports cpp_extension, which warns on every CPU-only machine that no CUDA runtime exists
        logging.getLogger("torch.utils.cpp_extension").setLevel(logging.ERROR)
        self._compiled = torch.compile(self._forward, dynamic=False, options={"freezing": True})
        self.compile_seconds: dict[int, float] = {}

    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.dtype is not None and not _is_conv_tower(self.model):
            with torch.autocast(device_type=x.device.type, dtype=self.dtype):
                return self.tower(x).float()
        return self.tower(x).float()

    def _prepare(self, x: torch.Tensor) -> torch.Tensor:
        if _is_conv_tower(self.model):
            x = x.to(self.dtype or torch.float32).contiguous(memory_format=torch.channels_last)
        return x

    def encode_image(self, x: torch.Tensor) -> torch.Tensor:
        outputs = []
        for chunk in x.split(COMPILE_BUCKETS[-1]):
            n = len(chunk)
            bucket = next(b for b in COMPILE_BUCKETS if b >= n)
            if bucket > n:  # padding rows cost compute, not a compile per batch size
                chunk = torch.cat([chunk, chunk.new_zeros((bucket - n, *chunk.shape[1:]))])
            chunk = self._prepare(chunk)
            if bucket not in self.compile_seconds:
                start = time.perf_counter()
                out = self._compiled(chunk)
                self.compile_seconds[bucket] = time.perf_counter() - start
                log.info("compiled the %s image tower for batch %d in %.1f s", self.model.config.arch, bucket,
                         self.compile_seconds[bucket])
            else:
                out = self._compiled(chunk)
            outputs.append(out[:n])
        return torch.cat(outputs)


class _TextTower(nn.Module):
    def __init__(self, clip):
        super().__init__()
        self.clip = clip

    def forward(self, tokens):
        return self.clip.encode_text(tokens)


def openvino_dir() -> Path:
    """Where converted OpenVINO models live: $OPEN_LIV_CACHE/openvino (default ~/.cache/open_liv)."""
    from .weights import cache_dir

    return cache_dir() / "openvino"


KEEP_CONVERTED = 16  # converted models kept on disk (most recently used first)


def _prune(folder: Path, keep: int = KEEP_CONVERTED) -> None:
    entries = sorted((p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")),
                     key=lambda p: p.stat().st_mtime, reverse=True)
    for old in entries[keep:]:
        shutil.rmtree(old, ignore_errors=True)


class OpenVINOEngine:
    """Both towers as OpenVINO models (converted once per weights, cached on disk), on the CPU."""

    name = "openvino"

    def __init__(self, model):
        import openvino as ov

        self.model = model
        # OpenVINO runs bf16 only on CPUs with bf16 instructions (elsewhere it would compute in f32 anyway,
        # or, with oneDNN capped by ONEDNN_MAX_CPU_ISA on a newer CPU, find no kernel): ask for what runs
        self.dtype = model.autocast_dtype() if native_bf16_cpu() else None
        version = ov.__version__.split("-")[0]
        self.folder = folder = openvino_dir() / f"{model.config.arch}-{weights_hash(model)}-ov{version}"
        start = time.perf_counter()
        if not (folder / "image.xml").is_file() or not (folder / "text.xml").is_file():
            self._convert(model, folder)
            log.info("converted the %s towers to OpenVINO in %.1f s (cached in %s)", model.config.arch,
                     time.perf_counter() - start, folder)
            _prune(folder.parent)
        else:
            os.utime(folder)  # most recently used: kept by the pruning
        core = ov.Core()
        hint = "bf16" if self.dtype == torch.bfloat16 else "f32"
        # torch's thread count bounds OpenVINO's too, so one knob sizes a worker process (planning, LCBC)
        common = {"INFERENCE_PRECISION_HINT": hint, "INFERENCE_NUM_THREADS": torch.get_num_threads()}
        image = core.read_model(folder / "image.xml")
        self.image_throughput = core.compile_model(image, "CPU", {**common, "PERFORMANCE_HINT": "THROUGHPUT"})
        self.image_latency = core.compile_model(image, "CPU", {**common, "PERFORMANCE_HINT": "LATENCY"})
        self.text = core.compile_model(core.read_model(folder / "text.xml"), "CPU",
                                       {**common, "PERFORMANCE_HINT": "LATENCY"})
        self.streams = max(int(self.image_throughput.get_property("OPTIMAL_NUMBER_OF_INFER_REQUESTS")), 1)
        self.queue = ov.AsyncInferQueue(self.image_throughput, self.streams)
        self.queue.set_callback(self._collect)
        self.latency_request = self.image_latency.create_infer_request()
        self.text_request = self.text.create_infer_request()
        self._parts: dict[int, np.ndarray] = {}

    @staticmethod
    def _convert(model, folder: Path) -> None:
        import openvino as ov

        size = model.image_size
        ctx = model.config.context_length
        visual = copy.deepcopy(model.clip.visual).float().eval().to(memory_format=torch.contiguous_format)
        text = _TextTower(copy.deepcopy(model.clip).float().eval())
        with torch.no_grad(), warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=FutureWarning, module="torch.jit")  # OpenVINO traces
            image_model = ov.convert_model(visual, example_input=torch.zeros(1, 3, size, size),
                                           input=[(-1, 3, size, size)])
            text_model = ov.convert_model(text, example_input=torch.zeros(1, ctx, dtype=torch.long),
                                          input=[((-1, ctx), ov.Type.i64)])
        with atomic_folder(folder, replace=True) as tmp:  # a killed conversion never leaves a half model to read
            ov.save_model(image_model, tmp / "image.xml", compress_to_fp16=False)
            ov.save_model(text_model, tmp / "text.xml", compress_to_fp16=False)

    def _collect(self, request, index: int) -> None:
        self._parts[index] = request.get_output_tensor(0).data.copy()

    def encode_image(self, x: torch.Tensor) -> torch.Tensor:
        array = x.detach().to("cpu", torch.float32).contiguous().numpy()
        if len(array) < 2 * self.streams:
            out = self.latency_request.infer({0: array})[0]
            return torch.from_numpy(np.array(out, dtype=np.float32))
        self._parts = {}
        for index, part in enumerate(np.array_split(array, self.streams)):
            self.queue.start_async({0: part}, index)
        self.queue.wait_all()
        return torch.from_numpy(np.concatenate([self._parts[i] for i in range(self.streams)]))

    def encode_text(self, tokens: torch.Tensor) -> torch.Tensor:
        out = self.text_request.infer({0: tokens.detach().to("cpu", torch.long).numpy()})[0]
        return torch.from_numpy(np.array(out, dtype=np.float32))


ENGINES: dict[str, Any] = {"torch": TorchEngine, "compile": CompiledEngine, "openvino": OpenVINOEngine}
