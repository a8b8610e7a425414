"""RewardModel: LIV values and potential-based rewards for frames, against a text and/or image goal."""

from __future__ import annotations

import contextlib
from typing import Any, Iterator, Sequence

import numpy as np
import torch

from .model import LIVModel
from .transforms import frames_to_tensor

DEFAULT_BATCH = 64
_TRIM_EVERY = 32  # batches

REWARD_CONVENTION = ("reward[t] = value[t+1] - value[t]: the reward of the transition from frame t to frame t+1 "
                     "(potential-shaped, RL's convention); the last frame of an episode starts no transition "
                     "and has no reward")
"""The one reward convention of open-liv, written into every file that holds rewards."""


def potential_rewards(values: Any) -> np.ndarray:
    """Per-transition rewards of per-frame values, in `REWARD_CONVENTION`: (T,) values -> (T-1,) rewards,
    entry t = values[t+1] - values[t]."""
    values = np.asarray(values)
    if values.ndim != 1:
        raise ValueError(f"values must be one per frame, shape (T,); got {values.shape}")
    return values[1:] - values[:-1]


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


@contextlib.contextmanager
def inference(model: LIVModel) -> Iterator[LIVModel]:
    """Eval mode (BatchNorm running statistics) and no autograd; the caller's train/eval mode is restored."""
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode():
            yield model
    finally:
        model.train(was_training)


def iter_embeddings(model: LIVModel, frames: Any, batch_size: int = DEFAULT_BATCH) -> Iterator[torch.Tensor]:
    """(b,D) image embeddings batch by batch (eval mode, no autograd), streaming any iterable of frames
    with bounded memory."""
    with inference(model):
        for k, batch in enumerate(iter_batches(frames, batch_size)):
            if k and k % _TRIM_EVERY == 0:
                _release_freed_memory()
            yield model.encode_image(batch)


def encode_frames(model: LIVModel, frames: Any, batch_size: int = DEFAULT_BATCH) -> torch.Tensor:
    """(T,D) float32 image embeddings of frames (any layout `encode_image` takes, or an iterable of
    frames), encoded in batches in eval mode; the model's train/eval mode is restored."""
    parts = list(iter_embeddings(model, frames, batch_size))
    if not parts:
        raise ValueError("no frames given")
    return torch.cat(parts)


def goal_keys(kind: str, count: int) -> list[str]:
    """The names of `count` goals of one kind ("text" or "image"): the kind itself for one goal (the
    names of a single-goal run: values.csv's `value_text`), numbered from 1 in the order given for
    several (`text_1`, `text_2`, ...)."""
    return [kind] if count == 1 else [f"{kind}_{k}" for k in range(1, count + 1)]


class RewardModel:
    """Values S(frame, goal) and rewards S(t+1) − S(t) (`REWARD_CONVENTION`) of a LIV model for one text
    and/or image goal.

    The model runs in eval mode on its fast inference path; goal embeddings are computed once.
    `units="value"` scales by 1/(1 − γ) (the paper's eq. 2). `RewardModel.of_goals` scores several
    texts and images in one pass over the frames.
    """

    def __init__(self, model: LIVModel, text: str | None = None, image: Any = None, *,
                 units: str = "similarity", batch_size: int = DEFAULT_BATCH):
        self._set_goals(model, [] if text is None else [text], [] if image is None else [image], units, batch_size)
        self.text = text

    @classmethod
    def of_goals(cls, model: LIVModel, texts: Sequence[str] = (), images: Sequence[Any] = (), *,
                 units: str = "similarity", batch_size: int = DEFAULT_BATCH) -> "RewardModel":
        """Several goals at once, each encoded once and all scored in one pass over the frames; named
        by `goal_keys` ("text" and "image" for one of a kind, as `RewardModel(text=, image=)`)."""
        self = cls.__new__(cls)
        self._set_goals(model, list(texts), list(images), units, batch_size)
        self.text = texts[0] if len(texts) == 1 else None
        return self

    def _set_goals(self, model: LIVModel, texts: list[str], images: list[Any], units: str, batch_size: int) -> None:
        if not texts and not images:
            raise ValueError("a RewardModel needs a goal: text=..., image=... or both")
        if units not in ("similarity", "value"):
            raise ValueError(f"units must be 'similarity' or 'value'; got {units!r}")
        self.model = model
        self.units, self.batch_size = units, batch_size
        self.goals: dict[str, torch.Tensor] = {}
        with inference(model):
            for key, text in zip(goal_keys("text", len(texts)), texts):
                # one text at a time, as a single-goal run encodes it: the same values to the last bit
                self.goals[key] = model.encode_text([text])
            for key, image in zip(goal_keys("image", len(images)), images):
                goal = frames_to_tensor(image)
                if goal.shape[0] != 1:
                    raise ValueError(f"the goal image must be one frame (H,W,3) or (3,H,W); got {goal.shape[0]} frames")
                self.goals[key] = model.encode_image(goal)
        self.primary = next(iter(self.goals))

    @property
    def scale(self) -> float:
        return 1.0 / (1.0 - self.model.gamma) if self.units == "value" else 1.0

    def values_all(self, frames: Any) -> dict[str, np.ndarray]:
        """Per-frame values against every goal: {"text": (T,), "image": (T,)} (named by `goal_keys`)."""
        out: dict[str, list[np.ndarray]] = {name: [] for name in self.goals}
        for z in iter_embeddings(self.model, frames, self.batch_size):
            for name, goal in self.goals.items():
                out[name].append((self.model.similarity(z, goal) * self.scale).cpu().numpy())
        if not out[self.primary]:
            raise ValueError("no frames given")
        return {name: np.concatenate(parts) for name, parts in out.items()}

    def values(self, frames: Any) -> np.ndarray:
        """(T,) values against the text goal (or the image goal when there is no text)."""
        return self.values_all(frames)[self.primary]

    def rewards(self, frames: Any) -> np.ndarray:
        """(T−1,) potential-based rewards in `REWARD_CONVENTION`: entry t = value(t+1) − value(t)."""
        return potential_rewards(self.values(frames))


def transition_rewards(model: LIVModel, frames: Any, next_frames: Any, texts: Sequence[str], *,
            units: str = "similarity", batch_size: int = DEFAULT_BATCH) -> np.ndarray:
    """Rewards S(next, text) − S(frame, text) for a batch of transitions (a dataset or replay buffer),
    each with its own instruction; each distinct text is encoded once."""
    if len(texts) != len(frames) or len(next_frames) != len(frames):
        raise ValueError(f"frames, next_frames and texts must have one entry per transition; got "
                         f"{len(frames)}, {len(next_frames)}, {len(texts)}")
    unique = sorted(set(texts))
    scale = 1.0 / (1.0 - model.gamma) if units == "value" else 1.0
    out = []
    with inference(model):
        goal = model.encode_text(unique)
        index = torch.tensor([unique.index(t) for t in texts], device=goal.device)
        for start in range(0, len(texts), batch_size):
            sl = slice(start, start + batch_size)
            g = goal[index[sl]]
            now = model.similarity(model.encode_image(frames[sl]), g)
            nxt = model.similarity(model.encode_image(next_frames[sl]), g)
            out.append(((nxt - now) * scale).cpu().numpy())
    return np.concatenate(out)


relabel = transition_rewards
"""The old name of `transition_rewards` (`open_liv.relabel`): not to be confused with `relabelling`,
the `liv relabel` job over a whole dataset."""
