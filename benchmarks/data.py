"""Sampler throughput: LIV samples (five frames each, 224 px out) per second, one process.

Two datasets are generated in a temporary folder: a LeRobot v3.0 dataset (short-GOP h264, 224x224,
several episodes per mp4, as the MetaWorld suite writes) and a LIV-manifest JPEG frame folder
(456x256 frames, the EPIC-KITCHENS size, resized to 224). The baseline, run in the same process,
decodes each of a sample's five frames on its own (one seek per frame, repeats decoded again) and
resizes them one by one; open-liv decides the frames first, decodes each distinct frame once in
time order (seeking only across gaps) and resizes the stack at once.

    python benchmarks/data.py [--episodes 24] [--length 100] [--samples 300]
"""

from __future__ import annotations

import argparse
import csv
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from open_liv.data import LIVSampler, SamplerConfig, open_dataset
from open_liv.data.lerobot import TOLERANCE_S
from open_liv.data.sampler import draw_indices
from open_liv.data.video import decode_at_times
from open_liv.data.writer import LeRobotWriter
from open_liv.transforms import resize_shorter_and_crop


def synthetic_episode(n: int, h: int, w: int, seed: int) -> np.ndarray:
    """Smooth moving patterns (compress like rendered scenes, unlike noise)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    phase = rng.uniform(0, 6.28, size=3)
    frames = np.empty((n, h, w, 3), dtype=np.uint8)
    for i in range(n):
        for c in range(3):
            frames[i, ..., c] = 127 + 100 * np.sin(xx / (17 + 5 * c) + yy / 23 + phase[c] + i / 9)
        x = int(i * (w - 40) / max(n - 1, 1))
        frames[i, h // 2: h // 2 + 40, x:x + 40] = (230, 60, 30)
    return frames


def make_lerobot(root: Path, episodes: int, length: int) -> None:
    writer = LeRobotWriter(root, fps=30, camera="observation.images.corner", max_episodes_per_file=8)
    for k in range(episodes):
        writer.add_episode(synthetic_episode(length, 224, 224, k), f"task {k % 6}")
    writer.close()


def make_jpeg_folder(root: Path, episodes: int, length: int) -> None:
    root.mkdir(parents=True)
    with (root / "manifest.csv").open("w", newline="") as f:
        out = csv.writer(f)
        out.writerow(["directory", "text", "num_frames"])
        for k in range(episodes):
            folder = root / f"video_{k}"
            folder.mkdir()
            for i, frame in enumerate(synthetic_episode(length, 256, 456, k)):
                Image.fromarray(frame).save(folder / f"{i}.jpg", quality=90)
            out.writerow([folder.name, f"task {k % 6}", length])


def ours(dataset, samples: int, rule: str) -> float:
    stream = iter(LIVSampler(dataset, SamplerConfig(image_size=224, sampling=rule, seed=0)))
    next(stream)
    start = time.perf_counter()
    for _ in range(samples):
        next(stream)
    return samples / (time.perf_counter() - start)


def naive(dataset, samples: int, rule: str) -> float:
    """Each of the five frames decoded on its own, then resized on its own."""
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for _ in range(samples):
        episode = int(rng.integers(len(dataset)))
        idx = draw_indices(dataset.episodes[episode].length, rule, rng)
        frames = []
        for i in idx:
            if hasattr(dataset, "video_time"):
                frame = decode_at_times(dataset.video_path(episode), [dataset.video_time(episode, int(i))],
                                        TOLERANCE_S)[0]
            else:
                frame = dataset.read_frames(episode, [int(i)])[0]
            x = torch.from_numpy(np.array(frame)).permute(2, 0, 1)[None].contiguous().float()
            frames.append(resize_shorter_and_crop(x, 224).round().to(torch.uint8))
        torch.cat(frames)
    return samples / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=24)
    parser.add_argument("--length", type=int, default=100)
    parser.add_argument("--samples", type=int, default=300)
    args = parser.parse_args()
    print(f"# data benchmark on {platform.machine()}, {torch.get_num_threads()} threads, torch {torch.__version__}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        make_lerobot(tmp / "lerobot", args.episodes, args.length)
        make_jpeg_folder(tmp / "jpeg", args.episodes, args.length)
        print(f"{'dataset':<34} {'rule':<8} {'naive samples/s':>16} {'open-liv samples/s':>19} {'ratio':>6}")
        for name, path in (("LeRobot v3.0, h264 g=2, 224 px", tmp / "lerobot"),
                           ("JPEG frame folder, 456x256", tmp / "jpeg")):
            dataset = open_dataset(path)
            for rule in ("episode", "subclip"):
                base = naive(dataset, max(args.samples // 3, 20), rule)
                fast = ours(dataset, args.samples, rule)
                print(f"{name:<34} {rule:<8} {base:>16.1f} {fast:>19.1f} {fast / base:>5.2f}x")


if __name__ == "__main__":
    main()
