"""Write a small LeRobot v3.0 dataset of synthetic, text-annotated videos to train on.

Each episode shows a coloured square moving across a textured background in one of four directions,
annotated "move the square left/right/up/down": the text tells episodes apart and the frames have a
clear order, which is what LIV learns. Start positions, speeds, colours and textures vary per episode.

    python examples/make_toy_dataset.py --out data/toy --episodes 24 [--size 112] [--seed 0]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from open_liv.data.writer import LeRobotWriter

DIRECTIONS = {"right": (0, 1), "left": (0, -1), "down": (1, 0), "up": (-1, 0)}


def episode(direction: str, size: int, rng: np.random.Generator) -> np.ndarray:
    n = int(rng.integers(24, 40))
    dy, dx = DIRECTIONS[direction]
    yy, xx = np.mgrid[0:size, 0:size]
    background = (60 + 40 * np.sin(xx / rng.uniform(5, 12) + rng.uniform(0, 6))[..., None]
                  + 30 * np.cos(yy / rng.uniform(5, 12))[..., None] * rng.uniform(0.5, 1, size=3))
    side = size // 5
    colour = rng.integers(150, 256, size=3)
    lo, hi = side // 2, size - side - side // 2
    start = rng.integers(lo, hi, size=2)
    start[0 if dy else 1] = lo if (dy or dx) > 0 else hi  # begin at the side it moves away from
    frames = np.empty((n, size, size, 3), dtype=np.uint8)
    for t in range(n):
        y = int(start[0] + dy * (hi - lo) * t / (n - 1))
        x = int(start[1] + dx * (hi - lo) * t / (n - 1))
        frame = background.copy()
        frame[y:y + side, x:x + side] = colour
        frames[t] = np.clip(frame, 0, 255)
    return frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--episodes", type=int, default=24)
    parser.add_argument("--size", type=int, default=112)
    parser.add_argument("--fps", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    writer = LeRobotWriter(args.out, fps=args.fps, camera="observation.images.top")
    names = list(DIRECTIONS)
    for k in range(args.episodes):
        direction = names[k % len(names)]
        writer.add_episode(episode(direction, args.size, rng), f"move the square {direction}")
    writer.close()
    print(f"wrote {args.out}: {args.episodes} episodes, {writer.total_frames} frames, {len(names)} tasks")


if __name__ == "__main__":
    main()
