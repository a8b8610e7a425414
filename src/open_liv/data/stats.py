"""Feature statistics as LeRobot (0.6.1) writes them: per episode min, max, mean, std, count and the
quantiles q01, q10, q50, q90, q99; a dataset's are the episodes' aggregated as LeRobot aggregates them
(min of mins, max of maxes, count-weighted mean, pooled std, count-weighted mean of each quantile).

Quantiles here are exact (numpy's linear method; for uint8 frames, the same from a per-channel
histogram), where LeRobot approximates them from a 5000-bin histogram; the keys and shapes are LeRobot's:
a vector feature (D,), a frame feature (3,1,1) on [0,1] pixel values.
"""

from __future__ import annotations

import numpy as np

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


def vector_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """Statistics of one episode's (T,) or (T,D) values over their finite entries (NaN and inf are left
    out, as a reward with no transition is); an episode with none gives zeros with count 0."""
    values = np.asarray(values, dtype=np.float64)
    values = values.reshape(len(values), -1) if values.ndim != 2 else values
    finite = np.isfinite(values).all(axis=1)
    kept = values[finite]
    if not len(kept):
        zeros = np.zeros(values.shape[1])
        return {"min": zeros, "max": zeros, "mean": zeros, "std": zeros, "count": np.array([0]),
                **{k: zeros for k in QUANTILES}}
    return {"min": kept.min(axis=0), "max": kept.max(axis=0), "mean": kept.mean(axis=0), "std": kept.std(axis=0),
            "count": np.array([len(kept)]),
            **{k: np.quantile(kept, q, axis=0) for k, q in QUANTILES.items()}}


class FrameStats:
    """Per-channel statistics of uint8 (T,H,W,3) frames on [0,1], accumulated episode by episode as
    256-bin histograms (exact for 8-bit pixels, bounded memory)."""

    def __init__(self) -> None:
        self.hist = np.zeros((3, 256), np.int64)
        self.frames = 0

    def update(self, frames: np.ndarray) -> None:
        for c in range(3):
            self.hist[c] += np.bincount(frames[..., c].ravel(), minlength=256)
        self.frames += len(frames)

    def stats(self) -> dict[str, np.ndarray]:
        levels = np.arange(256) / 255.0
        out: dict[str, list] = {k: [] for k in ("min", "max", "mean", "std", *QUANTILES)}
        for hist in self.hist:
            n = hist.sum()
            seen = np.flatnonzero(hist)
            mean = float((hist * levels).sum() / n)
            out["min"].append(levels[seen[0]])
            out["max"].append(levels[seen[-1]])
            out["mean"].append(mean)
            out["std"].append(float(np.sqrt((hist * (levels - mean) ** 2).sum() / n)))
            cumulative = np.cumsum(hist)
            for key, q in QUANTILES.items():  # numpy's linear quantile of the expanded pixel values
                rank = q * (n - 1)
                low, high = (levels[np.searchsorted(cumulative, r, side="right")] for r in (np.floor(rank),
                                                                                          np.ceil(rank)))
                out[key].append(low + (high - low) * (rank - np.floor(rank)))
        stats = {k: np.asarray(v, np.float64).reshape(3, 1, 1) for k, v in out.items()}
        return {**stats, "count": np.array([self.frames])}


def aggregate(per_episode: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """A dataset's statistics of one feature from its episodes', as LeRobot's `aggregate_feature_stats`."""
    kept = [s for s in per_episode if int(np.asarray(s["count"]).sum()) > 0]
    if not kept:
        return per_episode[0] if per_episode else vector_stats(np.zeros((0, 1)))
    counts = np.stack([np.asarray(s["count"], np.float64) for s in kept])
    means = np.stack([s["mean"] for s in kept])
    weights = counts.reshape(counts.shape + (1,) * (means.ndim - counts.ndim))
    total = counts.sum(axis=0)
    mean = (means * weights).sum(axis=0) / total
    variance = ((np.stack([s["std"] for s in kept]) ** 2 + (means - mean) ** 2) * weights).sum(axis=0) / total
    out = {"min": np.min(np.stack([s["min"] for s in kept]), axis=0),
           "max": np.max(np.stack([s["max"] for s in kept]), axis=0),
           "mean": mean, "std": np.sqrt(variance), "count": total.astype(np.int64)}
    for key in QUANTILES:
        out[key] = (np.stack([s[key] for s in kept]) * weights).sum(axis=0) / total
    return out


def to_json(stats: dict[str, np.ndarray]) -> dict[str, list]:
    """Statistics as the lists of meta/stats.json."""
    return {k: np.asarray(v).tolist() for k, v in stats.items()}
