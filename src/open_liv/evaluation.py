"""Evaluation, the pure part: a reward model's values and their quality metrics over a dataset, and
its per-episode embeddings; nothing here writes a file (the jobs that do are in `scoring`).

`evaluate_dataset` scores a reward model on a (held-out) dataset with the pure metrics of `metrics`;
`episode_embeddings` is the loop behind `liv embed` and the BC embedding cache. Every loop runs the
model in eval mode through `reward.encode_frames` and restores the caller's mode.
"""

from __future__ import annotations

import logging
from typing import Any, Iterator, Sequence

import numpy as np
import torch

from .metrics import goal_confusion, roc_auc, voc
from .reward import encode_frames, inference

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


def episode_embeddings(model, dataset, *, batch_size: int = 64, progress: bool = True,
                       desc: str = "embed") -> Iterator[tuple[Any, np.ndarray]]:
    """Each episode of `dataset`, in order, with its frames' image embeddings ((T, D) float32, CPU):
    the one loop behind `liv embed` and the BC embedding cache."""
    from tqdm.auto import tqdm

    for ep in tqdm(dataset.episodes, desc=desc, unit="episode", disable=not progress):
        yield ep, encode_frames(model, dataset.read_frames(ep.index, range(ep.length)), batch_size).cpu().numpy()


_MOVED = {"save_evaluation", "score_video", "embed_dataset"}


def __getattr__(name: str):
    if name in _MOVED:  # the part that writes files is a job now: say where it went
        raise AttributeError(f"open_liv.evaluation.{name} moved to open_liv.scoring.{name} (the evaluation that "
                             f"writes files and figures is a job; this module only computes)")
    raise AttributeError(f"module 'open_liv.evaluation' has no attribute {name!r}")
