"""`liv data check`: validate a dataset up front, summarise it and list every problem found.

By default every frame of every episode is decoded: a frame file cut short keeps a valid header,
so only decoding finds it. `sample=N` decodes every frame of N episodes only and the first, middle
and last frame (and, for frame folders, every file's header) of the rest.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import open_dataset
from .base import DatasetError, Problem, VideoDataset, not_regular
from .folders import EpicKitchensDataset, ManifestDataset
from .lerobot import FIELD_COLUMNS, LeRobotDataset
from .video import probe

MIN_FRAMES = 3  # what sub-clip sampling (and TCN) needs
# Frames decoded per read: at most CHUNK_FRAMES and about CHUNK_BYTES of pixels, so a long or
# high-resolution episode never sits in memory whole; the first read is small, before the frame
# size is known.
CHUNK_FRAMES, FIRST_CHUNK_FRAMES, CHUNK_BYTES = 256, 16, 512 * 2**20


@dataclass
class CheckReport:
    """The summary and the problems of one dataset."""

    path: str
    format: str = "?"
    episodes: int = 0
    frames: int = 0
    unique_texts: int = 0
    lengths: list[int] = field(default_factory=list)
    camera: str | None = None
    fps: float | None = None
    decoded: str = ""  # which frames were decoded, e.g. "every frame of 3 episodes"
    decoded_frames: int = 0
    decoded_frames_per_s: float | None = None
    samples_per_s: float | None = None
    problems: list[Problem] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict:
        d = asdict(self)
        d["problems"] = [str(p) for p in self.problems]
        d["ok"] = self.ok
        return d

    def histogram(self, bins: int = 8, width: int = 30) -> list[str]:
        """Episode-length histogram as text bars."""
        if not self.lengths:
            return []
        counts, edges = np.histogram(self.lengths, bins=min(bins, max(len(set(self.lengths)), 1)))
        top = max(counts.max(), 1)
        return [f"  {int(lo):>6}-{int(hi):<6} {'#' * max(int(round(width * c / top)), 1 if c else 0)} {c}"
                for c, lo, hi in zip(counts, edges[:-1], edges[1:])]

    def lines(self) -> list[str]:
        out = [f"dataset   {self.path}", f"format    {self.format}"]
        if self.camera:
            out.append(f"camera    {self.camera}")
        if self.fps:
            out.append(f"fps       {self.fps:g}")
        out += [f"episodes  {self.episodes}", f"frames    {self.frames}", f"texts     {self.unique_texts} unique"]
        if self.lengths:
            out.append(f"lengths   min {min(self.lengths)}, median {int(np.median(self.lengths))}, "
                       f"max {max(self.lengths)}")
            out += self.histogram()
        if self.decoded_frames_per_s:
            out.append(f"decode    {self.decoded_frames_per_s:.0f} frames/s ({self.decoded})")
        elif self.decoded:
            out.append(f"decode    no frame decoded ({self.decoded})")
        if self.samples_per_s:
            out.append(f"sampler   {self.samples_per_s:.0f} samples/s (5 frames each, 224 px, one process)")
        if self.problems:
            out.append(f"PROBLEMS  {len(self.problems)}")
            out += [f"  - {p}" for p in self.problems]
        else:
            out.append("OK        no problems found")
        return out


def _frame_files_readable(dataset: VideoDataset, report: CheckReport, headers: set[int]) -> None:
    """Every frame file of a folder format exists; those of episodes in `headers` also have an image
    header (cheap: no decode; episodes decoded whole need no header check)."""
    from PIL import Image, UnidentifiedImageError

    if isinstance(dataset, EpicKitchensDataset):
        offset = dataset.frame_offset  # the files the clip reads, one late under the original indexing
        paths = [[] if kind != "frames" else [folder / f"frame_{n:010d}.jpg" for n in
                                              range(first + offset, first + offset + ep.length)]
                 for ep, (kind, folder, first) in zip(dataset.episodes, dataset._sources)]
    elif isinstance(dataset, ManifestDataset):
        paths = [[dataset.frame_path(ep.index, i) for i in range(ep.length)] for ep in dataset.episodes]
    else:
        return
    flagged = {p.episode for p in report.problems}
    for ep, files in zip(dataset.episodes, paths):
        if ep.index in flagged:
            continue
        odd = next(((p, kind) for p in files if (kind := not_regular(p)) is not None), None)
        if odd is not None:  # a fifo would block the header read below, a device never end it
            report.problems.append(Problem(f"{odd[1]}, not a regular frame file", str(odd[0]), ep.index))
            continue
        missing = [p for p in files if not p.is_file()]
        if missing:
            report.problems.append(Problem(f"{len(missing)} frame file(s) missing, first {missing[0].name}",
                                           str(missing[0].parent), ep.index))
            continue
        if ep.index not in headers:
            continue
        for path in files:
            try:
                with Image.open(path):
                    pass
            except (UnidentifiedImageError, OSError) as e:
                report.problems.append(Problem(f"corrupt image ({e.__class__.__name__})", str(path), ep.index))
                break


def _whole_episodes(n: int, sample: int | None) -> list[int]:
    """The episodes decoded frame by frame: all, or `sample` of them evenly spread (first and last included)."""
    if sample is None or sample >= n:
        return list(range(n))
    return np.linspace(0, n - 1, sample).round().astype(int).tolist()  # distinct: spacing >= 1


def _decode_problem(error: DatasetError, episode: int) -> Problem:
    # the Problem names the episode already; readers name it too, in front or behind
    message = str(error).replace(f"episode {episode}: ", "", 1).removesuffix(f" (episode {episode})")
    return Problem(message, "", episode)


def _decode(dataset: VideoDataset, report: CheckReport, whole: list[int], progress: bool) -> None:
    """Decode every frame of the episodes `whole` (in chunks) and the first, middle and last frame of
    the others; the first read that fails is a problem of its episode. Episodes with a problem
    already are skipped: their problem is reported, and decoding them would mostly repeat it."""
    from tqdm import tqdm

    whole_set = set(whole)
    flagged = {p.episode for p in report.problems}
    plan = [(ep, ep.index in whole_set) for ep in dataset.episodes if ep.index not in flagged and ep.length]
    total = sum(ep.length if full else len({0, ep.length // 2, ep.length - 1}) for ep, full in plan)
    chunk, decoded, start = FIRST_CHUNK_FRAMES, 0, time.perf_counter()
    with tqdm(total=total, desc="decode", unit="frame", disable=not progress) as bar:
        for ep, full in plan:
            if not full:
                indices = sorted({0, ep.length // 2, ep.length - 1})
                try:
                    decoded += len(dataset.read_frames(ep.index, indices))
                except DatasetError as e:
                    report.problems.append(_decode_problem(e, ep.index))
                bar.update(len(indices))
                continue
            at = 0
            while at < ep.length:
                stop = min(at + chunk, ep.length)
                try:
                    frames = dataset.read_frames(ep.index, range(at, stop))
                except DatasetError as e:
                    report.problems.append(_decode_problem(e, ep.index))
                    bar.update(ep.length - at)
                    break
                decoded += len(frames)
                bar.update(len(frames))
                chunk = int(np.clip(CHUNK_BYTES // max(frames[0].nbytes, 1), FIRST_CHUNK_FRAMES, CHUNK_FRAMES))
                at = stop
    report.decoded_frames = decoded
    if decoded:
        report.decoded_frames_per_s = decoded / (time.perf_counter() - start)


def _video_rates(dataset: LeRobotDataset, report: CheckReport) -> None:
    """Each mp4's frame rate equals info.json's fps."""
    seen: dict[Path, int] = {}
    for ep in dataset.episodes:
        path = dataset.video_path(ep.index)
        if path in seen or not path.is_file():
            continue
        seen[path] = ep.index
        try:
            info = probe(path)
        except DatasetError as e:
            report.problems.append(Problem(str(e).split(": ", 1)[-1], str(path), ep.index))
            continue
        if info.fps and abs(info.fps - dataset.fps) > 0.01:
            report.problems.append(Problem(f"video runs at {info.fps:g} fps, meta/info.json says {dataset.fps:g}",
                                           str(path), ep.index))


def _non_finite_fields(dataset: VideoDataset, report: CheckReport) -> None:
    """NaN or inf in an episode's action or state: behaviour cloning and the relabelled rewards would
    train on it, and nothing downstream says where it came from."""
    lerobot = isinstance(dataset, LeRobotDataset)
    columns = {name: column for column, name in FIELD_COLUMNS.items()} if lerobot else {}  # name its own column
    for ep in dataset.episodes:
        for name in ("action", "state"):
            values = ep.fields.get(name)
            if values is None or not len(values):
                continue
            try:
                values = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
            except (TypeError, ValueError):  # ragged or not numbers: not ours to judge here
                continue
            bad = ~np.isfinite(values)
            if bad.any():
                frame = int(bad.any(axis=1).argmax())
                value = values[frame][bad[frame]][0]
                path = dataset.data_paths[ep.index] if lerobot else ep.source
                report.problems.append(Problem(f"{columns.get(name, name)} is {value} at frame {frame} "
                                               f"({int(bad.any(axis=1).sum())} frame(s) affected); repair or drop "
                                               f"the episode", str(path), ep.index))


def check_dataset(path: str | Path, *, format: str | None = None, camera: str | None = None,
                  frame_offset: int = 0, samples: int = 20, seed: int = 0, sample: int | None = None,
                  progress: bool = False) -> CheckReport:
    """Open and validate a dataset; decode every frame of every episode, or with `sample=N` of N
    episodes evenly spread (first and last included) and the first, middle and last frame of the rest.

    `samples` sampler draws measure samples/s (0: skip); `progress` shows a decode progress bar.
    """
    from ..jobs import SettingError

    if sample is not None and sample < 0:
        raise SettingError("{} must be >= 0; got " + str(sample), "sample")
    if samples < 0:
        raise SettingError("{} must be >= 0 (0: skip the sampler's speed); got " + str(samples), "samples")
    report = CheckReport(path=str(path))
    try:
        dataset = open_dataset(path, format=format, camera=camera, frame_offset=frame_offset)
    except DatasetError as e:
        report.problems.append(Problem(str(e)))
        return report
    report.format = dataset.format
    report.camera = getattr(dataset, "camera", None)
    report.fps = dataset.fps
    report.episodes = len(dataset)
    report.lengths = [ep.length for ep in dataset.episodes]
    report.frames = int(sum(report.lengths))
    report.unique_texts = len(Counter(ep.text for ep in dataset.episodes if ep.text))
    report.problems = list(dataset.problems)
    if not dataset.episodes:  # nothing to train on, however valid the files
        report.problems.append(Problem("no episodes", str(path)))
        return report
    flagged = {p.episode for p in report.problems}
    for ep in dataset.episodes:
        if ep.length < MIN_FRAMES:
            report.problems.append(Problem(f"{ep.length} frame(s); the sampler needs at least {MIN_FRAMES}",
                                           ep.source, ep.index))
        elif not ep.text.strip() and ep.index not in flagged:
            report.problems.append(Problem("empty or missing text", ep.source, ep.index))

    n = len(dataset)
    whole = _whole_episodes(n, sample)
    if len(whole) == n:
        report.decoded = f"every frame of {n} episode{'s' * (n != 1)}"
    elif whole:
        report.decoded = (f"every frame of {len(whole)} of {n} episodes (--sample {sample}), "
                          f"first/middle/last frame of the rest")
    else:
        report.decoded = f"first/middle/last frame of each of {n} episodes (--sample 0)"
    _frame_files_readable(dataset, report, headers=set(range(n)) - set(whole))
    if isinstance(dataset, LeRobotDataset):
        _video_rates(dataset, report)
    _decode(dataset, report, whole, progress)
    _non_finite_fields(dataset, report)

    usable = [ep for ep in dataset.episodes if ep.length >= MIN_FRAMES and ep.index not in
              {p.episode for p in report.problems}]
    if usable and samples and report.ok:
        from .sampler import LIVSampler, SamplerConfig

        sampler = LIVSampler(dataset, SamplerConfig(image_size=224, seed=seed))
        stream = iter(sampler)
        start = time.perf_counter()
        for _ in range(samples):
            next(stream)
        report.samples_per_s = samples / (time.perf_counter() - start)
    return report

