"""Tiny datasets written on the fly, in each layout the readers accept."""

from __future__ import annotations

import contextlib
import csv
import json
import os
from pathlib import Path

import numpy as np
from PIL import Image

from open_liv.data.video import write_video
from open_liv.data.writer import LeRobotWriter

CAMERA = "observation.images.corner"


def video_frames(n: int, h: int = 48, w: int = 64, seed: int = 0) -> np.ndarray:
    """Frames that stay tellable apart after lossy coding: a brightness ramp and a moving block."""
    rng = np.random.default_rng(seed)
    base = rng.integers(40, 200, size=3)
    frames = np.empty((n, h, w, 3), dtype=np.uint8)
    for i in range(n):
        frames[i] = (base + 150 * i / max(n - 1, 1)) % 256
        x = int(i * (w - 12) / max(n - 1, 1))
        frames[i, h // 3: h // 3 + 12, x:x + 12] = (255, 255 - 3 * i % 256, 0)
    return frames


def textured_video(n: int, h: int = 128, w: int = 224, seed: int = 0) -> np.ndarray:
    """Frames with natural-image statistics, a stand-in for a real clip: a smooth random scene that the
    camera pans across, with an object sliding over it (no flat areas, unlike `video_frames`)."""
    rng = np.random.default_rng(seed)
    scene = np.zeros((h + 16, w + n + 16, 3))
    for scale in (4, 8, 16, 32):  # octaves of smooth noise, strongest at coarse scales
        coarse = rng.normal(size=(scene.shape[0] // scale + 2, scene.shape[1] // scale + 2, 3)).astype(np.float32)
        smooth = [np.asarray(Image.fromarray(c).resize((c.shape[1] * scale, c.shape[0] * scale), Image.BILINEAR))
                  for c in coarse.transpose(2, 0, 1)]
        scene += np.stack(smooth, axis=-1)[:scene.shape[0], :scene.shape[1]] * scale
    scene = 255 * (scene - scene.min()) / (scene.max() - scene.min())
    frames = np.empty((n, h, w, 3), dtype=np.uint8)
    for i in range(n):
        frame = scene[8:8 + h, i:i + w].copy()
        x = int(i * (w - 24) / max(n - 1, 1))
        frame[h // 3: h // 3 + 24, x:x + 24] = (230, 60, 40)
        frames[i] = frame.clip(0, 255)
    return frames


def nearest_frame(frame: np.ndarray, candidates: np.ndarray) -> int:
    """Which candidate a decoded frame is (mean absolute difference)."""
    return int(np.argmin(np.abs(candidates.astype(np.int16) - frame.astype(np.int16)).mean(axis=(1, 2, 3))))


def write_lerobot_v3(root: Path, lengths, tasks, *, fps: int = 10, codec: str = "libx264",
                     max_episodes_per_file: int | None = 2, success=None, seed: int = 0,
                     kinds=None) -> list[np.ndarray]:
    writer = LeRobotWriter(root, fps=fps, camera=CAMERA, state_dim=4, action_dim=2, success=success is not None,
                           codec=codec, max_episodes_per_file=max_episodes_per_file)
    videos = []
    for k, (n, task) in enumerate(zip(lengths, tasks)):
        frames = video_frames(n, seed=seed + k)
        state = np.arange(n * 4, dtype=np.float32).reshape(n, 4) + 1000 * k
        action = np.full((n, 2), k, dtype=np.float32)
        flags = None if success is None else [success[k] and i == n - 1 for i in range(n)]
        writer.add_episode(frames, task, state=state, action=action, success=flags,
                           kind=None if kinds is None else kinds[k])
        videos.append(frames)
    writer.close()
    return videos


def write_lerobot_v21(root: Path, lengths, tasks, *, fps: int = 10, seed: int = 0) -> list[np.ndarray]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    (root / "meta").mkdir(parents=True)
    task_ids = {t: i for i, t in enumerate(dict.fromkeys(tasks))}
    videos, index = [], 0
    info = {"codebase_version": "v2.1", "fps": fps, "chunks_size": 1000, "total_episodes": len(lengths),
            "total_frames": int(sum(lengths)), "total_tasks": len(task_ids), "total_chunks": 1,
            "total_videos": len(lengths),
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "features": {CAMERA: {"dtype": "video", "shape": [48, 64, 3], "names": ["height", "width", "channels"]},
                         "timestamp": {"dtype": "float32", "shape": [1], "names": None}}}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    with (root / "meta" / "episodes.jsonl").open("w") as f:
        for k, (n, task) in enumerate(zip(lengths, tasks)):
            f.write(json.dumps({"episode_index": k, "tasks": [task], "length": n}) + "\n")
    with (root / "meta" / "tasks.jsonl").open("w") as f:
        for task, i in task_ids.items():
            f.write(json.dumps({"task_index": i, "task": task}) + "\n")
    for k, (n, task) in enumerate(zip(lengths, tasks)):
        frames = video_frames(n, seed=seed + k)
        video = root / f"videos/chunk-000/{CAMERA}/episode_{k:06d}.mp4"
        video.parent.mkdir(parents=True, exist_ok=True)
        write_video(video, frames, fps)
        data = root / f"data/chunk-000/episode_{k:06d}.parquet"
        data.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({"timestamp": pa.array(np.arange(n) / fps, pa.float32()),
                                 "frame_index": np.arange(n), "episode_index": np.full(n, k),
                                 "index": np.arange(index, index + n), "task_index": np.full(n, task_ids[task])}), data)
        index += n
        videos.append(frames)
    return videos


def write_manifest(root: Path, lengths, texts, *, suffix: str = ".png", seed: int = 0) -> list[np.ndarray]:
    root.mkdir(parents=True, exist_ok=True)
    videos = []
    with (root / "manifest.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["directory", "text", "num_frames"])
        for k, (n, text) in enumerate(zip(lengths, texts)):
            folder = root / f"video_{k}"
            folder.mkdir()
            frames = video_frames(n, seed=seed + k)
            for i, frame in enumerate(frames):
                Image.fromarray(frame).save(folder / f"{i}{suffix}")
            w.writerow([folder.name, text, n])
            videos.append(frames)
    return videos


def write_epic(root: Path, clips, *, first_frame: int = 100, seed: int = 0) -> Path:
    """clips: (participant, video_id, n, narration); frames as EPIC JPEGs; returns the CSV path."""
    rows = []
    for k, (participant, video, n, narration) in enumerate(clips):
        folder = root / participant / "rgb_frames" / video
        folder.mkdir(parents=True, exist_ok=True)
        for i, frame in enumerate(video_frames(n, seed=seed + k)):
            Image.fromarray(frame).save(folder / f"frame_{first_frame + i:010d}.jpg", quality=95)
        rows.append([f"{video}_{k}", participant, video, narration, first_frame, first_frame + n - 1])
    path = root / "EPIC_100_train.csv"
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["narration_id", "participant_id", "video_id", "narration", "start_frame", "stop_frame"])
        w.writerows(rows)
    return path


def link_shared_epic_clip(root: Path, frames: list[Path]) -> Path:
    """The shared flat EPIC frames linked into EPIC's layout, with a one-line annotation CSV."""
    folder = root / "P01" / "rgb_frames" / "P01_11"
    folder.mkdir(parents=True)
    for path in frames:
        os.symlink(path, folder / path.name)
    csv_path = root / "EPIC_100_validation.csv"
    csv_path.write_text("narration_id,participant_id,video_id,narration,start_frame,stop_frame\n"
                        "P01_11_0,P01,P01_11,open microwave,33545,33601\n")
    return csv_path


def write_plain_videos(root: Path, clips, *, fps: int = 10, suffix: str = ".mp4", codec: str = "libx264",
                       seed: int = 0) -> list[np.ndarray]:
    """clips: (n, text, start, end); one file per clip."""
    root.mkdir(parents=True, exist_ok=True)
    videos = []
    with (root / "annotations.jsonl").open("w") as f:
        for k, (n, text, start, end) in enumerate(clips):
            frames = video_frames(n, seed=seed + k)
            name = f"clip_{k}{suffix}"
            write_video(root / name, frames, fps, codec=codec)
            row = {"video": name, "text": text}
            if start is not None:
                row["start"] = start
            if end is not None:
                row["end"] = end
            f.write(json.dumps(row) + "\n")
            videos.append(frames)
    return videos


def truncate_keeping_header(path: Path, keep: float = 0.6) -> None:
    """Cut an image file short: PIL still opens it (the header is intact), decoding it fails."""
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    with Image.open(path) as image:  # the header still reads...
        try:
            image.load()
        except OSError:  # ...the pixels do not
            return
    raise AssertionError(f"{path}: still decodes after truncation to {keep:.0%}")


def write_empty_lerobot(root: Path, *, fps: int = 10) -> Path:
    """A LeRobot v3.0 dataset closed without any episode (what `--episodes 0` writes)."""
    return LeRobotWriter(root, fps=fps, camera=CAMERA).close()


def fit_to_video(frames: np.ndarray, text: str, *, steps: int = 40, every: int = 3, seed: int = 0):
    """A tiny-rn (fp32, eval mode) fitted in seconds so that S(frame t, text) rises from -0.5 to 0.5
    over `frames` (fitted on every `every`-th frame): a model whose embeddings move along a video, unlike
    a random one's, so numeric errors in the values and per-step rewards show."""
    import torch

    import open_liv

    torch.manual_seed(seed)
    model = open_liv.create_model("tiny-rn", precision="fp32").train()
    x = model.preprocess(frames[::every])
    target = torch.linspace(-0.5, 0.5, len(frames))[::every]
    tokens = model.tokenize([text])
    optimiser = torch.optim.Adam(model.clip.parameters(), lr=1e-3)
    for _ in range(steps):
        values = model.similarity(model.encode_image(x, preprocess=False), model.encode_text(tokens))
        loss = torch.nn.functional.mse_loss(values, target)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return model.eval()


@contextlib.contextmanager
def interrupted_at_chunk(n: int):
    """Inside the block, relabelling's n-th chunk raises KeyboardInterrupt (as Ctrl-C would), once."""
    from open_liv import relabelling

    real, calls = relabelling._values, {"n": 0}

    def values(*args, **kw):
        calls["n"] += 1
        if calls["n"] == n:
            raise KeyboardInterrupt
        return real(*args, **kw)

    relabelling._values = values
    try:
        yield
    finally:
        relabelling._values = real
