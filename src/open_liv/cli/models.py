"""`liv models`, `liv convert`, `liv similarity`: the model tools, one library call each."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from ..flags import Model, optional_flags
from ..modelspec import ModelSpec


@optional_flags
@dataclass
class ModelsArgs:
    """List the model architectures with their input size, embedding width and size."""

    json: bool = False
    """Print JSON instead of a table."""


def models(args: ModelsArgs) -> int:
    import torch
    from open_clip.model import CLIP

    from ..model import ModelConfig, list_models

    rows = []
    for arch in list_models():
        cfg = ModelConfig.from_arch(arch)
        with torch.device("meta"):  # shapes only, no memory
            params = sum(p.numel() for p in CLIP(**cfg.open_clip).parameters())
        tower = "ResNet" if isinstance(cfg.open_clip["vision_cfg"]["layers"], (list, tuple)) else "ViT"
        rows.append({"arch": arch, "image_tower": tower, "image_size": cfg.image_size,
                     "embed_dim": cfg.embed_dim, "parameters_m": round(params / 1e6, 1)})
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print(f"{'arch':<10} {'tower':<7} {'input px':>8} {'embed':>6} {'params (M)':>11}")
        for r in rows:
            print(f"{r['arch']:<10} {r['image_tower']:<7} {r['image_size']:>8} {r['embed_dim']:>6} "
                  f"{r['parameters_m']:>11}")
    return 0


@optional_flags
@dataclass
class ConvertArgs:
    """Convert foreign weights (released LIV model.pt, OpenAI CLIP .pt, open_clip files) into a model
    directory (config.json + model.safetensors) that loads safely and fast."""

    pretrained: Annotated[str, tyro.conf.arg(aliases=["-p"])]
    """A weights file, or a tag: `liv` (released LIV RN50) or `openai`."""
    out: Annotated[Path, tyro.conf.arg(aliases=["-o"])]
    """Output model directory (its config.json and model.safetensors are replaced only when open-liv wrote
    them: see --overwrite)."""
    arch: str = "RN50"
    """Architecture the weights belong to (see `liv models`)."""
    allow_torchscript: bool = False
    """Allow TorchScript archives (OpenAI's CLIP files); unpickling them runs code from the file."""
    overwrite: bool = False
    """Replace a config.json or model.safetensors in --out that open-liv did not write."""


def convert(args: ConvertArgs) -> int:
    from ..jobs import OutputError, check_replaceable, found_at, refuse_inputs
    from ..model import CONFIG_NAME, WEIGHTS_NAME, create_model
    from ..runs import input_paths

    there = found_at(args.out)
    if there not in ("nothing", "a folder") and not args.out.is_dir():
        raise OutputError(f"--out {args.out} is {there}; give the model folder to write (config.json and "
                          f"model.safetensors go in it)")
    for name in (CONFIG_NAME, WEIGHTS_NAME):  # before the weights load: no input, no user's file replaced unasked
        refuse_inputs(args.out / name, input_paths([args.pretrained]), "convert", "--out")
        check_replaceable(args.out / name, "--out", overwrite=args.overwrite)
    model = create_model(args.arch, pretrained=args.pretrained, allow_torchscript=args.allow_torchscript,
                         precision="fp32")
    model.save_pretrained(args.out)
    n = sum(p.numel() for p in model.parameters())
    print(f"wrote {args.out} ({args.arch}, {n / 1e6:.1f}M parameters, {model.embed_dim}-d embeddings)")
    return 0


@optional_flags
@dataclass
class SimilarityArgs:
    """Cosine similarity between image files and text goals (a quick check of a model)."""

    images: tyro.conf.Positional[list[Path]]
    """Image files (PNG/JPEG)."""
    text: list[str]
    """One or more text goals."""
    weights: Model = field(default_factory=ModelSpec)


def similarity(args: SimilarityArgs) -> int:
    import torch

    from ..data.base import read_image

    args.weights.check()
    frames = [read_image(path) for path in args.images]  # every PIL mode by its range (16-bit grey scaled)
    model = args.weights.load()
    with torch.inference_mode():
        s = model.similarity(model.encode_image(frames)[:, None], model.encode_text(args.text)[None])
    width = max(len(str(p)) for p in args.images)
    print(f"{'image':<{width}}  " + "  ".join(f"{t[:24]:>24}" for t in args.text))
    for path, row in zip(args.images, s.tolist()):
        print(f"{str(path):<{width}}  " + "  ".join(f"{v:>24.4f}" for v in row))
    return 0


def models_command():
    return ModelsArgs, models


def convert_command():
    return ConvertArgs, convert


def similarity_command():
    return SimilarityArgs, similarity
