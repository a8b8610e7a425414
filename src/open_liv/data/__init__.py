"""Video datasets: LeRobot (v3.0, v2.1), LIV manifest, EPIC-KITCHENS-100, plain videos; the LIV sampler."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..jobs import SettingError, literal
from .base import DatasetError, Episode, Problem, VideoDataset
from .folders import EpicKitchensDataset, ManifestDataset, PlainVideoDataset, frame_files, is_epic_csv, read_video
from .lerobot import LeRobotDataset
from .sampler import LIVSampler, SamplerConfig, draw_indices, draw_tcn_indices, frame_roles

FORMATS = ("lerobot", "liv-manifest", "epic-kitchens", "videos")

__all__ = ["DatasetError", "Episode", "Problem", "VideoDataset", "LeRobotDataset", "ManifestDataset",
           "EpicKitchensDataset", "PlainVideoDataset", "LIVSampler", "SamplerConfig", "draw_indices",
           "draw_tcn_indices", "frame_roles", "open_dataset", "detect_format", "Clip", "read_clip", "FORMATS",
           "frame_files", "read_video"]


def detect_format(path: str | Path) -> str:
    """The format of a dataset path, from the files it holds."""
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"{p}: no such file or folder")
    if p.is_file():
        if p.name == "manifest.csv":
            return "liv-manifest"
        if p.suffix == ".jsonl":
            return "videos"
        if p.suffix == ".csv" and is_epic_csv(p):
            return "epic-kitchens"
        raise DatasetError(f"{p}: not a dataset file (expected manifest.csv, annotations.jsonl or an EPIC "
                           f"annotation CSV)")
    # exists(), not is_file(): a fifo or a device in a dataset's place is named by its reader, not taken for absence
    if (p / "meta" / "info.json").exists():
        return "lerobot"
    if (p / "manifest.csv").exists():
        return "liv-manifest"
    if (p / "annotations.jsonl").exists():
        return "videos"
    epic = [c for c in sorted(p.glob("*.csv")) if is_epic_csv(c)]
    if len(epic) == 1:
        return "epic-kitchens"
    raise DatasetError(f"{p}: cannot tell the dataset format (no meta/info.json, manifest.csv, "
                       f"annotations.jsonl or single EPIC annotation CSV); pass format= one of {', '.join(FORMATS)}")


def open_dataset(path: str | Path, *, format: str | None = None, camera: str | None = None,
                 root: str | Path | None = None, frame_offset: int = 0) -> VideoDataset:
    """Open a dataset of any supported format (detected from its files unless `format` is given).

    `camera` picks a LeRobot video feature; `root` is EPIC's frame/video root when it is not the
    annotation CSV's folder; `frame_offset=1` reads EPIC frames one late, as the original release did.
    """
    p = Path(path)
    fmt = format or detect_format(p)
    if fmt not in FORMATS:
        raise DatasetError(f"unknown format {fmt!r}; one of {', '.join(FORMATS)}")
    if frame_offset and fmt != "epic-kitchens":
        raise DatasetError(f"{p}: frame_offset= applies to EPIC-KITCHENS datasets only (this is {fmt})")
    if fmt == "lerobot":
        return LeRobotDataset(p, camera=camera)
    if camera is not None:
        raise DatasetError(f"{p}: camera= applies to LeRobot datasets only (this is {fmt})")
    if fmt == "liv-manifest":
        return ManifestDataset(p)
    if fmt == "videos":
        return PlainVideoDataset(p)
    if p.is_dir():
        p = next(c for c in sorted(p.glob("*.csv")) if is_epic_csv(c))
    return EpicKitchensDataset(p, root=root, frame_offset=frame_offset)


@dataclass
class Clip:
    """The frames of one video or of one dataset episode, with where they came from."""

    frames: np.ndarray
    """uint8 (T,H,W,3)."""
    name: str
    fps: float | None = None
    text: str | None = None
    """The episode's own instruction (dataset episodes only)."""
    source: dict = field(default_factory=dict)
    """{"video": path} or {"data": path, "episode": N, "camera": key, "frame_offset": k}."""


def read_clip(video: str | Path | None = None, *, data: str | Path | None = None, episode: int | None = None,
              camera: str | None = None, frame_offset: int = 0) -> Clip:
    """Every frame of a video (an mp4/webm file or a frame folder) or of episode `episode` of a dataset
    (any format `open_dataset` reads; `camera` and `frame_offset` as there)."""
    from .video import probe

    if (video is None) == (data is None):
        raise SettingError("give either a video ({} V) or a dataset episode ({} DS {} N)", "video", "data", "episode")
    if video is not None:
        if episode is not None or camera is not None or frame_offset:
            raise SettingError("{}, {} and {} pick an episode of {}; a {} has one", "episode", "camera",
                               "frame_offset", "data", "video")
        video = Path(video)
        frames = list(read_video(video))
        if not frames:
            raise DatasetError(f"{video}: no frames")
        fps = probe(video).fps if video.is_file() else None
        return Clip(np.stack(frames), video.resolve().name, fps, None, {"video": str(video)})
    if episode is None:
        raise SettingError("{} " + literal(data) + ": give {} N, the episode to "
                           "score", "data", "episode")
    dataset = open_dataset(data, camera=camera, frame_offset=frame_offset)
    if not 0 <= episode < len(dataset):
        shown = literal(f"{data} has {len(dataset)} episodes (0..{len(dataset) - 1})")
        raise SettingError("{} " + f"{episode}: " + shown, "episode")
    ep = dataset.episodes[episode]
    if ep.length == 0:
        raise DatasetError(f"{data}: episode {episode} has no frames")
    frames = dataset.read_frames(episode, range(ep.length))
    camera_name = getattr(dataset, "camera", None)
    name = f"{Path(data).name} episode {episode}" + (f" ({camera_name})" if camera is not None else "")
    return Clip(frames, name, dataset.fps, ep.text, {"data": str(Path(data).resolve()), "episode": episode,
                                                    "camera": camera_name, "frame_offset": frame_offset})
