"""Frozen-encoder embeddings of every frame of a dataset, computed once and cached on disk.

The cache key holds everything an embedding depends on: the weights' hash, the dataset (its path,
episode lengths and texts, and the size and modification time of its files), the preprocessing (the
model's input size), the precision and the inference backend. A change to any of them is a new key,
so a stale cache is never read.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from ..jobs import atomic_path, atomic_write_json

CACHE_VERSION = 1  # bump when what is stored (or how frames are read) changes


def cache_root() -> Path:
    """$OPEN_LIV_CACHE/embeddings (default ~/.cache/open_liv/embeddings)."""
    from ..weights import cache_dir

    return cache_dir() / "embeddings"


def dataset_signature(dataset) -> dict:
    """What identifies a dataset's frames: path, camera, episodes, and its files' sizes and times."""
    root = Path(dataset.root).resolve()
    files = sorted(p for p in (root.rglob("*") if root.is_dir() else [root]) if p.is_file())
    stats = hashlib.sha256()
    for p in files:
        st = p.stat()
        stats.update(f"{p.relative_to(root) if root.is_dir() else p.name}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    episodes = hashlib.sha256(json.dumps([[ep.length, ep.text] for ep in dataset.episodes]).encode())
    return {"root": str(root), "format": dataset.format, "camera": getattr(dataset, "camera", None),
            "episodes": episodes.hexdigest()[:24], "files": stats.hexdigest()[:24]}


def embedding_key(model, dataset) -> dict:
    from ..modelspec import model_fingerprint

    identity = model_fingerprint(model)
    return {"version": CACHE_VERSION, "arch": identity["arch"], "weights": identity["weights"],
            "image_size": identity["image_size"], "precision": identity["autocast"] or "float32",
            "backend": identity["backend"], "device": identity["device"], "dataset": dataset_signature(dataset)}


def dataset_embeddings(model, dataset, *, cache: str | os.PathLike | None = None, batch_size: int = 64,
                       progress: bool = True) -> tuple[np.ndarray, dict]:
    """(frames, D) float32 image embeddings of every frame of every episode, in episode order, and the
    cache entry's key. Read from the cache when its key matches, else computed and written atomically."""
    from ..evaluation import episode_embeddings

    key = embedding_key(model, dataset)
    name = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:32]
    folder = Path(cache) if cache is not None else cache_root()
    path = folder / f"{name}.npy"
    total = sum(ep.length for ep in dataset.episodes)
    if path.is_file():
        try:
            z = np.load(path, mmap_mode="r")
        except (ValueError, OSError) as e:  # cut short: computed again and rewritten
            import logging

            logging.getLogger("open_liv").warning(f"{path}: unreadable embedding cache ({e}); computing it again")
            z = None
        if z is not None and z.shape == (total, model.embed_dim):
            return np.asarray(z), key
    parts = [z for _, z in episode_embeddings(model, dataset, batch_size=batch_size, progress=progress,
                                              desc="embed frames")]
    z = np.concatenate(parts).astype(np.float32)
    folder.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, z)
    atomic_write_json(path.with_suffix(".json"), key)
    return z, key
