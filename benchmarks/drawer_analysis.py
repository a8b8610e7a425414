"""Why drawer-open and drawer-close fail: each model's value along the drawer episodes, under both drawer
sentences and the image goal, over the whole episode and its halves.

The two tasks pass through the same drawer states in opposite order, so a representation that orders
them must carry the drawer's position, and only the words say which way is progress. For every model
and every successful drawer episode of a held-out set this computes the similarity of each frame to
"open the drawer", to "close the drawer" and to the episode's last frame; VOC (Spearman with time) of
each over the episode and over its first and second halves (the reach and the push or pull). Writes
OUT.json and OUT.png (mean curves over normalised time, one row per model).

    python benchmarks/drawer_analysis.py --models liv=runs/compute/liv__seed0/final \\
        progress=runs/compute/liv-progress__seed0/final --data runs/study/data/validation \\
        --out benchmarks/study_compute/drawers
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import studylib

TEXTS = ("open the drawer", "close the drawer")


def analyse(model, dataset) -> dict:
    """Per drawer task: VOC of the own text, the other drawer text and the image goal (whole, halves), and
    the mean curves over 50 points of normalised time."""
    import torch

    from open_liv.metrics import voc
    from open_liv.reward import encode_frames, inference

    with inference(model):
        texts = model.encode_text(list(TEXTS))
    out: dict = {}
    for ep in dataset.episodes:
        if ep.text not in TEXTS or ep.success is False:
            continue
        z = encode_frames(model, dataset.read_frames(ep.index, range(ep.length)), 64)
        with torch.inference_mode():
            to_text = model.similarity(z[:, None], texts[None]).float().cpu().numpy()
            to_last = model.similarity(z, z[-1:]).float().cpu().numpy()
        own, other = TEXTS.index(ep.text), 1 - TEXTS.index(ep.text)
        curves = {"own text": to_text[:, own], "other drawer text": to_text[:, other], "image goal": to_last}
        half = ep.length // 2
        task = out.setdefault(ep.text, {"episodes": 0, "voc": {}, "curves": {}})
        task["episodes"] += 1
        for name, c in curves.items():
            parts = (("whole", slice(None)), ("first half", slice(0, half)), ("second half", slice(half, None)))
            for part, sl in parts:
                task["voc"].setdefault(name, {}).setdefault(part, []).append(voc(c[sl]))
            grid = np.interp(np.linspace(0, 1, 50), np.linspace(0, 1, len(c)), c)
            task["curves"].setdefault(name, []).append(grid)
    for task in out.values():
        task["voc"] = {n: {p: float(np.mean(v)) for p, v in parts.items()} for n, parts in task["voc"].items()}
        task["curves"] = {n: np.mean(v, axis=0).round(4).tolist() for n, v in task["curves"].items()}
    return out


def plot(results: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(results), 2, figsize=(9, 2.6 * len(results)), squeeze=False)
    for row, (name, tasks) in enumerate(results.items()):
        for col, text in enumerate(TEXTS):
            ax = axes[row][col]
            task = tasks.get(text)
            if task is None:
                continue
            for curve, values in task["curves"].items():
                ax.plot(np.linspace(0, 1, len(values)), values, lw=2,
                        label=f"{curve} (VOC {task['voc'][curve]['whole']:+.2f})")
            ax.set_title(f"{name}: {text} episodes ({task['episodes']})", fontsize=9)
            ax.legend(fontsize=7)
            ax.grid(alpha=0.3)
            if row == len(results) - 1:
                ax.set_xlabel("episode progress")
        axes[row][0].set_ylabel("similarity")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", nargs="+", required=True, help="NAME=MODEL_DIR ...")
    parser.add_argument("--data", type=Path, required=True, help="a held-out set with drawer episodes")
    parser.add_argument("--out", type=Path, required=True, help="OUT.json and OUT.png are written")
    args = parser.parse_args(argv)
    from open_liv.data import open_dataset
    from open_liv.model import create_model

    dataset = open_dataset(args.data)
    results = {}
    for item in args.models:
        name, sep, directory = item.partition("=")
        if not sep:
            parser.error(f"--models takes NAME=MODEL_DIR; got {item!r}")
        results[name] = analyse(create_model(directory), dataset)
        for text, task in results[name].items():
            vocs = "; ".join(f"{c} " + " / ".join(f"{v:+.2f}" for v in parts.values())
                             for c, parts in task["voc"].items())
            print(f"{name}, {text}: {vocs} (whole / first / second half)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    studylib.save_json(args.out.with_suffix(".json"), {"data": str(args.data), "results": results}, indent=1)
    plot(results, args.out.with_suffix(".png"))
    print(f"wrote {args.out.with_suffix('.json')} and {args.out.with_suffix('.png')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
