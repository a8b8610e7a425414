"""Rollout steps per second of `liv bc eval` (render + encode + policy + physics), one process vs two.

Each process rolls out --envs envs of one task for --steps steps (a random-weight policy, which does not
succeed, so every env runs every step) with a tiny-rn encoder at 112 px on the default inference
path; two processes take two tasks at once. The split of one process's time comes from timers
around each part.

    python benchmarks/rollouts.py [--envs 10] [--steps 60]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import torch

TASKS = ["drawer-open", "button-press"]


def worker(task: str, envs: int, steps: int, threads: int) -> dict:
    import open_liv
    from open_liv.envs.metaworld import MetaWorldEnv
    from open_liv.policy.cloning import BCPolicy, InputLayout
    from open_liv.policy.rollouts import PolicyActor, placement_seeds, rollout_task
    from open_liv.tasks import get_task

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    encoder = open_liv.create_model("tiny-rn")
    text = get_task(task).instruction
    layout = InputLayout(encoder.embed_dim, "text", [text], encoder.embed_dim, "hand")
    policy = BCPolicy(layout.dim, 4, [256, 256]).eval()
    actor = PolicyActor(policy, layout, encoder)
    pool = [MetaWorldEnv(task, size=112) for _ in range(envs)]
    seconds = {"render": 0.0, "encode + policy": 0.0, "physics": 0.0}
    for env in pool:  # time each part by wrapping the env's calls
        render, step = env.render, env.step

        def timed_render(render=render):
            t = time.perf_counter()
            out = render()
            seconds["render"] += time.perf_counter() - t
            return out

        def timed_step(action, step=step):
            t = time.perf_counter()
            out = step(action)
            seconds["physics"] += time.perf_counter() - t
            return out

        env.render, env.step = timed_render, timed_step

    def act(frames, obs):
        t = time.perf_counter()
        out = actor(frames, obs, text)
        seconds["encode + policy"] += time.perf_counter() - t
        return out

    rollout_task(pool, placement_seeds(task, envs), act, max_steps=3)  # warm-up (engine build)
    for k in seconds:
        seconds[k] = 0.0
    start = time.perf_counter()
    result = rollout_task(pool, placement_seeds(task, envs), act, max_steps=steps)
    wall = time.perf_counter() - start
    env_steps = sum(len(a) for a in result.actions)
    return {"task": task, "env_steps": env_steps, "wall": wall, **seconds}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, default=10)
    parser.add_argument("--steps", type=int, default=60)
    args = parser.parse_args(argv)
    ctx = mp.get_context("spawn")
    rows = []
    for processes in (1, 2):
        with ctx.Pool(processes) as pool:
            parts = pool.starmap(worker, [(TASKS[k], args.envs, args.steps, max(1, 2 // processes))
                                          for k in range(processes)])
        steps = sum(p["env_steps"] for p in parts)
        rows.append((processes, steps / max(p["wall"] for p in parts), parts[0]))
    base = rows[0][1]
    print(f"{args.envs} envs per process, {args.steps} steps, tiny-rn at 112 px (default backend), "
          f"policy MLP [256, 256]\n")
    print("| processes | env steps/s | ratio | render | encode + policy | physics |")
    print("|---|---|---|---|---|---|")
    for processes, rate, part in rows:
        total = part["wall"]
        print(f"| {processes} | {rate:.1f} | {rate / base:.2f}x | " + " | ".join(
            f"{part[k] / total:.0%}" for k in ("render", "encode + policy", "physics")) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
