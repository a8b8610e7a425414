"""The scoring jobs, `liv reward`, `liv eval-reward` and `liv embed`: each claims its output folder,
loads the model, scores (with the pure loops of `evaluation`) and writes its files and figures."""

from __future__ import annotations

import csv
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional

import numpy as np
import tyro

from .evaluation import episode_embeddings, evaluate_dataset
from .flags import Model, Read, optional_flags
from .jobs import (
    SettingError,
    atomic_path,
    atomic_write_text,
    check_text_goal,
    claim_folder,
    literal,
    naming_disk_full,
    output_file,
)
from .modelspec import ModelSpec
from .readoptions import ReadOptions
from .reward import RewardModel, inference
from .runs import input_paths

log = logging.getLogger(__name__)


@optional_flags
@dataclass
class RewardArgs:
    """Values and rewards of a video, or of one episode of a dataset, against text and/or image goals
    (repeat --text or --goal-image to compare several with one model load): values.csv, values.json,
    reward_curve.png (embedding distance -S over frames, as the paper's figures), optionally a GIF, and
    each goal's VOC printed. Row t's next.reward is S(t+1) - S(t), the reward of the step from frame t
    to t+1 (empty on the last frame), as in `liv relabel` and the gym wrappers."""

    out: Path
    """Output folder."""
    video: Optional[Path] = None
    """An mp4/webm file or a folder of frames (in natural order: 2.png before 10.png)."""
    data: Optional[Path] = None
    """A dataset (any format `liv data check` reads), with --episode N: score that episode."""
    episode: Optional[int] = None
    """With --data: the episode to score (0-based)."""
    read: Read = field(default_factory=ReadOptions)
    weights: Model = field(default_factory=ModelSpec)
    text: tyro.conf.UseAppendAction[list[str]] = field(default_factory=list)
    """A text goal; repeat the flag for several (--text A --text B: columns value_text_1, value_text_2).
    With --data and no goal given: the episode's own instruction."""
    goal_image: tyro.conf.UseAppendAction[list[Path]] = field(default_factory=list)
    """An image goal (a PNG/JPEG); repeat the flag for several (value_image_1, value_image_2)."""
    units: Literal["similarity", "value"] = "similarity"
    """similarity (S, the default) or value (S / (1 - gamma))."""
    animate: bool = False
    """Also write reward_curve.gif: the video beside the growing curves."""
    fps: float = 30.0
    """Frame rate for the time column of frame folders (videos and datasets use their own)."""


def goal_list(value) -> list:
    """A goal setting as a list: None is no goal, a list or tuple its items, anything else (a text, a
    path, an image) one goal."""
    if value is None:
        return []
    return list(value) if isinstance(value, (list, tuple)) else [value]


def check_goal(args, command: str) -> None:
    """A goal is given (or the dataset's episode has its own) and every text goal has words: checked
    before any folder is claimed or model loaded."""
    for text in goal_list(args.text):
        check_text_goal(text)
    if not goal_list(args.text) and not goal_list(args.goal_image) and args.data is None:
        raise SettingError("liv " + command + ": give a goal: {} \"...\", {} IMG, or both", "text", "goal_image")


def clip_and_goal(args, command: str):
    """The frames `--video` or `--data/--episode` name, and the goals: (clip, texts, goal images), lists
    in the order given."""
    from .data import read_clip
    from .data.base import read_image

    check_goal(args, command)
    clip = read_clip(args.video, data=args.data, episode=args.episode, camera=args.read.camera,
                     frame_offset=args.read.frame_offset)
    texts, images = goal_list(args.text), goal_list(args.goal_image)
    if not texts and not images:
        if not (clip.text or "").strip():
            raise SettingError(literal(clip.name) + " has no instruction; give {} or {}", "text", "goal_image")
        texts = [clip.text]
        print(f"goal: the episode's own instruction \"{clip.text}\"")
    return clip, texts, [read_image(path) for path in images]


@optional_flags
@dataclass
class EvalRewardArgs:
    """Reward-quality metrics of a model on a dataset: VOC, goal confusion, success-vs-failure AUC."""

    data: Path
    """A dataset (any format; a held-out split)."""
    out: Path
    """Output folder: metrics.json, curves.json, confusion.png, curve_*.png."""
    weights: Model = field(default_factory=ModelSpec)
    read: Read = field(default_factory=ReadOptions)
    paraphrases: bool = True
    """Also score the MetaWorld task table's held-out paraphrases of each instruction found in the data."""


@optional_flags
@dataclass
class EmbedArgs:
    """Per-frame image embeddings and per-episode text embeddings of a dataset, as parquet (a frozen
    representation for policies)."""

    data: Path
    """A dataset (any format)."""
    out: Path
    """Output folder: frames.parquet (episode, frame, embedding) and episodes.parquet (episode, text, embedding)."""
    weights: Model = field(default_factory=ModelSpec)
    read: Read = field(default_factory=ReadOptions)
    batch_size: int = 64
    """Frames per forward pass."""


def reward(args: RewardArgs) -> dict:
    """`liv reward`: claims --out, scores the clip against the goal (`score_video`); returns values.json's content."""
    if args.fps <= 0:
        raise SettingError("{} must be > 0 (frames per second of a frame folder); got " + f"{args.fps:g}", "fps")
    check_goal(args, "reward")
    args.weights.check()
    claim_folder(args.out, "reward", own_files=("values.csv",),
                 inputs=input_paths([args.video, args.data, *goal_list(args.goal_image), args.weights]))
    clip, texts, goals = clip_and_goal(args, "reward")
    model = args.weights.load()  # once, for every goal
    return score_video(model, clip, args.out, text=texts, goal_image=goals,
                       goal_image_path=goal_list(args.goal_image), units=args.units, fps=args.fps,
                       animate=args.animate, model_name=args.weights.describe())


def eval_reward(args: EvalRewardArgs) -> dict:
    """`liv eval-reward`: claims --out, evaluates the model on the dataset and saves the evaluation;
    returns `evaluate_dataset`'s result."""
    from .data import open_dataset

    args.weights.check()
    claim_folder(args.out, "eval-reward", own_files=("metrics.json",), inputs=input_paths([args.data, args.weights]))
    dataset = open_dataset(args.data, camera=args.read.camera, frame_offset=args.read.frame_offset)
    model = args.weights.load()
    paraphrases = None
    if args.paraphrases:
        from .tasks import TASKS  # plain data: works without the [sim] extra

        paraphrases = {t.instruction: t.paraphrases for t in TASKS.values()}
    result = evaluate_dataset(model, dataset, paraphrases=paraphrases)
    save_evaluation(result, dataset, args.out, source={"data": str(args.data.resolve()), "camera": args.read.camera,
                                                       "frame_offset": args.read.frame_offset,
                                                       "image_size": model.image_size,
                                                       "model": args.weights.name(),
                                                       "random_weights": args.weights.random_init()})
    return result


def embed(args: EmbedArgs) -> dict:
    """`liv embed`: claims --out and writes the dataset's embeddings (`embed_dataset`)."""
    from .data import open_dataset

    if args.batch_size < 1:
        raise SettingError("{} must be >= 1; got " + str(args.batch_size), "batch_size")
    args.weights.check()
    claim_folder(args.out, "embed", own_files=("frames.parquet",), inputs=input_paths([args.data, args.weights]))
    dataset = open_dataset(args.data, camera=args.read.camera, frame_offset=args.read.frame_offset)
    model = args.weights.load()
    return embed_dataset(model, dataset, args.out, batch_size=args.batch_size)


def save_evaluation(result: dict, dataset, out, *, source: dict | None = None) -> list[Path]:
    """Write an `evaluate_dataset` result: metrics.json, curves.json, confusion.png and one reward-curve
    PNG per goal (its first successful episode, with five frames above). `source` (the dataset path,
    camera, frame offset and the model's input size) goes into metrics.json, so `liv report` can
    re-read the frames. Returns the paths written."""
    from .plots import confusion_heatmap, reward_curve

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    curves = result.get("curves", [])
    scalars = {k: v for k, v in result.items() if k != "curves"}
    if source is not None:
        scalars["source"] = source
    paths = [out / "metrics.json", out / "curves.json"]
    atomic_write_text(paths[1], json.dumps(curves) + "\n")
    atomic_write_text(paths[0], json.dumps(scalars, indent=2) + "\n")  # last: the evaluation is complete
    if "confusion" in result:
        paths.append(confusion_heatmap(np.array(result["confusion"]), result["goals"], out / "confusion.png",
                                       title="final value S(last frame, goal text)"))
    for k, goal in enumerate(result["goals"]):
        mine = [c for c in curves if c["text"] == goal and c["success"]]
        if mine:
            n = len(mine[0]["value_text"])
            thumbs = dataset.read_frames(mine[0]["episode"], np.linspace(0, n - 1, 5).astype(int))
            paths.append(reward_curve({"text": np.array(mine[0]["value_text"]),
                                       "image": np.array(mine[0]["value_image"])}, thumbs,
                                      out / f"curve_{k:02d}.png", title=goal))
    return paths


def score_video(model, clip, out: str | Path, *, text: str | list[str] | None = None, goal_image: Any = None,
                goal_image_path: str | Path | list | None = None, units: str = "similarity", fps: float = 30.0,
                animate: bool = False, model_name: str = "") -> dict:
    """`liv reward`: values and rewards of one clip (a `data.Clip`, or a video file / frame folder path)
    against text and/or image goals (one each, or lists of several, all scored in one pass over the
    frames), written to OUT as values.csv, values.json, reward_curve.png (and reward_curve.gif with
    `animate`). Goals are named by `reward.goal_keys`: "text" and "image" for one of a kind, `text_1`,
    `text_2`, ... for several. Rewards follow `reward.REWARD_CONVENTION`: row t of values.csv holds
    next.reward = S(t+1) − S(t), empty on the last frame. `fps` is used when the clip has none.
    Returns the values.json content, with each goal's VOC under "voc"."""
    from .data import Clip, read_clip
    from .metrics import voc
    from .plots import reward_animation, reward_curve
    from .reward import REWARD_CONVENTION, goal_keys, potential_rewards

    if not isinstance(clip, Clip):
        clip = read_clip(clip)
    texts, images, paths = goal_list(text), goal_list(goal_image), goal_list(goal_image_path)
    paths += [None] * (len(images) - len(paths))
    out, frames = Path(out), clip.frames
    values = RewardModel.of_goals(model, texts, images, units=units).values_all(frames)
    rewards = {n: potential_rewards(v) for n, v in values.items()}
    goals: dict[str, dict] = {key: {"text": t} for key, t in zip(goal_keys("text", len(texts)), texts)}
    for key, path in zip(goal_keys("image", len(images)), paths):
        goals[key] = {"image": None if path is None else str(path)}
    fps = clip.fps or fps
    out.mkdir(parents=True, exist_ok=True)
    names = list(values)
    with output_file(out / "values.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frame", "time_s"] + [f"value_{n}" for n in names] + [f"next.reward_{n}" for n in names])
        for t in range(len(frames)):
            last = t == len(frames) - 1  # no transition starts at the last frame
            w.writerow([t, round(t / fps, 4)] + [f"{values[n][t]:.6f}" for n in names]
                       + ["" if last else f"{rewards[n][t]:.6f}" for n in names])

    def one_or_list(items):  # a single-goal run's fields as they always were: a value, not a list
        return None if not items else items[0] if len(items) == 1 else items

    summary = {**clip.source, "name": clip.name, "model": model_name, "units": units,
               "gamma": float(model.gamma), "fps": fps, "text": one_or_list(texts),
               "goal_image": one_or_list([None if p is None else str(p) for p in paths]),
               "goals": goals, "reward_convention": REWARD_CONVENTION,
               "voc": {n: voc(v) for n, v in values.items()},
               "values": {n: v.tolist() for n, v in values.items()},
               "rewards": {n: r.tolist() for n, r in rewards.items()}}
    atomic_write_text(out / "values.json", json.dumps(summary, indent=1) + "\n")
    thumbs = [frames[i] for i in np.linspace(0, len(frames) - 1, min(6, len(frames))).astype(int)]
    labels = {n: goal_label(n, g) for n, g in goals.items()}
    reward_curve(values, thumbs, out / "reward_curve.png", labels=labels, title=clip.name)
    if animate:
        reward_animation(values, frames, out / "reward_curve.gif", fps=max(1, round(min(fps, 15))))
    return summary


def goal_label(key: str, goal: dict) -> str:
    """How a figure or a printout names a goal of `score_video`'s "goals": `text goal: "open the
    drawer"`, `image_2 goal: goal.png`."""
    if "text" in goal:
        return f'{key} goal: "{goal["text"]}"'
    return f"{key} goal" + (f": {Path(goal['image']).name}" if goal.get("image") else "")


def embed_dataset(model, dataset, out: str | Path, *, batch_size: int = 64, progress: bool = True) -> dict:
    """`liv embed`: per-frame image embeddings (frames.parquet: episode, frame, embedding) and per-episode
    text embeddings (episodes.parquet: episode, text, embedding) of a dataset. Each file is written to a
    temporary name and renamed when complete, so an error never leaves a partial file behind; a full
    disk is a `jobs.DiskFullError` naming the file."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    def vectors(z: np.ndarray):
        return pa.FixedSizeListArray.from_arrays(pa.array(z.ravel()), z.shape[1])

    frames_total = 0
    frames_path, episodes_path = out / "frames.parquet", out / "episodes.parquet"
    # both renamed at the end (neither file without the other); a full disk names the file being written
    with atomic_path(frames_path) as tmp, atomic_path(episodes_path) as episodes_tmp:
        schema = pa.schema([("episode", pa.int64()), ("frame", pa.int64()),
                            ("embedding", pa.list_(pa.float32(), model.embed_dim))])
        with naming_disk_full(frames_path), pq.ParquetWriter(tmp, schema) as writer:
            for ep, z in episode_embeddings(model, dataset, batch_size=batch_size, progress=progress):
                writer.write_table(pa.table({"episode": pa.array([ep.index] * len(z), pa.int64()),
                                             "frame": pa.array(range(len(z)), pa.int64()),
                                             "embedding": vectors(z)}, schema=schema))
                frames_total += len(z)
        with inference(model):
            texts = model.encode_text([ep.text for ep in dataset.episodes]).cpu().numpy()
        with naming_disk_full(episodes_path):
            pq.write_table(pa.table({"episode": [ep.index for ep in dataset.episodes],
                                     "text": [ep.text for ep in dataset.episodes], "embedding": vectors(texts)}),
                           episodes_tmp)
    return {"frames": frames_total, "episodes": len(dataset), "embed_dim": model.embed_dim,
            "files": [frames_path, episodes_path]}
