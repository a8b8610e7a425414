"""Fit a tiny LIV model to one real video and watch its value curves become monotone.

The video is the EPIC-KITCHENS clip the original LIV release ships ("open microwave", 57 frames,
`../shared/data/epic_open_microwave`); played backwards it serves as a second task, "close
microwave", so that InfoNCE has a negative caption. Each step samples clips with the original
`LIVBuffer` rule and trains the LIV objective (InfoNCE + VIP with the image goal + VIP with the text
goal, 3 negatives, InfoNCE temperature 0.1: the best recipe in FINDINGS.md) with the original Adam.
This shows the model, the objectives and the fast path working together; it measures fitting, not
generalisation (that is what `liv train` / `liv eval-reward` are for).

    python examples/fit_one_video.py --out runs/demo [--frames DIR] [--steps 120]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

import open_liv
from open_liv import objectives

DEFAULT_FRAMES = Path(__file__).resolve().parents[2] / "shared" / "data" / "epic_open_microwave"


def load_frames(folder: Path) -> np.ndarray:
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    if len(paths) < 3:
        raise SystemExit(f"{folder}: need at least 3 frames, found {len(paths)}")
    return np.stack([np.asarray(Image.open(p).convert("RGB")) for p in paths])


def synthetic_video(n: int = 40, size: int = 128) -> np.ndarray:
    """A square sliding left to right: used when the shared EPIC frames are not present."""
    video = np.full((n, size, size, 3), 40, dtype=np.uint8)
    for i in range(n):
        x = int(i * (size - 32) / (n - 1))
        video[i, 48:80, x:x + 32] = (230, 180, 40)
    return video


def sample_indices(n: int, batch: int, rng: np.random.Generator, text_alpha: float = 0.95) -> np.ndarray:
    """The original LIVBuffer rule: (B, 5) indices in the order [o0, og, ot, ot1, otext]."""
    start = rng.integers(0, n - 2, size=batch)  # [0, n-3]
    goal = rng.integers(start + 1, n)  # [start+1, n-1]
    t = rng.integers(start, goal)  # [start, goal-1]
    text = rng.integers(max(math.floor(text_alpha * n) - 1, 0), n, size=batch)
    return np.stack([start, goal, t, t + 1, text], axis=1)


def spearman(values: np.ndarray) -> float:
    """Spearman correlation of values with frame index (0 for a constant curve)."""
    if np.ptp(values) == 0:
        return 0.0
    ranks = np.argsort(np.argsort(values)).astype(float)
    return float(np.corrcoef(ranks, np.arange(len(values)))[0, 1])


@torch.inference_mode()
def curves(model, pixels: dict[str, torch.Tensor]) -> dict[str, dict[str, np.ndarray]]:
    """Per task: similarity of every frame to the task's text and to its last frame."""
    model.eval()
    out = {}
    for text, video in pixels.items():
        z = model.encode_image(video, preprocess=False)
        t = model.encode_text([text])
        out[text] = {"text": model.similarity(z, t).numpy(), "image": model.similarity(z, z[-1:]).numpy(),
                     "other_text": model.similarity(z[-1:], model.encode_text(
                         [o for o in pixels if o != text])).numpy()}
    return out


def report(name: str, c: dict) -> None:
    for text, d in c.items():
        margin = d["text"][-1] - d["other_text"].max()
        print(f"  {name:<7} {text:<16} VOC text {spearman(d['text']):+.2f}  VOC image {spearman(d['image']):+.2f}"
              f"  last frame: own text minus other text {margin:+.3f}")


def plot(before: dict, after: dict, path: Path, video: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    texts = list(after)
    fig, axes = plt.subplots(1, len(texts) + 1, figsize=(4.2 * (len(texts) + 1), 3.4))
    axes[0].imshow(video[len(video) // 2])
    axes[0].set_title("middle frame")
    axes[0].axis("off")
    for ax, text in zip(axes[1:], texts):
        for c, style, label in ((before, ":", "untrained"), (after, "-", "fitted")):
            ax.plot(-c[text]["text"], style, color="tab:blue", label=f"text goal ({label})")
            ax.plot(-c[text]["image"], style, color="tab:orange", label=f"image goal ({label})")
        ax.set_title(f'"{text}"')
        ax.set_xlabel("frame")
        ax.set_ylabel("embedding distance  -S")
    axes[-1].legend(fontsize=7, loc="center right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=Path, default=DEFAULT_FRAMES, help="folder of video frames")
    parser.add_argument("--text", default="open microwave", help="what the video shows")
    parser.add_argument("--reverse-text", default="close microwave", help="what the reversed video shows")
    parser.add_argument("--arch", default="tiny-rn")
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/demo"))
    args = parser.parse_args()

    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    if args.frames.is_dir():
        video = load_frames(args.frames)
        print(f"video: {args.frames} ({len(video)} frames, {video.shape[2]}x{video.shape[1]})")
    else:
        video = synthetic_video()
        args.text, args.reverse_text = "move the square right", "move the square left"
        print(f"{args.frames} not found: using a synthetic video ({len(video)} frames)")

    model = open_liv.create_model(args.arch)  # default fast path: bf16 autocast + channels_last here
    print(f"model: {args.arch}, {model.image_size} px, {model.embed_dim}-d, tower dtype {model.autocast_dtype()}")
    forward = model.preprocess(video)  # frames are resized once; every step indexes into them
    pixels = {args.text: forward, args.reverse_text: forward.flip(0)}
    tasks = list(pixels)
    before = curves(model, pixels)

    optimizer = torch.optim.Adam(model.parameters(), lr=args.lr, betas=(0.9, 0.98), eps=1e-6, weight_decay=1e-3)
    generator = torch.Generator().manual_seed(args.seed)
    model.train()
    start = time.perf_counter()
    bar = tqdm(range(args.steps), desc="fitting", file=sys.stdout, mininterval=1 if sys.stdout.isatty() else 15)
    for _ in bar:
        task_of = rng.integers(0, len(tasks), size=args.batch_size)
        idx = sample_indices(len(video), args.batch_size, rng)
        stack = torch.stack([pixels[tasks[k]][torch.from_numpy(i)] for k, i in zip(task_of, idx)])
        texts = [tasks[k] for k in task_of]
        z = model.encode_image(stack.flatten(0, 1), preprocess=False).view(args.batch_size, 5, -1)
        terms = objectives.liv_loss(**dict(zip(("e0", "eg", "et", "et1", "etext"), z.unbind(1))),
                                    text_emb=model.encode_text(texts), lang_weight=1.0, num_negatives=3,
                                    temperature=0.1, generator=generator)
        optimizer.zero_grad(set_to_none=True)
        terms.total.backward()
        optimizer.step()
        m = terms.metrics()
        bar.set_postfix(loss=f"{m['loss/total']:.3f}", vip=f"{m['loss/vip_image']:.3f}",
                        nce=f"{m['loss/infonce']:.3f}", refresh=False)
    elapsed = time.perf_counter() - start
    print(f"{args.steps} steps in {elapsed:.0f} s ({args.steps * args.batch_size / elapsed:.1f} samples/s)")

    after = curves(model, pixels)
    print("reward quality on the fitted video (VOC: Spearman of similarity with frame index):")
    report("before", before)
    report("after", after)
    args.out.mkdir(parents=True, exist_ok=True)
    plot(before, after, args.out / "reward_curves.png", video)
    model.save_pretrained(args.out / "model")
    print(f"wrote {args.out / 'reward_curves.png'} and {args.out / 'model'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
