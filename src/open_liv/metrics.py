"""Reward-quality metrics: value-order correlation, goal confusion, success-vs-failure AUC."""

from __future__ import annotations

from typing import Sequence

import numpy as np


def _ranks(x: np.ndarray) -> np.ndarray:
    """Average ranks (ties share their mean rank), as Spearman's correlation needs."""
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x), dtype=np.float64)
    sorted_x = x[order]
    i = 0
    while i < len(x):
        j = i
        while j + 1 < len(x) and sorted_x[j + 1] == sorted_x[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2.0
        i = j + 1
    return ranks


def voc(values: Sequence[float]) -> float:
    """Value-order correlation (GVL, 2024): Spearman correlation of values with frame index.

    1 for values that rise frame by frame, −1 for falling ones, 0 for a constant curve.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1:
        raise ValueError(f"values must be one curve (T,); got shape {v.shape}")
    if len(v) < 2 or np.ptp(v) == 0:
        return 0.0
    r = _ranks(v)
    t = np.arange(len(v), dtype=np.float64)
    r, t = r - r.mean(), t - t.mean()
    return float((r * t).sum() / np.sqrt((r * r).sum() * (t * t).sum()))


def roc_auc(positive: Sequence[float], negative: Sequence[float]) -> float:
    """Probability that a positive scores above a negative (ties count half): the ROC-AUC."""
    pos, neg = np.asarray(positive, dtype=np.float64), np.asarray(negative, dtype=np.float64)
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    greater = (pos[:, None] > neg[None, :]).sum()
    ties = (pos[:, None] == neg[None, :]).sum()
    return float((greater + 0.5 * ties) / (len(pos) * len(neg)))


def goal_confusion(scores: np.ndarray, true_goal: Sequence[int]) -> dict:
    """Goal confusion from a (videos, goals) score matrix (final values or summed rewards).

    Returns the accuracy of picking each video's true goal, the mean gap between the true goal's
    score and a random other goal's (the paper's "random goal" comparison), and the goals-by-goals
    confusion matrix of mean scores (row: the video's true goal, column: the goal scored).
    """
    scores = np.asarray(scores, dtype=np.float64)
    true_goal = np.asarray(true_goal)
    if scores.ndim != 2 or len(true_goal) != len(scores):
        raise ValueError(f"scores must be (videos, goals) with one true goal per video; got {scores.shape}, "
                         f"{len(true_goal)} labels")
    n_goals = scores.shape[1]
    rows = np.arange(len(scores))
    accuracy = float((scores.argmax(axis=1) == true_goal).mean())
    correct = scores[rows, true_goal]
    others = (scores.sum(axis=1) - correct) / max(n_goals - 1, 1)
    matrix = np.full((n_goals, n_goals), np.nan)
    for g in range(n_goals):
        if (true_goal == g).any():
            matrix[g] = scores[true_goal == g].mean(axis=0)
    return {"goal_accuracy": accuracy, "correct_minus_random": float((correct - others).mean()),
            "confusion": matrix}


def evaluate_dataset(model, dataset, *, paraphrases: dict[str, Sequence[str]] | None = None,
                     batch_size: int = 64, progress: bool = True) -> dict:
    """All reward-quality metrics of a model on a dataset (any format; use a held-out split).

    VOC (text goal, and image goal = the episode's last frame) on successful episodes (episodes with
    no success flags count as successful); goal confusion over the dataset's texts from final values;
    ROC-AUC of the final value and of the summed reward between successful and failed episodes of the
    same instruction. With `paraphrases` (instruction → unseen wordings), goal accuracy and VOC with
    each episode's instruction replaced by its paraphrases.
    """
    import torch
    from tqdm.auto import tqdm

    model.eval()
    texts = sorted({ep.text for ep in dataset.episodes})
    with torch.inference_mode():
        text_emb = model.encode_text(texts)
        paraphrases = {t: list(ps) for t, ps in (paraphrases or {}).items() if t in texts}
        para_texts = sorted({p for ps in paraphrases.values() for p in ps})
        para_emb = model.encode_text(para_texts) if para_texts else None
    rows = []
    for ep in tqdm(dataset.episodes, desc="eval-reward", unit="episode", disable=not progress):
        frames = dataset.read_frames(ep.index, range(ep.length))
        with torch.inference_mode():
            z = torch.cat([model.encode_image(frames[i:i + batch_size]) for i in range(0, len(frames), batch_size)])
            to_texts = model.similarity(z[:, None], text_emb[None]).cpu().numpy()  # (T, goals)
            to_last = model.similarity(z, z[-1:]).cpu().numpy()
            to_para = None if para_emb is None else model.similarity(z[:, None], para_emb[None]).cpu().numpy()
        rows.append({"episode": ep.index, "text": ep.text, "goal": texts.index(ep.text),
                     "success": True if ep.success is None else ep.success, "values": to_texts, "image": to_last,
                     "paraphrase_values": to_para})
    ok = [r for r in rows if r["success"]]
    voc_text = [voc(r["values"][:, r["goal"]]) for r in ok]
    voc_image = [voc(r["image"]) for r in ok]
    per_task = {t: float(np.mean([voc(r["values"][:, r["goal"]]) for r in ok if r["text"] == t]))
                for t in texts if any(r["text"] == t for r in ok)}
    result: dict = {"episodes": len(rows), "successful_episodes": len(ok), "goals": texts,
                    "voc_text": float(np.mean(voc_text)) if ok else float("nan"),
                    "voc_image": float(np.mean(voc_image)) if ok else float("nan"), "voc_per_task": per_task}
    if ok:
        confusion = goal_confusion(np.stack([r["values"][-1] for r in ok]), [r["goal"] for r in ok])
        result.update(goal_accuracy=confusion["goal_accuracy"], correct_minus_random=confusion["correct_minus_random"],
                      confusion=confusion["confusion"].tolist())
    aucs, aucs_summed, weights = [], [], []
    for t in texts:
        mine = [r for r in rows if r["text"] == t]
        good = [r["values"][:, r["goal"]] for r in mine if r["success"]]
        bad = [r["values"][:, r["goal"]] for r in mine if not r["success"]]
        if good and bad:
            aucs.append(roc_auc([v[-1] for v in good], [v[-1] for v in bad]))
            aucs_summed.append(roc_auc([v[-1] - v[0] for v in good], [v[-1] - v[0] for v in bad]))
            weights.append(len(good) * len(bad))
    result["success_auc"] = float(np.average(aucs, weights=weights)) if aucs else float("nan")
    result["success_auc_summed_reward"] = float(np.average(aucs_summed, weights=weights)) if aucs else float("nan")
    if para_emb is not None and ok:
        source = {p: t for t, ps in paraphrases.items() for p in ps}
        hits, vocs = [], []
        for r in ok:
            final = r["paraphrase_values"][-1]
            rivals = [i for i, p in enumerate(para_texts) if source[p] != r["text"]]
            for p in paraphrases.get(r["text"], []):
                j = para_texts.index(p)
                hits.append(not rivals or bool(final[j] > final[rivals].max()))
                vocs.append(voc(r["paraphrase_values"][:, j]))
        result["paraphrase_goal_accuracy"] = float(np.mean(hits)) if hits else float("nan")
        result["paraphrase_voc_text"] = float(np.mean(vocs)) if vocs else float("nan")
    result["curves"] = [{"episode": r["episode"], "text": r["text"], "success": r["success"],
                         "value_text": r["values"][:, r["goal"]].tolist(), "value_image": r["image"].tolist()}
                        for r in rows]
    return result


def save_evaluation(result: dict, dataset, out) -> list:
    """Write an `evaluate_dataset` result: metrics.json, curves.json, confusion.png and one reward-curve
    PNG per goal (its first successful episode, with five frames above). Returns the paths written."""
    import json
    from pathlib import Path

    from .plots import confusion_heatmap, reward_curve

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    curves = result.get("curves", [])
    scalars = {k: v for k, v in result.items() if k != "curves"}
    paths = [out / "metrics.json", out / "curves.json"]
    paths[0].write_text(json.dumps(scalars, indent=2) + "\n")
    paths[1].write_text(json.dumps(curves) + "\n")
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


def mean_progress_curve(curves: Sequence[dict], key: str, points: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std over successful episodes of one value curve (`value_text` or `value_image`), each
    resampled to `points` steps of normalised time and min-max scaled to [0, 1] (0: its lowest value)."""
    rows = []
    for c in curves:
        if not c["success"]:
            continue
        v = np.asarray(c[key], dtype=np.float64)
        v = np.interp(np.linspace(0, len(v) - 1, points), np.arange(len(v)), v)
        span = np.ptp(v)
        rows.append((v - v.min()) / span if span > 0 else np.zeros(points))
    if not rows:
        raise ValueError("no successful episodes to average")
    rows = np.stack(rows)
    return rows.mean(axis=0), rows.std(axis=0)
