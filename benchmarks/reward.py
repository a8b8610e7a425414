"""RewardModel.values() throughput, fp32 eager vs the default path, and memory on a long video.

Throughput: the same uint8 frames (at the model's input size) scored against a text goal by both
paths in this process, alternating, medians. Memory: a 30 000-frame video streamed one frame at a
time from a generator through `values()` with the default path; resident memory is read every
2 000 frames and must stay bounded (frames are never all in memory, only the (T,) values are kept).

    python benchmarks/reward.py [--frames 256] [--long 30000]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

import open_liv
from open_liv.reward import RewardModel


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def throughput(arch: str, n: int, rounds: int = 3) -> tuple[float, float]:
    torch.manual_seed(0)
    model = open_liv.create_model(arch, precision="fp32")
    size = model.image_size
    frames = np.random.default_rng(0).integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    speeds = {"fp32": [], "auto": []}
    for precision in speeds:
        model.precision = precision
        RewardModel(model, text="open the drawer").values(frames[:32])  # warm-up
    for _ in range(rounds):
        for precision in speeds:
            model.precision = precision
            rm = RewardModel(model, text="open the drawer")
            start = time.perf_counter()
            rm.values(frames)
            speeds[precision].append(n / (time.perf_counter() - start))
    return statistics.median(speeds["fp32"]), statistics.median(speeds["auto"])


def long_video(n: int, size: int = 112):
    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
    for t in range(n):
        yield np.roll(base, t % size, axis=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=256)
    parser.add_argument("--long", type=int, default=30_000)
    args = parser.parse_args()
    print(f"# reward benchmark, {torch.get_num_threads()} threads, torch {torch.__version__}")
    print(f"{'arch':<8} {'fp32 eager frames/s':>20} {'default frames/s':>17} {'ratio':>6}")
    for arch, n in (("RN50", min(args.frames, 128)), ("tiny-rn", args.frames)):
        fp32, fast = throughput(arch, n)
        print(f"{arch:<8} {fp32:>20.1f} {fast:>17.1f} {fast / fp32:>5.2f}x")

    model = open_liv.create_model("tiny-rn")
    rm = RewardModel(model, text="open the drawer")
    readings = []

    def frames():
        for t, frame in enumerate(long_video(args.long)):
            if t % 2000 == 0:
                readings.append(rss_mib())
            yield frame

    start = time.perf_counter()
    values = rm.values(frames())
    elapsed = time.perf_counter() - start
    print(f"\nstreamed {len(values)} frames (tiny-rn, 112 px) in {elapsed:.1f} s ({len(values) / elapsed:.0f} frames/s)")
    print("resident memory every 2000 frames (MiB): " + ", ".join(f"{r:.0f}" for r in readings))
    print(f"growth over the last half: {readings[-1] - readings[len(readings) // 2]:+.1f} MiB")


if __name__ == "__main__":
    main()
