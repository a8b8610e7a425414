"""Evaluation: the inference loops over datasets and videos, and the files and figures they write.

`evaluate_dataset` scores a reward model on a (held-out) dataset with the pure metrics of `metrics`;
`score_video` is `liv reward`; `embed_dataset` is `liv embed`. Every loop runs the model in eval
mode through `reward.encode_frames` and restores the caller's mode.
"""

from __future__ import annotations

import csv
import json
import logging
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import torch

from .jobs import atomic_path, atomic_write_text, naming_disk_full, output_file
from .metrics import goal_confusion, roc_auc, voc
from .reward import RewardModel, encode_frames, inference

log = logging.getLogger(__name__)

# The scalar metrics of an evaluation, in the order reports print them.
SCALARS = ("episodes", "skipped_episodes", "successful_episodes", "voc_text", "voc_other_text", "voc_image",
           "goal_accuracy", "correct_minus_random",
           "success_auc", "success_auc_summed_reward", "paraphrase_goal_accuracy", "paraphrase_voc_text")


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def evaluate_dataset(model, dataset, *, paraphrases: dict[str, Sequence[str]] | None = None,
                     batch_size: int = 64, progress: bool = True) -> dict:
    """All reward-quality metrics of a model on a dataset (any format; use a held-out split).

    VOC (text goal, and image goal = the episode's last frame) on successful episodes, and the text VOC
    under every other instruction of the dataset (`voc_other_text`: near 0 for a reward that follows the
    words, near `voc_text` for one that tracks progress whatever it is told); goal confusion
    over the dataset's texts from final values; ROC-AUC of the final value and of the summed reward
    between successful and failed episodes of the same instruction. With `paraphrases` (instruction →
    unseen wordings), goal accuracy and VOC with each episode's instruction replaced by its paraphrases.

    A metric that cannot be measured on this dataset is None (absent for success metrics without
    success labels), with the reason in `result["notes"]`: goal accuracy with fewer than two goals,
    an AUC without both successful and failed episodes. Episodes without success labels count as
    successful demonstrations.

    An episode without frames has nothing to score: it is skipped, logged by number, counted in
    `result["skipped_episodes"]` (their numbers in `result["episodes_without_frames"]` and the notes),
    and the metrics are those of the dataset without it (`episodes` counts the episodes scored).
    """
    from tqdm.auto import tqdm

    if not dataset.episodes:
        raise ValueError(f"{dataset.root}: the dataset has no episodes to evaluate")
    empty = [ep.index for ep in dataset.episodes if ep.length == 0]
    episodes = [ep for ep in dataset.episodes if ep.length > 0]
    if not episodes:
        raise ValueError(f"{dataset.root}: no episode has frames ({_no_frames(empty)}); nothing to evaluate")
    texts = sorted({ep.text for ep in episodes})
    notes: list[str] = []
    if empty:
        notes.append(f"{_no_frames(empty)}: skipped ({len(empty)} of {len(dataset.episodes)} episodes)")
        log.warning("eval-reward: %s", notes[-1])
    with inference(model):
        text_emb = model.encode_text(texts)
        paraphrases = {t: list(ps) for t, ps in (paraphrases or {}).items() if t in texts}
        para_texts = sorted({p for ps in paraphrases.values() for p in ps})
        para_emb = model.encode_text(para_texts) if para_texts else None
    image_goals = _task_goal_images(model, dataset) if any(ep.success is False for ep in episodes) else {}
    rows = []
    for ep in tqdm(episodes, desc="eval-reward", unit="episode", disable=not progress):
        z = encode_frames(model, dataset.read_frames(ep.index, range(ep.length)), batch_size)
        with torch.inference_mode():
            to_texts = model.similarity(z[:, None], text_emb[None]).cpu().numpy()  # (T, goals)
            to_last = model.similarity(z, z[-1:]).cpu().numpy()
            to_para = None if para_emb is None else model.similarity(z[:, None], para_emb[None]).cpu().numpy()
        success = True if ep.success is None else ep.success
        image_goal = None
        if not success:  # a failure's own last frame is no goal: its task's goal image, or no image curve
            goal = image_goals.get(ep.text)
            with torch.inference_mode():
                to_last = None if goal is None else model.similarity(z, goal[1]).cpu().numpy()
            image_goal = None if goal is None else f"last frame of episode {goal[0]} (a success of this task)"
        rows.append({"episode": ep.index, "text": ep.text, "goal": texts.index(ep.text),
                     "labelled": ep.success is not None, "success": success, "kind": ep.kind,
                     "values": to_texts, "image": to_last, "image_goal": image_goal,
                     "paraphrase_values": to_para})
    labelled = sum(r["labelled"] for r in rows)
    if rows and not labelled:
        notes.append("no success labels: every episode is scored as a demonstration; success AUC needs "
                     "labelled successful and failed episodes")
    elif labelled < len(rows):
        notes.append(f"{len(rows) - labelled} of {len(rows)} episodes have no success label and count as successful")
    ok = [r for r in rows if r["success"]]
    per_task = {t: float(np.mean([voc(r["values"][:, r["goal"]]) for r in ok if r["text"] == t]))
                for t in texts if any(r["text"] == t for r in ok)}
    skipped = {"skipped_episodes": len(empty), "episodes_without_frames": empty} if empty else {}
    result: dict = {"episodes": len(rows), **skipped, "goals": texts,
                    "voc_text": _mean([voc(r["values"][:, r["goal"]]) for r in ok]),
                    "voc_image": _mean([voc(r["image"]) for r in ok]), "voc_per_task": per_task}
    if labelled:
        result["successful_episodes"] = len(ok)
    if not ok:
        notes.append("no successful episodes: VOC and goal accuracy need demonstrations")
    if len(texts) < 2:
        notes.append(f"one goal text ({texts[0]!r}) in the data: goal accuracy, correct - random goal and "
                     f"voc_other_text need at least two")
    result.update(goal_accuracy=None, correct_minus_random=None, voc_other_text=None)
    if ok and len(texts) >= 2:
        result["voc_other_text"] = _mean([voc(r["values"][:, j]) for r in ok for j in range(len(texts))
                                          if j != r["goal"]])
    if ok:
        confusion = goal_confusion(np.stack([r["values"][-1] for r in ok]), [r["goal"] for r in ok])
        result.update(goal_accuracy=confusion["goal_accuracy"], correct_minus_random=confusion["correct_minus_random"])
        if len(texts) >= 2:
            result["confusion"] = confusion["confusion"].tolist()
    if labelled:
        aucs, aucs_summed, weights = [], [], []
        for t in texts:
            mine = [r for r in rows if r["text"] == t]
            good = [r["values"][:, r["goal"]] for r in mine if r["success"]]
            bad = [r["values"][:, r["goal"]] for r in mine if not r["success"]]
            if good and bad:
                aucs.append(roc_auc([v[-1] for v in good], [v[-1] for v in bad]))
                aucs_summed.append(roc_auc([v[-1] - v[0] for v in good], [v[-1] - v[0] for v in bad]))
                weights.append(len(good) * len(bad))
        result["success_auc"] = float(np.average(aucs, weights=weights)) if aucs else None
        result["success_auc_summed_reward"] = float(np.average(aucs_summed, weights=weights)) if aucs else None
        kinds = sorted({r["kind"] for r in rows if not r["success"] and r["kind"]})
        if kinds:  # random actions are an easy failure; another task's expert is the hard one
            result["success_auc_by_failure_kind"] = {kind: _failure_auc(rows, texts, kind) for kind in kinds}
        if not aucs:
            why = ("no failed episodes" if len(ok) == len(rows) else "no successful episodes" if not ok
                   else "no instruction has both successful and failed episodes")
            notes.append(f"success AUC: {why}")
    if para_emb is not None and ok:
        source = {p: t for t, ps in paraphrases.items() for p in ps}
        hits, vocs = [], []
        for r in ok:
            final = r["paraphrase_values"][-1]
            rivals = [i for i, p in enumerate(para_texts) if source[p] != r["text"]]
            for p in paraphrases.get(r["text"], []):
                j = para_texts.index(p)
                if rivals:
                    hits.append(bool(final[j] > final[rivals].max()))
                vocs.append(voc(r["paraphrase_values"][:, j]))
        result["paraphrase_goal_accuracy"] = _mean(hits)
        result["paraphrase_voc_text"] = _mean(vocs)
    result["notes"] = notes
    result["curves"] = [{"episode": r["episode"], "text": r["text"], "success": r["success"],
                         "value_text": r["values"][:, r["goal"]].tolist(),
                         "value_image": None if r["image"] is None else r["image"].tolist(),
                         "image_goal": r["image_goal"]}
                        for r in rows]
    return result


def _task_goal_images(model, dataset) -> dict[str, tuple[int, torch.Tensor]]:
    """{task text: (episode, embedding of its last frame)} of each task's first successful episode: the
    image goal a failed episode of that task is scored against."""
    firsts: dict[str, int] = {}
    for ep in dataset.episodes:
        if ep.length > 0 and ep.success is not False and ep.text not in firsts:
            firsts[ep.text] = ep.index
    frames = [dataset.read_frames(i, [dataset.episodes[i].length - 1])[0] for i in firsts.values()]  # by position
    if not frames:
        return {}
    z = encode_frames(model, np.stack(frames))
    return {text: (i, z[k:k + 1]) for k, (text, i) in enumerate(firsts.items())}


def _no_frames(indices: Sequence[int], limit: int = 20) -> str:
    """"episode 3 has no frames", "episodes 3, 7 have no frames" (the first `limit` numbers, then how many more)."""
    shown = ", ".join(str(i) for i in indices[:limit]) + (f" and {len(indices) - limit} more"
                                                          if len(indices) > limit else "")
    return f"episode {shown} has no frames" if len(indices) == 1 else f"episodes {shown} have no frames"


def _failure_auc(rows: list[dict], texts: list[str], kind: str) -> float | None:
    """Success AUC of the final value against the failed episodes of one kind, per instruction, weighted."""
    aucs, weights = [], []
    for t in texts:
        good = [r["values"][-1, r["goal"]] for r in rows if r["text"] == t and r["success"]]
        bad = [r["values"][-1, r["goal"]] for r in rows if r["text"] == t and not r["success"] and r["kind"] == kind]
        if good and bad:
            aucs.append(roc_auc(good, bad))
            weights.append(len(good) * len(bad))
    return float(np.average(aucs, weights=weights)) if aucs else None


def format_evaluation(result: dict) -> list[str]:
    """The printout of `liv eval-reward`: one metric per line, unmeasurable ones as '-', then the notes."""
    lines = [f"{'metric':<28} value"]
    for key in SCALARS:
        if key in result:
            v = result[key]
            lines.append(f"{key:<28} " + ("-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)))
    for kind, v in result.get("success_auc_by_failure_kind", {}).items():
        lines.append(f"  success_auc vs {kind} failures{'':<{max(0, 12 - len(kind))}} "
                     + ("-" if v is None else f"{v:.3f}"))
    for task, v in result.get("voc_per_task", {}).items():
        lines.append(f"  voc_text  {task[:40]:<40} {v:+.3f}")
    lines += [f"note: {n}" for n in result.get("notes", [])]
    return lines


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


def score_video(model, clip, out: str | Path, *, text: str | None = None, goal_image: Any = None,
                goal_image_path: str | Path | None = None, units: str = "similarity", fps: float = 30.0,
                animate: bool = False, model_name: str = "") -> dict:
    """`liv reward`: values and rewards of one clip (a `data.Clip`, or a video file / frame folder path)
    against a text and/or image goal, written to OUT as values.csv, values.json, reward_curve.png (and
    reward_curve.gif with `animate`). Rewards follow `reward.REWARD_CONVENTION`: row t of values.csv
    holds next.reward = S(t+1) − S(t), empty on the last frame. `fps` is used when the clip has none.
    Returns the values.json content."""
    from .data import Clip, read_clip
    from .plots import reward_animation, reward_curve
    from .reward import REWARD_CONVENTION, potential_rewards

    if not isinstance(clip, Clip):
        clip = read_clip(clip)
    out, frames = Path(out), clip.frames
    values = RewardModel(model, text=text, image=goal_image, units=units).values_all(frames)
    rewards = {n: potential_rewards(v) for n, v in values.items()}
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
    summary = {**clip.source, "name": clip.name, "model": model_name, "units": units,
               "gamma": float(model.gamma), "fps": fps, "text": text,
               "goal_image": None if goal_image_path is None else str(goal_image_path),
               "reward_convention": REWARD_CONVENTION,
               "values": {n: v.tolist() for n, v in values.items()},
               "rewards": {n: r.tolist() for n, r in rewards.items()}}
    atomic_write_text(out / "values.json", json.dumps(summary, indent=1) + "\n")
    thumbs = [frames[i] for i in np.linspace(0, len(frames) - 1, min(6, len(frames))).astype(int)]
    labels = {"text": f'text goal: "{text}"', "image": "image goal"}
    reward_curve(values, thumbs, out / "reward_curve.png", labels=labels, title=clip.name)
    if animate:
        reward_animation(values, frames, out / "reward_curve.gif", fps=max(1, round(min(fps, 15))))
    return summary


def episode_embeddings(model, dataset, *, batch_size: int = 64, progress: bool = True,
                       desc: str = "embed") -> Iterator[tuple[Any, np.ndarray]]:
    """Each episode of `dataset`, in order, with its frames' image embeddings ((T, D) float32, CPU):
    the one loop behind `liv embed` and the BC embedding cache."""
    from tqdm.auto import tqdm

    for ep in tqdm(dataset.episodes, desc=desc, unit="episode", disable=not progress):
        yield ep, encode_frames(model, dataset.read_frames(ep.index, range(ep.length)), batch_size).cpu().numpy()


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
