"""Frame-folder and plain-video formats: the LIV manifest, EPIC-KITCHENS-100, mp4/webm + jsonl."""

from __future__ import annotations

import csv
import re
from pathlib import Path
from typing import Iterator

import numpy as np

from .base import DatasetError, Episode, Problem, VideoDataset, read_image, read_jsonl, regular_file, resolve_inside
from .video import VideoInfo, decode_indices, probe

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


class ManifestDataset(VideoDataset):
    """The original LIV layout: `manifest.csv` (directory, text, num_frames) over `0.png`/`0.jpg`... folders."""

    format = "liv-manifest"

    def __init__(self, root: str | Path):
        root = Path(root)
        manifest = root / "manifest.csv" if root.is_dir() else root
        super().__init__(manifest.parent)
        self.manifest = manifest
        self._frame_paths: list[list[Path]] = []
        try:
            with regular_file(manifest).open(newline="") as f:
                rows = list(csv.DictReader(f))
        except FileNotFoundError as e:
            raise DatasetError(f"{manifest}: missing") from e
        missing = {"directory", "text", "num_frames"} - set(rows[0] if rows else {})
        if not rows or missing:
            raise DatasetError(f"{manifest}: needs columns directory, text, num_frames"
                               + (f" (missing {sorted(missing)})" if rows else " (no rows)"))
        for i, row in enumerate(rows):
            folder = Path(row["directory"])
            folder = folder if folder.is_absolute() else self.root / folder
            try:
                n = int(row["num_frames"])
            except ValueError:
                raise DatasetError(f"{manifest}: row {i + 2}: num_frames {row['num_frames']!r} "
                                   f"is not an integer") from None
            paths = []
            for k in range(n):
                # exists(), not is_file(): a fifo or a device there is named when read, not taken for a missing frame
                found = next((folder / f"{k}{s}" for s in IMAGE_SUFFIXES if (folder / f"{k}{s}").exists()), None)
                if found is None:
                    self.problems.append(Problem(f"frame {k} missing ({k}.png / {k}.jpg)", str(folder), i))
                    found = folder / f"{k}.png"
                paths.append(found)
            text = (row.get("text") or "").strip()
            if not text:
                self.problems.append(Problem("empty or missing text", str(manifest), i))
            self._frame_paths.append(paths)
            self.episodes.append(Episode(i, n, text, str(folder)))

    def frame_path(self, episode: int, frame: int) -> Path:
        return self._frame_paths[episode][frame]

    def _read_unique(self, episode: int, indices: list[int]) -> list[np.ndarray]:
        return [read_image(self._frame_paths[episode][i], episode) for i in indices]


EPIC_COLUMNS = ("narration", "start_frame", "stop_frame", "participant_id", "video_id")


def is_epic_csv(path: Path) -> bool:
    try:
        with regular_file(path).open(newline="") as f:
            header = next(csv.reader(f), [])
    except (OSError, UnicodeDecodeError):
        return False
    return set(EPIC_COLUMNS) <= set(header)


class EpicKitchensDataset(VideoDataset):
    """EPIC-KITCHENS-100 narrations over `<root>/<participant>/rgb_frames/<video>/frame_%010d.jpg`
    (1-based, inclusive) or over one mp4 per video id (`<root>/<participant>/videos/<video>.MP4` or
    `<root>/<video>.mp4`), where EPIC frame n is video frame n − 1.

    `frame_offset=1` reproduces the original release, which read every frame one index late.
    """

    format = "epic-kitchens"

    def __init__(self, annotations: str | Path, root: str | Path | None = None, *, frame_offset: int = 0):
        annotations = Path(annotations)
        super().__init__(Path(root) if root is not None else annotations.parent)
        self.annotations = annotations
        self.frame_offset = frame_offset
        self._sources: list[tuple[str, Path, int]] = []  # (kind, path, first frame number)
        self._video_info: dict[Path, VideoInfo] = {}
        try:
            with regular_file(annotations).open(newline="") as f:
                rows = list(csv.DictReader(f))
        except FileNotFoundError as e:
            raise DatasetError(f"{annotations}: missing") from e
        if not rows or not set(EPIC_COLUMNS) <= set(rows[0]):
            raise DatasetError(f"{annotations}: needs columns {', '.join(EPIC_COLUMNS)}")
        for i, row in enumerate(rows):
            try:
                start, stop = int(row["start_frame"]), int(row["stop_frame"])
            except ValueError:
                raise DatasetError(f"{annotations}: row {i + 2}: start_frame/stop_frame must be integers") from None
            if start < 1 or stop < start:
                raise DatasetError(f"{annotations}: row {i + 2}: need 1 <= start_frame <= stop_frame "
                                   f"(EPIC frames are 1-based, inclusive); got {start}..{stop}")
            participant, video = row["participant_id"], row["video_id"]
            frames_dir = self.root / participant / "rgb_frames" / video
            mp4 = next((p for p in (self.root / participant / "videos" / f"{video}.MP4",
                                    self.root / participant / "videos" / f"{video}.mp4",
                                    self.root / f"{video}.mp4", self.root / f"{video}.MP4") if p.is_file()), None)
            if frames_dir.is_dir():
                self._sources.append(("frames", frames_dir, start))
                source = frames_dir
                for n in (start + frame_offset, stop + frame_offset):  # the files this clip reads
                    if not (frames_dir / f"frame_{n:010d}.jpg").is_file():
                        self.problems.append(Problem(f"frame_{n:010d}.jpg missing", str(frames_dir), i))
            elif mp4 is not None:
                self._sources.append(("video", mp4, start))
                source = mp4
            else:
                self._sources.append(("frames", frames_dir, start))
                source = frames_dir
                self.problems.append(Problem(f"neither a frame folder nor an mp4 for video {video}",
                                             str(frames_dir), i))
            text = (row.get("narration") or "").strip()
            if not text:
                self.problems.append(Problem("empty narration", str(annotations), i))
            self.episodes.append(Episode(i, stop - start + 1, text, str(source)))

    def _read_unique(self, episode: int, indices: list[int]) -> list[np.ndarray]:
        kind, path, first = self._sources[episode]
        first += self.frame_offset
        if kind == "frames":
            return [read_image(path / f"frame_{first + i:010d}.jpg", episode) for i in indices]
        if path not in self._video_info:
            self._video_info[path] = probe(path)
        return decode_indices(path, [first - 1 + i for i in indices], self._video_info[path])


class PlainVideoDataset(VideoDataset):
    """A folder of videos with `annotations.jsonl`: one line per episode,
    `{"video": "a.mp4", "text": "...", "start": 0, "end": 120}` (0-based frames, `end` exclusive,
    both optional)."""

    format = "videos"

    def __init__(self, root: str | Path):
        root = Path(root)
        annotations = root / "annotations.jsonl" if root.is_dir() else root
        super().__init__(annotations.parent)
        self.annotations = annotations
        self._clips: list[tuple[Path, int, VideoInfo | None]] = []
        for i, (n, row) in enumerate(read_jsonl(annotations)):
            try:
                video = self.root / row["video"]
            except (KeyError, TypeError) as e:
                raise DatasetError(f"{annotations}: line {n}: expected JSON with a `video` key ({e})") from None
            try:
                resolve_inside(self.root, video)
            except DatasetError as e:
                raise DatasetError(f"{annotations}: line {n}: {e}") from None
            info = None
            try:
                info = probe(video)
            except DatasetError as e:
                self.problems.append(Problem(str(e).split(": ", 1)[-1], str(video), i))
            total = info.frames if info else 0
            start = int(row.get("start", 0))
            end = int(row.get("end", total)) if row.get("end") is not None else total
            if info and not 0 <= start < end <= total:
                self.problems.append(Problem(f"start/end {start}..{end} outside the video's {total} frames",
                                             str(video), i))
                end = min(end, total)
            text = str(row.get("text") or "").strip()
            if not text:
                self.problems.append(Problem("empty or missing text", str(annotations), i))
            self._clips.append((video, start, info))
            self.episodes.append(Episode(i, max(end - start, 0), text, str(video)))

    @property
    def fps(self) -> float | None:
        rates = {round(info.fps, 3) for _, _, info in self._clips if info}
        return rates.pop() if len(rates) == 1 else None

    def _read_unique(self, episode: int, indices: list[int]) -> list[np.ndarray]:
        video, start, info = self._clips[episode]
        if info is None:
            info = probe(video)  # raises the DatasetError that names the file
        return decode_indices(video, [start + i for i in indices], info)


def natural_key(name: str) -> list:
    """Sort key that orders digit runs by value: 2.png before 10.png (as the manifest's {k}.png indexing)."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def frame_files(folder: str | Path) -> list[Path]:
    """The image files of a frame folder in natural order (0, 1, 2, ..., 10, not 0, 1, 10, 2)."""
    folder = Path(folder)
    files = sorted((f for f in folder.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES),
                   key=lambda f: natural_key(f.name))
    if not files:
        raise DatasetError(f"{folder}: no .png/.jpg frames in this folder")
    return files


def read_video(path: str | Path) -> Iterator[np.ndarray]:
    """Frames of an mp4/webm file, or of a folder of images in natural order, one uint8 (H,W,3) at a time.

    Every frame of a folder must have the first one's size: the first file that does not is named.
    """
    p = Path(path)
    if p.is_dir():
        files = frame_files(p)

        def images() -> Iterator[np.ndarray]:
            shape = None
            for f in files:
                image = read_image(f)
                if shape is None:
                    shape = image.shape
                elif image.shape != shape:
                    raise DatasetError(f"{f}: frame of size {image.shape[1]}x{image.shape[0]}, but {files[0].name} "
                                       f"and the frames before it are {shape[1]}x{shape[0]}; a video's frames "
                                       f"must share one size")
                yield image

        return images()
    if not p.exists():
        raise DatasetError(f"{p}: no such video file or frame folder")

    def frames() -> Iterator[np.ndarray]:
        import av

        try:
            with av.open(str(regular_file(p))) as container:
                for frame in container.decode(video=0):
                    yield frame.to_ndarray(format="rgb24")
        except av.error.FFmpegError as e:
            raise DatasetError(f"{p}: unreadable video ({e})") from e

    return frames()
