"""RewardModel: LIV values and potential-based rewards for frames, against a text and/or image goal."""

from __future__ import annotations

from typing import Any, Iterable, Iterator, Sequence

import numpy as np
import torch

from .model import LIVModel, frames_to_tensor

DEFAULT_BATCH = 64
_TRIM_EVERY = 32  # batches


def _release_freed_memory() -> None:
    """Hand freed heap pages back to the OS. glibc keeps one arena per thread, and the decoder's and
    torch's threads fragment them, so a long stream's resident memory creeps up without this."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def iter_batches(frames: Any, batch_size: int) -> Iterator[Any]:
    """Split frames into batches: arrays/tensors are sliced; any other iterable is consumed lazily
    (one frame or one chunk of frames at a time), so long videos stream with bounded memory."""
    if isinstance(frames, (np.ndarray, torch.Tensor)):
        if frames.ndim == 3:
            frames = frames[None]
        for i in range(0, len(frames), batch_size):
            yield frames[i:i + batch_size]
        return
    pending: list[np.ndarray] = []
    count = 0
    for item in frames:
        item = np.asarray(item)
        chunk = item[None] if item.ndim == 3 else item
        pending.append(chunk)
        count += len(chunk)
        while count >= batch_size:
            stacked = np.concatenate(pending)
            yield stacked[:batch_size]
            rest = stacked[batch_size:]
            pending, count = ([rest] if len(rest) else []), len(rest)
    if count:
        yield np.concatenate(pending)


class RewardModel:
    """Values S(frame, goal) and rewards S(t+1) − S(t) of a LIV model for one text and/or image goal.

    The model runs in eval mode on its fast inference path; goal embeddings are computed once.
    `units="value"` scales by 1/(1 − γ) (the paper's eq. 2).
    """

    def __init__(self, model: LIVModel, text: str | None = None, image: Any = None, *,
                 units: str = "similarity", batch_size: int = DEFAULT_BATCH):
        if text is None and image is None:
            raise ValueError("a RewardModel needs a goal: text=..., image=... or both")
        if units not in ("similarity", "value"):
            raise ValueError(f"units must be 'similarity' or 'value'; got {units!r}")
        self.model = model.eval()
        self.units, self.batch_size = units, batch_size
        self.goals: dict[str, torch.Tensor] = {}
        with torch.inference_mode():
            if text is not None:
                self.goals["text"] = model.encode_text([text])
            if image is not None:
                goal = frames_to_tensor(image)
                if goal.shape[0] != 1:
                    raise ValueError(f"the goal image must be one frame (H,W,3) or (3,H,W); got {goal.shape[0]} frames")
                self.goals["image"] = model.encode_image(goal)
        self.text, self.primary = text, "text" if text is not None else "image"

    @property
    def scale(self) -> float:
        return 1.0 / (1.0 - self.model.gamma) if self.units == "value" else 1.0

    def values_all(self, frames: Any) -> dict[str, np.ndarray]:
        """Per-frame values against every goal: {"text": (T,), "image": (T,)}."""
        out: dict[str, list[np.ndarray]] = {name: [] for name in self.goals}
        with torch.inference_mode():
            for k, batch in enumerate(iter_batches(frames, self.batch_size)):
                if k and k % _TRIM_EVERY == 0:
                    _release_freed_memory()
                z = self.model.encode_image(batch)
                for name, goal in self.goals.items():
                    out[name].append((self.model.similarity(z, goal) * self.scale).cpu().numpy())
        if not out[self.primary]:
            raise ValueError("no frames given")
        return {name: np.concatenate(parts) for name, parts in out.items()}

    def values(self, frames: Any) -> np.ndarray:
        """(T,) values against the text goal (or the image goal when there is no text)."""
        return self.values_all(frames)[self.primary]

    def rewards(self, frames: Any) -> np.ndarray:
        """(T−1,) potential-based rewards: value(t+1) − value(t)."""
        return np.diff(self.values(frames))


@torch.inference_mode()
def relabel(model: LIVModel, frames: Any, next_frames: Any, texts: Sequence[str], *,
            units: str = "similarity", batch_size: int = DEFAULT_BATCH) -> np.ndarray:
    """Rewards S(next, text) − S(frame, text) for a batch of transitions (a dataset or replay buffer),
    each with its own instruction; each distinct text is encoded once."""
    model.eval()
    if len(texts) != len(frames) or len(next_frames) != len(frames):
        raise ValueError(f"frames, next_frames and texts must have one entry per transition; got "
                         f"{len(frames)}, {len(next_frames)}, {len(texts)}")
    unique = sorted(set(texts))
    goal = model.encode_text(unique)
    index = torch.tensor([unique.index(t) for t in texts], device=goal.device)
    scale = 1.0 / (1.0 - model.gamma) if units == "value" else 1.0
    out = []
    for start in range(0, len(texts), batch_size):
        sl = slice(start, start + batch_size)
        g = goal[index[sl]]
        now = model.similarity(model.encode_image(frames[sl]), g)
        nxt = model.similarity(model.encode_image(next_frames[sl]), g)
        out.append(((nxt - now) * scale).cpu().numpy())
    return np.concatenate(out)


def read_video(path: str) -> Iterable[np.ndarray]:
    """Frames of an mp4/webm file or of a folder of images (sorted by name), one at a time."""
    from pathlib import Path

    from .data.base import DatasetError, read_image

    p = Path(path)
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.suffix.lower() in (".png", ".jpg", ".jpeg"))
        if not files:
            raise DatasetError(f"{p}: no .png/.jpg frames in this folder")
        return (read_image(f) for f in files)
    if not p.exists():
        raise DatasetError(f"{p}: no such video file or frame folder")

    def frames() -> Iterator[np.ndarray]:
        import av

        try:
            with av.open(str(p)) as container:
                for frame in container.decode(video=0):
                    yield frame.to_ndarray(format="rgb24")
        except av.error.FFmpegError as e:
            raise DatasetError(f"{p}: unreadable video ({e})") from e

    return frames()
