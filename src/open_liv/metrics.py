"""Reward-quality metrics, as pure functions of values: value-order correlation, goal confusion,
success-vs-failure AUC, average progress curves. The inference loop that produces the values is in
`evaluation`."""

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
    confusion matrix of mean scores (row: the video's true goal, column: the goal scored). With fewer
    than two goals the accuracy and the gap are None: there is no other goal to tell apart.
    """
    scores = np.asarray(scores, dtype=np.float64)
    goal = np.asarray(true_goal)
    if scores.ndim != 2 or len(goal) != len(scores):
        raise ValueError(f"scores must be (videos, goals) with one true goal per video; got {scores.shape}, "
                         f"{len(goal)} labels")
    n_goals = scores.shape[1]
    matrix = np.full((n_goals, n_goals), np.nan)
    for g in range(n_goals):
        if (goal == g).any():
            matrix[g] = scores[goal == g].mean(axis=0)
    if n_goals < 2:  # nothing to confuse: a perfect accuracy here would say nothing about the model
        return {"goal_accuracy": None, "correct_minus_random": None, "confusion": matrix}
    rows = np.arange(len(scores))
    accuracy = float((scores.argmax(axis=1) == goal).mean())
    correct = scores[rows, goal]
    others = (scores.sum(axis=1) - correct) / (n_goals - 1)
    return {"goal_accuracy": accuracy, "correct_minus_random": float((correct - others).mean()),
            "confusion": matrix}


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
    stacked = np.stack(rows)
    return stacked.mean(axis=0), stacked.std(axis=0)
