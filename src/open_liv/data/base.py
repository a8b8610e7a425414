"""The dataset interface every format implements: a list of episodes with frame access."""

from __future__ import annotations

import abc
import json
import os
import re
import stat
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


def resolve_inside(root: Path, path: Path, what: str = "") -> Path:
    """`path` (as the reader forms it, `root / relative`: absolute, or relative to the working folder as
    `root` is) with every link resolved; a DatasetError when that lies outside `root` (links resolved
    too). The one rule for every file a dataset names: like tar and rsync, a reader never follows a
    template, a `..` or a link out of the tree it was given. `what` says where the path came from (e.g.
    "episode 3, data_path in meta/info.json")."""
    if "\x00" in str(path):  # no file system takes one; os.stat's "embedded null byte" names nothing
        where = f" ({what})" if what else ""
        raise DatasetError(f"{str(path)!r}{where} holds a null byte, which no file name can; fix the path where "
                           f"the dataset names it")
    real_root = Path(root).resolve()
    real = Path(path).resolve()
    if not real.is_relative_to(real_root):
        where = f" ({what})" if what else ""
        raise DatasetError(f"{path}{where} resolves to {real}, outside the dataset root {real_root}; datasets are "
                           f"read only inside their root: copy the files in")
    return real


_NOT_REGULAR = ((stat.S_ISFIFO, "a fifo (named pipe)"), (stat.S_ISCHR, "a character device"),
                (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISDIR, "a folder"))


def not_regular(path: str | os.PathLike) -> str | None:
    """What `path` is when it is there but is no regular file (links followed): "a fifo (named pipe)", "a
    character device", ...; None for a regular file or a missing one."""
    try:
        mode = os.stat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        return None
    except ValueError:  # a null byte in the name
        return "a name with a null byte"
    return next((kind for test, kind in _NOT_REGULAR if test(mode)), None if stat.S_ISREG(mode) else "no regular file")


def regular_file(path: str | os.PathLike) -> Path:
    """`path`, checked to be a regular file (links followed) before a reader opens it: the one rule for
    every file the readers open. Opening a fifo blocks until someone writes to it and a device such as
    /dev/zero never ends, so either is a DatasetError naming the file and what it is; a missing file is
    left to the caller (its FileNotFoundError)."""
    kind = not_regular(path)
    if kind is not None:
        raise DatasetError(f"{path}: {kind}, not a regular file; only regular files are read (a fifo waits for a "
                           f"writer, a device may never end): put the file itself there")
    return Path(path)


def read_json(path: Path) -> object:
    """A JSON metadata file's content; one that is missing, not a regular file, not UTF-8 text (a video
    linked in its place) or not valid JSON is a DatasetError naming it."""
    try:
        return json.loads(regular_file(path).read_text(encoding="utf-8"))
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: missing") from e
    except UnicodeDecodeError as e:
        raise DatasetError(f"{path}: not UTF-8 text, so not JSON (byte {e.start} is {e.object[e.start]:#04x}); "
                           f"is another file (a video, an image) linked or copied in its place?") from None
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: not valid JSON ({e})") from e


def read_jsonl(path: Path, needed: tuple[str, ...] = ()) -> list[tuple[int, dict]]:
    """(line number, object) of each non-blank line of a JSON-lines metadata file; each object must hold
    the keys `needed`. Refused as `read_json` refuses, and per line."""
    try:
        text = regular_file(path).read_text(encoding="utf-8")
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: missing") from e
    except UnicodeDecodeError as e:
        raise DatasetError(f"{path}: not UTF-8 text, so not JSON lines (byte {e.start} is "
                           f"{e.object[e.start]:#04x}); is another file (a video, an image) linked or copied in "
                           f"its place?") from None
    rows = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: line {n}: not valid JSON ({e.msg}); the file may be cut short") from None
        if not isinstance(row, dict):
            raise DatasetError(f"{path}: line {n}: expected a JSON object" + (f" with {', '.join(needed)}"
                                                                            if needed else ""))
        missing = [k for k in needed if row.get(k) is None]
        if missing:
            raise DatasetError(f"{path}: line {n}: missing {', '.join(missing)} (each line needs {', '.join(needed)})")
        rows.append((n, row))
    return rows


# Pillow modes whose samples have no agreed range (32-bit int from TIFF, float): scaling them would be a guess.
_UNSCALED_MODES = {"I": "32-bit integer", "F": "32-bit float"}
# Formats whose mode "I" holds 16-bit samples (0..65535): 16-bit grey PNG in older Pillow, 16-bit PGM/PPM.
_SIXTEEN_BIT_I_FORMATS = ("PNG", "PPM")


def _to_rgb(image, path: Path, where: str) -> np.ndarray:
    """uint8 (H,W,3) pixels of an open PIL image, whatever its mode; `where` ends an error's message."""
    mode = image.mode
    if mode.startswith("I;16") or (mode == "I" and image.format in _SIXTEEN_BIT_I_FORMATS):
        # 16-bit grey: keep the high byte (65535 -> 255); convert("RGB") would clip everything over 255 to white
        grey = (np.clip(np.asarray(image, dtype=np.int64), 0, 65535) >> 8).astype(np.uint8)
        return np.repeat(grey[..., None], 3, axis=-1)
    if mode in _UNSCALED_MODES:
        raise DatasetError(f"{path}: image mode {mode!r} ({_UNSCALED_MODES[mode]}) has no known range to scale to "
                           f"8 bits{where}; save it as 8-bit (or 16-bit) RGB or greyscale")
    if mode in ("RGBA", "LA", "PA", "RGBa", "La") or "transparency" in image.info:
        # composite onto black: a transparent pixel contributes nothing, as with premultiplied alpha; going
        # through RGBA also reads a palette's transparency without Pillow's warning
        try:
            rgba = np.asarray(image.convert("RGBA"), dtype=np.uint16)
        except ValueError as e:
            raise DatasetError(f"{path}: image mode {mode!r} cannot be read as RGB ({e}){where}; "
                               f"save it as RGB(A)") from e
        return ((rgba[..., :3] * rgba[..., 3:] + 127) // 255).astype(np.uint8)  # exact where alpha is 255
    try:
        return np.asarray(image.convert("RGB"))
    except ValueError as e:
        raise DatasetError(f"{path}: image mode {mode!r} cannot be read as RGB ({e}){where}; save it as RGB") from e


def read_image(path: Path, episode: int | None = None) -> np.ndarray:
    """An image file as uint8 (H,W,3); a missing, corrupt or unreadable file is a DatasetError naming it.

    16-bit grey is scaled to 8 bits (65535 -> 255); 32-bit integer and float images are refused by mode;
    transparent pixels (alpha, or a palette's or colour key's transparency) are composited onto black;
    other modes (1, L, P, CMYK, YCbCr, ...) are converted. An image over Pillow's decompression-bomb limit
    (2 x Image.MAX_IMAGE_PIXELS) is refused with its size; one over the warning limit is read, without the warning.
    """
    import warnings

    from PIL import Image, UnidentifiedImageError

    where = f" (episode {episode})" if episode is not None else ""
    try:
        with warnings.catch_warnings():
            # Pillow only warns between 1x and 2x its limit, and refuses above: read those, quietly, also
            # where warnings are errors
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(regular_file(path)) as image:
                return _to_rgb(image, path, where)
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: {'frame file' if episode is not None else 'image file'} missing{where}") from e
    except Image.DecompressionBombError as e:
        # Pillow gives the size only in its message ("Image size (N pixels) exceeds limit of M pixels, ...")
        found = re.search(r"\((\d+) pixels\)", str(e))
        size = f"{int(found.group(1)):,} pixels" if found else "too many pixels"
        raise DatasetError(f"{path}: {size}, over Pillow's decompression-bomb limit of "
                           f"{2 * Image.MAX_IMAGE_PIXELS:,}{where}; downscale it (a few megapixels is plenty)") from e
    except (UnidentifiedImageError, OSError, SyntaxError) as e:
        raise DatasetError(f"{path}: corrupt image ({e}){where}") from e
