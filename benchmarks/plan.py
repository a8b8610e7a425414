"""Plans per second of `liv plan`'s CEM (200 sequences x 20 actions, one iteration) and where a plan's
time goes: physics (MuJoCo steps of every imagined sequence), rendering (one final frame per sequence)
and the reward (encoding the final frames and scoring them against the text goal).

Rewards: tiny-rn at 112 px and RN50 at 224 px (random weights: speed does not depend on them), each on
fp32 eager and on the default inference path (`backend="auto"`: OpenVINO where installed), plus the
oracle (no frames). Every plan starts from the same warm start of drawer-close; medians of --plans.

    python benchmarks/plan.py [--plans 3] [--task drawer-close] [--archs tiny-rn RN50]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

PATHS = {"fp32 eager": ("fp32", "torch"), "default (auto)": ("auto", "auto")}


def measure(env, scorer, plans: int) -> dict:
    from open_liv.planning import CEMConfig, SimulatorDynamics, plan_cem

    walls, splits = [], []
    for k in range(plans + 1):  # the first plan warms up (engine compile, caches) and is not counted
        dynamics, seconds = SimulatorDynamics(env), {}
        start = time.perf_counter()
        plan_cem(dynamics, scorer, CEMConfig(), np.random.default_rng(k), seconds)
        if k:
            walls.append(time.perf_counter() - start)
            splits.append({**dynamics.seconds, "reward": seconds.get("score", 0.0)})
    wall = statistics.median(walls)
    return {"wall": wall, **{k: statistics.median(s[k] for s in splits) for k in ("physics", "render", "reward")}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--plans", type=int, default=3)
    parser.add_argument("--task", default="drawer-close")
    parser.add_argument("--archs", nargs="+", default=["tiny-rn", "RN50"])
    args = parser.parse_args(argv)

    import open_liv
    from open_liv.envs.metaworld import MetaWorldEnv
    from open_liv.planning import ModelScorer, OracleScorer, warm_start
    from open_liv.reward import RewardModel

    rows = []
    envs = {}

    def env_at(size):
        if size not in envs:
            envs[size] = MetaWorldEnv(args.task, size=size)
            warm_start(envs[size], 0, 20)
        return envs[size]

    rows.append(("oracle (MetaWorld reward)", 112, measure(env_at(112), OracleScorer(), args.plans)))
    for arch in args.archs:
        for label, (precision, backend) in PATHS.items():
            torch.manual_seed(0)
            model = open_liv.create_model(arch, precision=precision, backend=backend)
            scorer = ModelScorer(RewardModel(model, text="close the drawer", batch_size=200))
            resolved = model.resolved_backend() if hasattr(model, "resolved_backend") else backend
            rows.append((f"{arch}, {label} [{resolved}]", model.image_size,
                         measure(env_at(model.image_size), scorer, args.plans)))
    print(f"CEM plans of 200 sequences x 20 actions on {args.task}, median of {args.plans}, "
          f"{torch.get_num_threads()} threads\n")
    print("| reward | px | plans/s | s per plan | physics | rendering | reward (encode + score) |")
    print("|---|---|---|---|---|---|---|")
    for label, px, r in rows:
        share = lambda k: f"{r[k]:.2f} s ({r[k] / r['wall']:.0%})"  # noqa: E731, B023 (used at once)
        print(f"| {label} | {px} | {1 / r['wall']:.2f} | {r['wall']:.2f} | {share('physics')} | {share('render')} | "
              f"{share('reward')} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
