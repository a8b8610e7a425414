"""The dataset interface every format implements: a list of episodes with frame access."""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np


class DatasetError(ValueError):
    """A dataset, an episode or a file that cannot be read as it should; the message names it."""


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a dataset, found by a reader or by `check_dataset`."""

    message: str
    path: str = ""
    episode: int | None = None

    def __str__(self) -> str:
        where = f"episode {self.episode}: " if self.episode is not None else ""
        return f"{where}{self.path + ': ' if self.path else ''}{self.message}"


@dataclass
class Episode:
    """One annotated video: its length, text and optional per-frame fields (action, state, success)."""

    index: int
    length: int
    text: str
    source: str
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    kind: str | None = None
    """How the episode was made, where the dataset records it (the MetaWorld demos: expert, random,
    other-expert)."""

    @property
    def success(self) -> bool | None:
        """An episode succeeded when any of its frames has the `success` flag (None: unknown)."""
        flags = self.fields.get("success")
        return None if flags is None else bool(np.any(flags))


class VideoDataset(abc.ABC):
    """A list of episodes; `read_frames` returns uint8 (N,H,W,3) frames of one episode."""

    format: str = "?"

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.episodes: list[Episode] = []
        self.problems: list[Problem] = []  # found while opening; `liv data check` finds more

    def __len__(self) -> int:
        return len(self.episodes)

    def __getitem__(self, i: int) -> Episode:
        return self.episodes[i]

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.root)!r}, {len(self)} episodes)"

    @property
    def fps(self) -> float | None:
        """Frames per second where the format knows it."""
        return None

    def text_at(self, episode: int, frame: int) -> str:
        """The text of a sample whose text frame is `frame` (LeRobot: that frame's task)."""
        return self.episodes[episode].text

    def read_frames(self, episode: int, indices: Sequence[int]) -> np.ndarray:
        """Frames `indices` of `episode` as uint8 (N,H,W,3), in the order given; repeats decoded once."""
        ep = self.episodes[episode]
        indices = [int(i) for i in indices]
        bad = [i for i in indices if not 0 <= i < ep.length]
        if bad:
            raise DatasetError(f"{ep.source}: episode {episode} has {ep.length} frames; asked for frame {bad[0]}")
        unique = sorted(set(indices))
        frames = self._read_unique(episode, unique)
        if len(frames) != len(unique):
            raise DatasetError(f"{ep.source}: episode {episode}: got {len(frames)} frames for {len(unique)} indices")
        position = {i: k for k, i in enumerate(unique)}
        return np.stack([frames[position[i]] for i in indices])

    @abc.abstractmethod
    def _read_unique(self, episode: int, indices: list[int]) -> list[np.ndarray]:
        """Decode sorted, distinct frame indices of one episode."""


def read_image(path: Path, episode: int | None = None) -> np.ndarray:
    """An image file as uint8 (H,W,3); a missing or corrupt file is a DatasetError naming it."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            return np.asarray(image.convert("RGB"))
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: frame file missing"
                           + (f" (episode {episode})" if episode is not None else "")) from e
    except (UnidentifiedImageError, OSError, SyntaxError) as e:
        raise DatasetError(f"{path}: corrupt image ({e})"
                           + (f" (episode {episode})" if episode is not None else "")) from e
