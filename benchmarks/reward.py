"""RewardModel.values() throughput of every inference path against fp32 eager, and memory on a long video.

Throughput: the same uint8 (H,W,3) frames (at the model's input size, so preprocessing is the layout
change, a cast and a normalisation) scored against a text goal at batch 1 (one values() call per
frame, as in an RL loop; 32 frames), 16 and 64; the paths of `benchmarks/encode.py` (fp32 eager, torch,
compile, openvino), each in a process of its own, the processes alternating, medians of 3. Memory: a
30 000-frame video streamed one frame at a time from a generator through `values()` with the default
path; resident memory is read every 2 000 frames and must stay bounded (frames are never all in memory,
only the (T,) values are kept).

    python benchmarks/reward.py [--frames 256] [--long 30000] [--paths fp32 torch openvino] [--batches 1 64]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import studylib
import torch

import open_liv
from open_liv.reward import RewardModel


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def throughput(arch: str, n: int, path: str, batch: int) -> float:
    """values() frames/s of one path at one batch size (run in a worker process)."""
    torch.manual_seed(0)
    precision, backend = studylib.INFERENCE_PATHS[path]
    model = open_liv.create_model(arch, precision=precision, backend=backend)
    size = model.image_size
    frames = np.random.default_rng(0).integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    rm = RewardModel(model, text="open the drawer", batch_size=batch)
    rm.values(frames[:batch])  # warm-up: the engine is built (compiled, converted) here
    rm.values(frames[:n % batch or batch])  # and the trailing batch's shape
    if batch == 1:  # the RL-loop case: one call per frame, its overhead included
        n = min(n, 32)
        start = time.perf_counter()
        for i in range(n):
            rm.values(frames[i:i + 1])
        return n / (time.perf_counter() - start)
    start = time.perf_counter()
    rm.values(frames)
    return n / (time.perf_counter() - start)


def long_video(n: int, size: int = 112):
    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
    for t in range(n):
        yield np.roll(base, t % size, axis=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=256)
    parser.add_argument("--long", type=int, default=30_000)
    parser.add_argument("--paths", nargs="+", default=["fp32", "torch", "compile", "openvino"])
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 16, 64])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--worker", nargs=4, metavar=("ARCH", "FRAMES", "PATH", "BATCH"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(throughput(args.worker[0], int(args.worker[1]), args.worker[2], int(args.worker[3])))
        return
    import subprocess
    import sys

    print(f"# reward benchmark, {torch.get_num_threads()} threads, torch {torch.__version__}")
    print("| arch | batch | frames | " + " | ".join(args.paths) + " |\n|---|---|---|" + "---|" * len(args.paths))
    for arch, n, batch in [(arch, n, b) for arch, n in (("RN50", min(args.frames, 128)), ("tiny-rn", args.frames))
                           for b in args.batches]:
        speeds = {path: [] for path in args.paths}
        for _ in range(args.rounds):
            for path in args.paths:
                out = subprocess.run([sys.executable, __file__, "--worker", arch, str(n), path, str(batch)], check=True,
                                     capture_output=True, text=True).stdout
                speeds[path].append(float(out.strip().splitlines()[-1]))
        fp32 = statistics.median(speeds["fp32"]) if "fp32" in speeds else None
        print(f"| {arch} | {batch} | {min(n, 32) if batch == 1 else n} | " + " | ".join(
            f"{statistics.median(speeds[p]):.1f}" + (f" ({statistics.median(speeds[p]) / fp32:.2f}x)" if fp32 else "")
            for p in args.paths) + " |", flush=True)

    model = open_liv.create_model("tiny-rn")  # the default backend (auto)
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
    print(f"\nstreamed {len(values)} frames (tiny-rn, 112 px, backend {model.resolved_backend()}) in {elapsed:.1f} s "
          f"({len(values) / elapsed:.0f} frames/s)")
    print("resident memory every 2000 frames (MiB): " + ", ".join(f"{r:.0f}" for r in readings))
    print(f"growth over the last half: {readings[-1] - readings[len(readings) // 2]:+.1f} MiB")


if __name__ == "__main__":
    main()
