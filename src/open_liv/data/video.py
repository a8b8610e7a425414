"""Video decoding with PyAV: frames at given timestamps, seeking only where it pays off."""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .base import DatasetError, regular_file

# A seek restarts at the keyframe before the target, so it only pays for gaps longer than that
# pre-roll: decode forward when the next wanted frame is closer than twice the pre-roll measured on
# this file (at least two frames; 0.5 s until measured, which suits long-GOP video).
INITIAL_PREROLL_S = 0.25
_PREROLL: dict[str, float] = {}
_OPEN_LIMIT = 16


@dataclass(frozen=True)
class VideoInfo:
    """What `probe` reads from a file's header (no decoding)."""

    path: str
    fps: float
    frames: int
    duration_s: float
    width: int
    height: int
    codec: str


class _Containers:
    """A small per-process LRU of open files (PyAV containers do not survive fork).

    An entry is reused only while the file on disk is the one it opened (same inode, size and
    mtime): a dataset rewritten at the same path must not be read from the old, unlinked file.
    """

    def __init__(self) -> None:
        self._pid = os.getpid()
        self._open: OrderedDict[str, tuple[tuple, object]] = OrderedDict()

    @staticmethod
    def _identity(path: str) -> tuple:
        try:
            st = os.stat(regular_file(path))
        except FileNotFoundError as e:
            raise DatasetError(f"{path}: video file missing") from e
        return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns

    def get(self, path: str):
        import av

        if os.getpid() != self._pid:
            self._open = OrderedDict()
            self._pid = os.getpid()
        identity = self._identity(path)
        identity_open, container = self._open.pop(path, (None, None))
        if container is not None and identity_open != identity:
            container.close()
            container = None
            _PREROLL.pop(path, None)
        if container is None:
            try:
                container = av.open(path)
            except FileNotFoundError as e:
                raise DatasetError(f"{path}: video file missing") from e
            except av.error.FFmpegError as e:
                raise DatasetError(f"{path}: corrupt or unreadable video ({e})") from e
            if not container.streams.video:
                container.close()
                raise DatasetError(f"{path}: no video stream")
        self._open[path] = (identity, container)
        while len(self._open) > _OPEN_LIMIT:
            _, (_, old) = self._open.popitem(last=False)
            old.close()
        return container

    def drop(self, path: str) -> None:
        _, container = self._open.pop(path, (None, None))
        if container is not None:
            container.close()


_CONTAINERS = _Containers()


def probe(path: str | Path) -> VideoInfo:
    """Header facts of a video; counts packets when the container does not store a frame count."""
    import av

    path = str(path)
    try:
        with av.open(str(regular_file(path))) as container:
            if not container.streams.video:
                raise DatasetError(f"{path}: no video stream")
            stream = container.streams.video[0]
            fps = float(stream.average_rate or stream.guessed_rate or 0)
            frames = stream.frames
            if not frames:
                frames = sum(1 for p in container.demux(stream) if p.size > 0)
            if stream.duration is not None:
                duration = float(stream.duration * stream.time_base)
            elif container.duration is not None:
                duration = container.duration / av.time_base
            else:
                duration = frames / fps if fps else 0.0
            return VideoInfo(path, fps, int(frames), duration, stream.width, stream.height, stream.codec_context.name)
    except FileNotFoundError as e:
        raise DatasetError(f"{path}: video file missing") from e
    except av.error.FFmpegError as e:
        raise DatasetError(f"{path}: corrupt or unreadable video ({e})") from e


def decode_at_times(path: str | Path, times: Sequence[float], tolerance_s: float) -> list[np.ndarray]:
    """RGB uint8 frames whose presentation time is within `tolerance_s` of each of `times` (sorted).

    Raises DatasetError naming the file when a time has no frame (past the end, or a gap).
    """
    import av

    path = str(path)
    wanted = list(times)
    if any(b < a for a, b in zip(wanted, wanted[1:])):
        raise ValueError("times must be sorted")
    container = _CONTAINERS.get(path)
    stream = container.streams.video[0]
    time_base = float(stream.time_base)
    frame_s = 1.0 / float(stream.average_rate or 30)
    out: list[np.ndarray] = []
    i = 0
    try:
        while i < len(wanted):
            target = wanted[i]
            container.seek(max(int((target - tolerance_s) / time_base), 0), stream=stream, backward=True,
                           any_frame=False)
            first = last = None
            served = False  # after a seek, always decode up to the target before seeking again
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = frame.pts * time_base
                if first is None:
                    first = t
                    preroll = max(target - t, 0.0)
                    _PREROLL[path] = 0.8 * _PREROLL.get(path, preroll) + 0.2 * preroll
                last = t
                if wanted[i] < t - tolerance_s:
                    raise DatasetError(f"{path}: no frame at {wanted[i]:.4f} s (nearest decoded {t:.4f} s, "
                                       f"tolerance {tolerance_s:g} s)")
                if abs(t - wanted[i]) <= tolerance_s:
                    image = frame.to_ndarray(format="rgb24")
                    while i < len(wanted) and abs(t - wanted[i]) <= tolerance_s:
                        out.append(image)
                        i += 1
                    served = True
                if i >= len(wanted):
                    break
                gap = max(2 * _PREROLL.get(path, INITIAL_PREROLL_S), 2 * frame_s)
                if served and wanted[i] - t > gap:
                    break
            else:
                if i < len(wanted):
                    end = "no frames decoded" if last is None else f"last frame at {last:.4f} s"
                    raise DatasetError(f"{path}: no frame at {wanted[i]:.4f} s ({end}); the video is shorter "
                                       f"than its metadata says, or truncated")
    except av.error.FFmpegError as e:
        _CONTAINERS.drop(path)
        raise DatasetError(f"{path}: corrupt video, decoding failed near {wanted[min(i, len(wanted) - 1)]:.3f} s "
                           f"({e})") from e
    except DatasetError:
        _CONTAINERS.drop(path)
        raise
    return out


def decode_indices(path: str | Path, indices: Sequence[int], info: VideoInfo | None = None) -> list[np.ndarray]:
    """Frames by index (0-based) of a constant-frame-rate video, located by time index / fps."""
    info = info or probe(path)
    if not info.fps:
        raise DatasetError(f"{path}: frame rate unknown; cannot locate frames by index")
    bad = [i for i in indices if not 0 <= i < info.frames]
    if bad:
        raise DatasetError(f"{path}: has {info.frames} frames; asked for frame {bad[0]}")
    start = _start_time(path)
    return decode_at_times(path, [start + i / info.fps for i in indices], tolerance_s=0.5 / info.fps)


def _start_time(path: str | Path) -> float:
    container = _CONTAINERS.get(str(path))
    stream = container.streams.video[0]
    return float(stream.start_time * stream.time_base) if stream.start_time is not None else 0.0


def write_video(path: str | Path, frames: np.ndarray, fps: int, *, codec: str = "libx264", gop: int = 2,
                crf: int = 23, pix_fmt: str = "yuv420p") -> float:
    """Encode uint8 (N,H,W,3) frames as a short-GOP mp4; returns its duration in seconds."""
    import av

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 (N,H,W,3); got {frames.dtype} {frames.shape}")
    from ..jobs import output_file

    options = {"g": str(gop), "crf": str(crf)}
    if codec == "libsvtav1":
        options["preset"] = "12"
    container_format = _FORMATS.get(Path(path).suffix.lower(), "mp4")
    # written under a temporary name and renamed into place: a link at `path` is replaced, never written through
    with output_file(path) as tmp, av.open(str(tmp), mode="w", format=container_format) as container:
        stream = container.add_stream(codec, rate=fps, options=options)
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = pix_fmt
        for image in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return probe(path).duration_s


_FORMATS = {".mp4": "mp4", ".mkv": "matroska", ".webm": "webm", ".avi": "avi", ".mov": "mov"}
"""FFmpeg's container format for each video suffix `write_video` writes (its temporary name has none)."""
