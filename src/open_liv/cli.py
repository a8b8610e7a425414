"""The `liv` command: thin wrappers that parse flags, call the library and print."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional

import tyro


@dataclass
class ModelsArgs:
    """List the model architectures with their input size, embedding width and size."""

    json: bool = False
    """Print JSON instead of a table."""


def models(args: ModelsArgs) -> int:
    import torch
    from open_clip.model import CLIP

    from .model import ModelConfig, list_models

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


@dataclass
class ConvertArgs:
    """Convert foreign weights (released LIV model.pt, OpenAI CLIP .pt, open_clip files) into a model
    directory (config.json + model.safetensors) that loads safely and fast."""

    pretrained: Annotated[str, tyro.conf.arg(aliases=["-p"])]
    """A weights file, or a tag: `liv` (released LIV RN50) or `openai`."""
    out: Annotated[Path, tyro.conf.arg(aliases=["-o"])]
    """Output model directory."""
    arch: str = "RN50"
    """Architecture the weights belong to (see `liv models`)."""
    allow_torchscript: bool = False
    """Allow TorchScript archives (OpenAI's CLIP files); unpickling them runs code from the file."""


def convert(args: ConvertArgs) -> int:
    from .model import create_model

    model = create_model(args.arch, pretrained=args.pretrained, allow_torchscript=args.allow_torchscript,
                         precision="fp32")
    model.save_pretrained(args.out)
    n = sum(p.numel() for p in model.parameters())
    print(f"wrote {args.out} ({args.arch}, {n / 1e6:.1f}M parameters, {model.embed_dim}-d embeddings)")
    return 0


@dataclass
class SimilarityArgs:
    """Cosine similarity between image files and text goals (a quick check of a model)."""

    images: tyro.conf.Positional[list[Path]]
    """Image files (PNG/JPEG)."""
    text: list[str]
    """One or more text goals."""
    model: str = "tiny-rn"
    """An architecture name (random weights) or a model directory."""
    pretrained: Optional[str] = None
    """Weights file for the architecture, if any."""
    allow_torchscript: bool = False
    """Allow TorchScript archives (OpenAI's CLIP files); unpickling them runs code from the file."""


def similarity(args: SimilarityArgs) -> int:
    import numpy as np
    import torch
    from PIL import Image

    from .model import create_model

    model = create_model(args.model, pretrained=args.pretrained, allow_torchscript=args.allow_torchscript)
    frames = []
    for path in args.images:
        try:
            frames.append(np.asarray(Image.open(path).convert("RGB")))
        except (OSError, ValueError) as e:
            raise SystemExit(f"liv similarity: cannot read image {path}: {e}")
    with torch.inference_mode():
        s = model.similarity(model.encode_image(frames)[:, None], model.encode_text(args.text)[None])
    width = max(len(str(p)) for p in args.images)
    print(f"{'image':<{width}}  " + "  ".join(f"{t[:24]:>24}" for t in args.text))
    for path, row in zip(args.images, s.tolist()):
        print(f"{str(path):<{width}}  " + "  ".join(f"{v:>24.4f}" for v in row))
    return 0


@dataclass
class DataCheckArgs:
    """Validate a dataset (LeRobot v3.0/v2.1, LIV manifest, EPIC-KITCHENS CSV, videos + annotations.jsonl):
    print a summary and every problem found; exit status 1 when anything is broken."""

    path: tyro.conf.Positional[Path]
    """Dataset folder or annotation file."""
    format: Optional[str] = None
    """Override the detected format (lerobot, liv-manifest, epic-kitchens, videos)."""
    camera: Optional[str] = None
    """LeRobot video feature key, e.g. observation.images.corner (default: the first)."""
    samples: int = 20
    """Sampler draws used to measure samples/s (0: skip)."""
    json: bool = False
    """Print the report as JSON."""


def data_check(args: DataCheckArgs) -> int:
    from .data.check import check_dataset

    report = check_dataset(args.path, format=args.format, camera=args.camera, samples=args.samples)
    print(json.dumps(report.to_dict(), indent=2) if args.json else "\n".join(report.lines()))
    return 0 if report.ok else 1


def train_command(argv: list[str]) -> int:
    """`liv train [--preset finetune|pretrain|cpu-small] --data D ...`, or `liv train --resume RUN [--steps N]`."""
    import copy

    from .train import PRESETS, TrainConfig, resume_config, train

    preset = None
    if "--preset" in argv:
        i = argv.index("--preset")
        if i + 1 >= len(argv) or argv[i + 1] not in PRESETS:
            raise SystemExit(f"liv train: --preset takes one of {', '.join(PRESETS)}")
        preset = argv[i + 1]
        argv = argv[:i] + argv[i + 2:]
    default = copy.deepcopy(PRESETS[preset]) if preset else TrainConfig()
    description = (TrainConfig.__doc__ or "") + (
        f" Presets (--preset NAME, before or after other flags): {', '.join(PRESETS)}."
        " --resume RUN continues a run; with --steps N it extends it to N total steps.")
    config = tyro.cli(TrainConfig, default=default, args=argv, prog="liv train", description=description)
    if config.resume is not None:
        given = lambda flag: any(a == flag or a.startswith(flag + "=") for a in argv)  # noqa: E731
        steps = config.steps if given("--steps") else None
        extra = {"minutes": config.minutes} if given("--minutes") else {}
        config = resume_config(config.resume, steps, workers=config.workers, progress=config.progress, **extra)
    result = train(config)
    if result.final is None:  # not rank 0 of a torchrun job
        return 0
    print(f"trained {result.step} steps in {result.seconds / 60:.1f} min -> {result.final} (metrics: "
          f"{result.run / 'metrics.jsonl'}"
          + (f"; stopped by --minutes {config.minutes:g}" if result.out_of_time else "")
          + (f"; {result.skipped_nonfinite} non-finite steps skipped" if result.skipped_nonfinite else "") + ")")
    return 0


def _load_model(name: str, pretrained: Optional[str], allow_torchscript: bool):
    from .model import create_model

    return create_model(name, pretrained=pretrained, allow_torchscript=allow_torchscript)


@dataclass
class RewardArgs:
    """Values and rewards of a video against a text and/or image goal: values.csv, values.json,
    reward_curve.png (embedding distance -S over frames, as the paper's figures), optionally a GIF."""

    video: Path
    """An mp4/webm file or a folder of frames (sorted by name)."""
    out: Path
    """Output folder."""
    model: str = "tiny-rn"
    """An architecture name (random weights unless --pretrained) or a model directory."""
    pretrained: Optional[str] = None
    """Weights file for the architecture (released LIV model.pt, OpenAI CLIP, ...)."""
    allow_torchscript: bool = False
    """Allow TorchScript --pretrained files; unpickling runs code."""
    text: Optional[str] = None
    """The text goal."""
    goal_image: Optional[Path] = None
    """The image goal (a PNG/JPEG)."""
    units: str = "similarity"
    """similarity (S, the default) or value (S / (1 - gamma))."""
    animate: bool = False
    """Also write reward_curve.gif: the video beside the growing curves."""
    fps: float = 30.0
    """Frame rate for the time column of frame folders (videos use their own)."""


def reward(args: RewardArgs) -> int:
    import csv

    import numpy as np

    from .data.base import read_image
    from .plots import reward_animation, reward_curve
    from .reward import RewardModel, read_video

    goal = None if args.goal_image is None else read_image(args.goal_image)
    model = _load_model(args.model, args.pretrained, args.allow_torchscript)
    frames = np.stack(list(read_video(str(args.video))))
    rm = RewardModel(model, text=args.text, image=goal, units=args.units)
    values = rm.values_all(frames)
    fps = args.fps
    if args.video.is_file():
        from .data.video import probe

        fps = probe(args.video).fps or fps
    args.out.mkdir(parents=True, exist_ok=True)
    names = list(values)
    rewards = {n: np.concatenate([[0.0], np.diff(v)]) for n, v in values.items()}
    with open(args.out / "values.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frame", "time_s"] + [f"value_{n}" for n in names] + [f"reward_{n}" for n in names])
        for t in range(len(frames)):
            w.writerow([t, round(t / fps, 4)] + [f"{values[n][t]:.6f}" for n in names]
                       + [f"{rewards[n][t]:.6f}" for n in names])
    (args.out / "values.json").write_text(json.dumps({
        "video": str(args.video), "model": args.model, "units": args.units, "fps": fps, "text": args.text,
        "goal_image": None if args.goal_image is None else str(args.goal_image),
        "values": {n: v.tolist() for n, v in values.items()},
        "rewards": {n: np.diff(v).tolist() for n, v in values.items()}}, indent=1) + "\n")
    thumbs = [frames[i] for i in np.linspace(0, len(frames) - 1, min(6, len(frames))).astype(int)]
    labels = {"text": f'text goal: "{args.text}"', "image": "image goal"}
    reward_curve(values, thumbs, args.out / "reward_curve.png", labels=labels, title=args.video.name)
    if args.animate:
        reward_animation(values, frames, args.out / "reward_curve.gif", fps=int(min(fps, 15)))
    for n in names:
        print(f"{n:>5} goal: value {values[n][0]:+.4f} -> {values[n][-1]:+.4f} over {len(frames)} frames, "
              f"summed reward {values[n][-1] - values[n][0]:+.4f}")
    print(f"wrote {args.out}/values.csv, values.json, reward_curve.png" + (", reward_curve.gif" if args.animate else ""))
    return 0


@dataclass
class EvalRewardArgs:
    """Reward-quality metrics of a model on a dataset: VOC, goal confusion, success-vs-failure AUC."""

    data: Path
    """A dataset (any format; a held-out split)."""
    out: Path
    """Output folder: metrics.json, confusion.png, curves.png."""
    model: str = "tiny-rn"
    """An architecture name (random weights unless --pretrained) or a model directory."""
    pretrained: Optional[str] = None
    """Weights file for the architecture."""
    allow_torchscript: bool = False
    """Allow TorchScript --pretrained files."""
    camera: Optional[str] = None
    """LeRobot camera key."""
    paraphrases: bool = True
    """Also score the MetaWorld task table's held-out paraphrases of each instruction found in the data."""


def eval_reward(args: EvalRewardArgs) -> int:
    import numpy as np

    from .data import open_dataset
    from .metrics import evaluate_dataset, save_evaluation

    model = _load_model(args.model, args.pretrained, args.allow_torchscript)
    dataset = open_dataset(args.data, camera=args.camera)
    paraphrases = None
    if args.paraphrases:
        from .envs.tasks import TASKS

        paraphrases = {t.instruction: t.paraphrases for t in TASKS.values()}
    result = evaluate_dataset(model, dataset, paraphrases=paraphrases)
    save_evaluation(result, dataset, args.out)
    print(f"{'metric':<28} value")
    for key in ("episodes", "successful_episodes", "voc_text", "voc_image", "goal_accuracy", "correct_minus_random",
                "success_auc", "success_auc_summed_reward", "paraphrase_goal_accuracy", "paraphrase_voc_text"):
        if key in result:
            v = result[key]
            print(f"{key:<28} {v:.3f}" if isinstance(v, float) else f"{key:<28} {v}")
    for task, v in result["voc_per_task"].items():
        print(f"  voc_text  {task[:40]:<40} {v:+.3f}")
    print(f"wrote {args.out}/metrics.json, confusion.png, curve_*.png")
    return 0


@dataclass
class EmbedArgs:
    """Per-frame image embeddings and per-episode text embeddings of a dataset, as parquet (a frozen
    representation for policies)."""

    data: Path
    """A dataset (any format)."""
    out: Path
    """Output folder: frames.parquet (episode, frame, embedding) and episodes.parquet (episode, text, embedding)."""
    model: str = "tiny-rn"
    """An architecture name (random weights unless --pretrained) or a model directory."""
    pretrained: Optional[str] = None
    """Weights file for the architecture."""
    allow_torchscript: bool = False
    """Allow TorchScript --pretrained files."""
    camera: Optional[str] = None
    """LeRobot camera key."""
    batch_size: int = 64
    """Frames per forward pass."""


def embed(args: EmbedArgs) -> int:
    import pyarrow as pa
    import pyarrow.parquet as pq
    import torch
    from tqdm.auto import tqdm

    from .data import open_dataset

    model = _load_model(args.model, args.pretrained, args.allow_torchscript)
    dataset = open_dataset(args.data, camera=args.camera)
    args.out.mkdir(parents=True, exist_ok=True)
    writer = None
    frames_total = 0
    with torch.inference_mode():
        for ep in tqdm(dataset.episodes, desc="embed", unit="episode"):
            frames = dataset.read_frames(ep.index, range(ep.length))
            z = torch.cat([model.encode_image(frames[i:i + args.batch_size])
                           for i in range(0, len(frames), args.batch_size)]).cpu().numpy()
            table = pa.table({"episode": pa.array([ep.index] * len(z), pa.int64()),
                              "frame": pa.array(range(len(z)), pa.int64()),
                              "embedding": pa.FixedSizeListArray.from_arrays(pa.array(z.ravel()), z.shape[1])})
            if writer is None:
                writer = pq.ParquetWriter(args.out / "frames.parquet", table.schema)
            writer.write_table(table)
            frames_total += len(z)
        texts = model.encode_text([ep.text for ep in dataset.episodes]).cpu().numpy()
    if writer is not None:
        writer.close()
    pq.write_table(pa.table({"episode": [ep.index for ep in dataset.episodes], "text": [ep.text for ep in dataset.episodes],
                             "embedding": pa.FixedSizeListArray.from_arrays(pa.array(texts.ravel()), texts.shape[1])}),
                   args.out / "episodes.parquet")
    print(f"wrote {args.out}/frames.parquet ({frames_total} x {model.embed_dim}) and episodes.parquet "
          f"({len(dataset)} x {model.embed_dim})")
    return 0


def _demo_config():
    try:
        from .envs.demos import DemoConfig
    except ImportError as e:  # the sim extra is optional
        raise SystemExit(f"liv demos needs the simulation extra: pip install 'open-liv[sim]' ({e})")
    return DemoConfig


def demos_metaworld(args) -> int:
    import time

    from .envs.demos import generate

    start = time.perf_counter()
    summary = generate(args)
    elapsed = time.perf_counter() - start
    print("\n".join(summary.lines()))
    print(f"wrote {args.out} in {elapsed:.0f} s ({summary.frames / elapsed:.0f} frames/s with physics, rendering "
          f"and encoding)")
    return 0


def quickstart(args) -> int:
    import time

    from .quickstart import format_table, run_quickstart

    _demo_config()  # the MetaWorld extra, or a clear message
    start = time.perf_counter()
    result = run_quickstart(args)
    m = result.metrics
    print(f"\nheld-out split: {m['trained']['episodes']} episodes ({m['trained']['successful_episodes']} successful) of "
          f"{len(m['config']['tasks'])} tasks; trained {m['train_steps']} steps in {m['train_seconds'] / 60:.1f} min\n")
    print(format_table(m))
    print(f"\n{'continued' if result.resumed else 'finished'} in {(time.perf_counter() - start) / 60:.1f} min "
          f"(stages: " + ", ".join(f"{k} {v:.0f} s" for k, v in result.seconds.items()) + ")")
    print("files: " + ", ".join(str(p) for p in result.files[:4]) + f", {result.out / 'eval'}/<model>/curve_*.png")
    return 0


_COMMANDS = {
    "models": (ModelsArgs, models),
    "convert": (ConvertArgs, convert),
    "similarity": (SimilarityArgs, similarity),
    "reward": (RewardArgs, reward),
    "eval-reward": (EvalRewardArgs, eval_reward),
    "embed": (EmbedArgs, embed),
    "data": {"check": (DataCheckArgs, data_check)},
    "demos": {"metaworld": (None, demos_metaworld)},
    "quickstart": (None, quickstart),
}


def _dispatch(commands: dict, argv: list[str], prog: str):
    if prog == "liv demos":  # resolved late: the MetaWorld extra is optional
        commands = {"metaworld": (_demo_config(), demos_metaworld)}
    if prog == "liv":
        from .quickstart import QuickstartConfig

        commands = {**commands, "quickstart": (QuickstartConfig, quickstart)}
    if argv and argv[0] in commands and isinstance(commands[argv[0]], dict):
        return _dispatch(commands[argv[0]], argv[1:], f"{prog} {argv[0]}")
    flat = {name: entry[0] for name, entry in commands.items() if not isinstance(entry, dict)}
    groups = {name: sub for name, sub in commands.items() if isinstance(sub, dict)}
    more = [f"`{prog} {g} {n}`" for g, sub in groups.items() for n in sub] + (["`liv train`"] if prog == "liv" else [])
    description = "more subcommands: " + ", ".join(more) if more else None
    if flat:
        args = tyro.extras.subcommand_cli_from_dict(flat, args=argv, prog=prog, description=description)
    else:  # a group with no plain commands
        args = tyro.extras.subcommand_cli_from_dict({n: e[0] for n, e in commands.items()}, args=argv, prog=prog)
    entries = [e for e in commands.values() if not isinstance(e, dict)]
    return args, next(fn for cls, fn in entries if isinstance(args, cls))


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `liv` console script."""
    from .checkpoints import CheckpointError
    from .data import DatasetError

    argv = sys.argv[1:] if argv is None else argv
    try:
        if argv and argv[0] == "train":  # presets need the raw flags
            return train_command(argv[1:])
        args, handler = _dispatch(_COMMANDS, argv, "liv")
        return handler(args)
    except (CheckpointError, DatasetError, FileNotFoundError, FileExistsError, ValueError, RuntimeError) as e:
        print(f"liv: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
