"""Env steps/s of MetaWorld with the LIV reward: the one-env `LIVRewardWrapper` (a render and an encode
per step) against the vector reward (`LIVVecEnvReward`: every sub-env's frame in one batched encode per
vector step) at 1, 4 and 8 sub-envs, in-process (DummyVecEnv) and one process per sub-env
(SubprocVecEnv), for tiny-rn (112 px) and RN50 (224 px) at random weights (speed does not depend on
them); random actions, no learning. Also the encoder alone at those batch sizes and at 64 (what
scoring a whole collected rollout at once, as VLM-RMs does, would reach).

    python benchmarks/rl_reward.py [--steps 240] [--archs tiny-rn RN50]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import studylib  # noqa: E402

TASK = "drawer-close"


def factory(size: int, index: int):
    def make():
        from gymnasium.wrappers import TimeLimit

        from open_liv.envs.metaworld import MetaWorldEnv
        from open_liv.rl.vector import FrameInfo

        return FrameInfo(TimeLimit(MetaWorldEnv(TASK, size=size, seed=index), max_episode_steps=100))
    return make


def one_env(model, size: int, steps: int) -> float:
    from open_liv.envs import LIVRewardWrapper
    from open_liv.envs.metaworld import MetaWorldEnv

    env = LIVRewardWrapper(MetaWorldEnv(TASK, size=size), model, text="close the drawer")
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    start = time.perf_counter()
    for t in range(steps):
        env.step(rng.uniform(-1, 1, 4))
        if (t + 1) % 100 == 0:
            env.reset()
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def vector(model, size: int, steps: int, n: int, kind: str) -> float:
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from open_liv.reward import RewardModel
    from open_liv.rl.sb3 import LIVVecEnvReward
    from open_liv.rl.vector import RewardMix

    factories = [factory(size, i) for i in range(n)]
    venv = DummyVecEnv(factories) if kind == "dummy" else SubprocVecEnv(factories)  # forkserver: forked GL hangs
    env = LIVVecEnvReward(venv, RewardMix("model"), RewardModel(model, text="close the drawer"))
    rng = np.random.default_rng(0)
    env.reset()
    env.step(rng.uniform(-1, 1, (n, 4)))  # warm-up: first batch of this size
    vector_steps = max(steps // n, 10)
    start = time.perf_counter()
    for _ in range(vector_steps):
        env.step(rng.uniform(-1, 1, (n, 4)))
    rate = vector_steps * n / (time.perf_counter() - start)
    env.close()
    return rate


def encoder(model, size: int, batch: int, repeats: int = 5) -> float:
    from open_liv.reward import encode_frames

    frames = np.random.default_rng(0).integers(0, 255, (batch, size, size, 3), dtype=np.uint8)
    encode_frames(model, frames, batch_size=batch)
    start = time.perf_counter()
    for _ in range(repeats):
        encode_frames(model, frames, batch_size=batch)
    return batch * repeats / (time.perf_counter() - start)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=240)
    parser.add_argument("--archs", nargs="+", default=["tiny-rn", "RN50"])
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 4, 8])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "rl_reward.json")
    args = parser.parse_args(argv)
    from open_liv import create_model
    from open_liv.envs.metaworld import select_gl_backend

    select_gl_backend()
    results = {"machine": studylib.describe(), "task": TASK, "steps": args.steps, "archs": {}}
    for arch in args.archs:
        model = create_model(arch)
        size = model.image_size
        row = {"size": size, "backend": model.backend, "precision": model.precision,
               "one_env": one_env(model, size, args.steps), "dummy": {}, "subproc": {}, "encoder": {}}
        print(f"{arch} ({size} px, {model.backend}, {model.precision}): one-env wrapper {row['one_env']:.1f} steps/s",
              flush=True)
        for n in args.envs:
            for kind in ("dummy", "subproc"):
                row[kind][n] = vector(model, size, args.steps, n, kind)
            print(f"  {n} envs: DummyVecEnv {row['dummy'][n]:.1f}, SubprocVecEnv {row['subproc'][n]:.1f} steps/s",
                  flush=True)
        for batch in sorted(set(args.envs) | {64}):
            row["encoder"][batch] = encoder(model, size, batch)
        print("  encoder alone: " + ", ".join(f"batch {b}: {r:.0f} frames/s" for b, r in row["encoder"].items()),
              flush=True)
        results["archs"][arch] = row
    args.out.write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
