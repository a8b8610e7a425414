"""Figures: reward curves in the paper's style (PNG, animated GIF) and goal-confusion heat-maps.

Every file is written through `output_file`: to a temporary name renamed when complete, so an error
(a full disk, a kill) never leaves a cut-short figure, and a full disk is one message naming the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .jobs import output_file
from .metrics import mean_progress_curve

COLOURS = {"text": "tab:blue", "image": "tab:orange"}


def goal_colours(names) -> dict[str, str]:
    """A colour per goal: blue for the text goal, orange for the image goal, and matplotlib's cycle in
    order when there are several of a kind (`text_1`, `text_2`, ...), so no two goals share one."""
    names = list(names)
    if all(n in COLOURS for n in names):
        return {n: COLOURS[n] for n in names}
    return {n: f"C{k % 10}" for k, n in enumerate(names)}


def _savefig(fig, path: str | Path, **kwargs) -> Path:
    """`fig.savefig` through `output_file`, in the format `path`'s suffix names."""
    path = Path(path)
    with output_file(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".").lower() or "png", **kwargs)
    return path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def reward_curve(values: dict[str, np.ndarray], thumbnails: Sequence[np.ndarray], path: str | Path, *,
                 title: str = "", labels: dict[str, str] | None = None) -> Path:
    """Embedding distance −S over frames for each goal, with a strip of frames above (as Fig. 3/4)."""
    plt = _pyplot()
    labels = labels or {}
    n = max(len(thumbnails), 1)
    h, w = np.asarray(thumbnails[0]).shape[:2] if len(thumbnails) else (1, 1)
    width = max(6.0, 1.3 * n)
    fig = plt.figure(figsize=(width, 3.2 + width / n * h / w))
    grid = fig.add_gridspec(2, n, height_ratios=[width / n * h / w, 3.0], hspace=0.15)
    for i, thumb in enumerate(thumbnails):
        ax = fig.add_subplot(grid[0, i])
        ax.imshow(thumb)
        ax.axis("off")
    ax = fig.add_subplot(grid[1, :])
    colours = goal_colours(values)
    for name, v in values.items():
        ax.plot(-np.asarray(v), color=colours[name], label=labels.get(name, f"{name} goal"), lw=2)
    ax.set_xlabel("frame")
    ax.set_ylabel("embedding distance  −S")
    ax.legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    try:
        _savefig(fig, path, dpi=100, bbox_inches="tight")
    finally:
        plt.close(fig)
    return Path(path)


def reward_animation(values: dict[str, np.ndarray], frames: np.ndarray, path: str | Path, *,
                     fps: int = 10, max_frames: int = 60) -> Path:
    """A GIF that plays the video beside the growing curves."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    plt = _pyplot()
    t_total = len(frames)
    shown = np.unique(np.linspace(0, t_total - 1, min(max_frames, t_total)).astype(int))
    fig, (left, right) = plt.subplots(1, 2, figsize=(6.4, 2.6), dpi=72, gridspec_kw={"width_ratios": [1, 1.6]})
    image = left.imshow(frames[0])
    left.axis("off")
    colours = goal_colours(values)
    lines = {name: right.plot([], [], color=colours[name], label=f"{name} goal", lw=2)[0] for name in values}
    lo = min(float(np.min(-v)) for v in values.values())
    hi = max(float(np.max(-v)) for v in values.values())
    right.set_xlim(0, t_total - 1)
    right.set_ylim(lo - 0.05 * (hi - lo + 1e-6), hi + 0.05 * (hi - lo + 1e-6))
    right.set_xlabel("frame")
    right.set_ylabel("embedding distance  −S")
    right.legend(loc="best", fontsize=8)
    fig.tight_layout()

    def draw(k):
        t = shown[k]
        image.set_data(frames[t])
        for name, line in lines.items():
            line.set_data(np.arange(t + 1), -np.asarray(values[name][:t + 1]))
        return [image, *lines.values()]

    class GifWriter(PillowWriter):  # the GIF format said: the temporary file's name has no .gif
        def finish(self):
            self._frames[0].save(self.outfile, format="GIF", save_all=True, append_images=self._frames[1:],
                                 duration=int(1000 / self.fps), loop=0)

    try:
        with output_file(path) as tmp:
            FuncAnimation(fig, draw, frames=len(shown), blit=False).save(str(tmp), writer=GifWriter(fps=fps))
    finally:
        plt.close(fig)
    return Path(path)


def confusion_heatmap(matrix: np.ndarray, goals: Sequence[str], path: str | Path, *, title: str = "") -> Path:
    """Mean final value of videos of each true goal (rows) against each goal text (columns)."""
    plt = _pyplot()
    k = len(goals)
    fig, ax = plt.subplots(figsize=(1.0 + 0.8 * k, 0.8 + 0.7 * k))
    im = ax.imshow(matrix, cmap="viridis")
    ax.set_xticks(range(k), goals, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(k), goals, fontsize=8)
    ax.set_xlabel("goal text")
    ax.set_ylabel("video's task")
    for i in range(k):
        for j in range(k):
            if np.isfinite(matrix[i, j]):
                ax.text(j, i, f"{matrix[i, j]:.2f}", ha="center", va="center", color="w", fontsize=7)
    fig.colorbar(im, ax=ax, fraction=0.046)
    if title:
        ax.set_title(title)
    try:
        _savefig(fig, path, dpi=100, bbox_inches="tight")
    finally:
        plt.close(fig)
    return Path(path)


def progress_curves(curves: dict[str, Sequence[dict]], path: str | Path, *, title: str = "") -> Path:
    """Average value curves of several models over held-out successful episodes: one panel for the
    text goal and one for the image goal (normalised time, each episode min-max scaled; mean ± std)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(8.0, 3.0), sharey=True)
    for ax, (key, goal) in zip(axes, (("value_text", "text goal"), ("value_image", "image goal (last frame)"))):
        for name, model_curves in curves.items():
            mean, std = mean_progress_curve(model_curves, key)
            t = np.linspace(0, 1, len(mean))
            (line,) = ax.plot(t, mean, lw=2, label=name)
            ax.fill_between(t, mean - std, mean + std, color=line.get_color(), alpha=0.15, lw=0)
        ax.set_title(goal, fontsize=10)
        ax.set_xlabel("episode progress")
    axes[0].set_ylabel("value S (scaled per episode)")
    axes[0].legend(loc="upper left", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    try:
        _savefig(fig, path, dpi=90, bbox_inches="tight")
    finally:
        plt.close(fig)
    return Path(path)


def captioned(frames: np.ndarray, caption: str, *, scale: int = 3, flags: Sequence[str] | None = None) -> np.ndarray:
    """(T,H',W',3) frames enlarged `scale` times (nearest) with the caption (and a per-frame flag such as
    "success") drawn in a bar at the bottom, for rollout videos."""
    from PIL import Image, ImageDraw, ImageFont

    frames = np.asarray(frames)
    font = ImageFont.load_default(size=max(10, 5 * scale))
    out = []
    for t, frame in enumerate(frames):
        image = Image.fromarray(frame).resize((frame.shape[1] * scale, frame.shape[0] * scale), Image.NEAREST)
        draw = ImageDraw.Draw(image)
        bar = font.size + 8
        draw.rectangle([0, image.height - bar, image.width, image.height], fill=(0, 0, 0))
        draw.text((4, image.height - bar + 3), caption, fill=(255, 255, 255), font=font)
        flag = flags[t] if flags is not None else ""
        if flag:
            draw.text((4, 3), flag, fill=(40, 220, 40), font=font, stroke_width=2, stroke_fill=(0, 0, 0))
        out.append(np.asarray(image))
    return np.stack(out)


def write_gif(frames: np.ndarray, path: str | Path, *, fps: int = 10) -> Path:
    """An animated GIF of uint8 (T,H,W,3) frames, looping."""
    from PIL import Image

    images = [Image.fromarray(f) for f in np.asarray(frames)]
    with output_file(path) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0,
                       optimize=True)
    return Path(path)


def episode_values(curves: Sequence[dict], path: str | Path, *, title: str = "", ylabel: str = "value") -> Path:
    """Per-episode value curves over executed steps ({"values": [...], "success": bool}), successes in
    green and failures in grey, with the first success marked."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.2))
    for curve in curves:
        v = np.asarray(curve["values"], dtype=float)
        ax.plot(np.arange(len(v)), v, color="tab:green" if curve["success"] else "0.6", lw=1.2, alpha=0.8)
        if curve.get("first_success") is not None:
            t = curve["first_success"] + 1  # the frame after the step that succeeded
            ax.plot([t], [v[min(t, len(v) - 1)]], "o", color="tab:green", ms=4)
    ax.plot([], [], color="tab:green", label="success")
    ax.plot([], [], color="0.6", label="failure")
    ax.set_xlabel("executed step")
    ax.set_ylabel(ylabel)
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    try:
        _savefig(fig, path, dpi=100, bbox_inches="tight")
    finally:
        plt.close(fig)
    return Path(path)


def success_curves(curves: dict[str, Sequence[tuple[int, float]]], path: str | Path, *, title: str = "") -> Path:
    """Rollout success rate over training steps, one line per task and their mean in black."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.2))
    for name, points in curves.items():
        steps, rates = zip(*points)
        ax.plot(steps, rates, "o-", lw=1, ms=3, alpha=0.7, label=name)
    steps = [s for s, _ in next(iter(curves.values()))]
    mean = [np.mean([dict(points)[s] for points in curves.values()]) for s in steps]
    ax.plot(steps, mean, "o-", color="black", lw=2.2, label="mean")
    ax.set_xlabel("training step")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.03, 1.03)
    ax.legend(loc="best", fontsize=7, ncol=2)
    if title:
        ax.set_title(title, fontsize=9)
    try:
        _savefig(fig, path, dpi=100, bbox_inches="tight")
    finally:
        plt.close(fig)
    return Path(path)


def with_curve(frames: np.ndarray, curve: Sequence[float], label: str = "value") -> np.ndarray:
    """Frames with a curve drawn on, in a panel at the top right: entry t of `curve` up to frame t (one
    entry per frame), over the whole curve's range, the current value written beside it."""
    from PIL import Image, ImageDraw, ImageFont

    frames, curve = np.asarray(frames), np.asarray(curve, dtype=float)
    if len(curve) != len(frames):
        raise ValueError(f"one curve entry per frame: {len(frames)} frames, {len(curve)} entries")
    h, w = frames.shape[1:3]
    box_w, box_h = w // 3, h // 5
    x0, y0 = w - box_w - 4, 4
    low, high = float(np.nanmin(curve)), float(np.nanmax(curve))
    span = (high - low) or 1.0
    xs = x0 + np.linspace(0, box_w, max(len(curve), 2))[:len(curve)]
    ys = y0 + box_h - (curve - low) / span * box_h
    font = ImageFont.load_default(size=max(10, box_h // 4))
    out = []
    for t, frame in enumerate(frames):
        image = Image.fromarray(frame)
        draw = ImageDraw.Draw(image, "RGBA")
        draw.rectangle([x0 - 2, y0 - 2, x0 + box_w + 2, y0 + box_h + 2], fill=(0, 0, 0, 150))
        if t:
            draw.line(list(zip(xs[:t + 1].tolist(), ys[:t + 1].tolist())), fill=(255, 210, 0), width=2)
        text = f"{label} {curve[t]:.4g}"
        # right-aligned to the panel, so that a long label (an env return in the thousands) stays in the frame
        x = max(2.0, x0 + box_w - draw.textlength(text, font=font))
        draw.text((x, y0 + box_h + 3), text, fill=(255, 210, 0), font=font, stroke_width=1, stroke_fill=(0, 0, 0))
        out.append(np.asarray(image))
    return np.stack(out)


def rl_curves(records: Sequence[dict], path: str | Path, *, title: str = "") -> Path:
    """An RL run's learning curves from its metrics.jsonl records: success (evaluation on held-out
    placements, and the training episodes) and returns (the env's and the trained reward) against env steps."""
    plt = _pyplot()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(9, 3.2))
    train = [r for r in records if "train/success" in r]
    evals = [r for r in records if "eval/success_rate" in r]
    if train:
        ax.plot([r["step"] for r in train], [r["train/success"] for r in train], color="0.6", lw=1,
                label="training episodes")
        bx.plot([r["step"] for r in train], [r["train/env_return"] for r in train], color="tab:blue", lw=1,
                label="env return (train)")
        twin = bx.twinx()
        twin.plot([r["step"] for r in train], [r["train/reward_return"] for r in train], color="tab:orange", lw=1,
                  label="trained reward's return")
        twin.set_ylabel("trained reward's return", color="tab:orange", fontsize=8)
    if evals:
        ax.plot([r["step"] for r in evals], [r["eval/success_rate"] for r in evals], "o-", color="tab:green",
                lw=2, ms=4, label="evaluation (held-out)")
    ax.set_ylim(-0.03, 1.03)
    ax.set_xlabel("env step")
    ax.set_ylabel("success rate")
    ax.legend(loc="best", fontsize=7)
    bx.set_xlabel("env step")
    bx.set_ylabel("env return", color="tab:blue", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    try:
        _savefig(fig, path, dpi=100, bbox_inches="tight")
    finally:
        plt.close(fig)
    return Path(path)
