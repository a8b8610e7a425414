"""MetaWorld rendering: open-liv's renderer vs MetaWorld's default (gymnasium's), same process.

Both render the `corner` camera of the same task and placement. open-liv's is one
`mujoco.Renderer` per env with multisampling, shadows and reflections off; the default is
gymnasium's MujocoRenderer as `render_mode="rgb_array"` sets it up (4x multisampling, shadows,
reflections). Also reported: physics + expert policy + rendering per step (what `liv demos` does
before encoding), how far the two images are apart (mean absolute difference, 0-255), and `liv demos`
end to end (physics, experts, rendering, h264 and parquet) with 1 process vs one per core.

    python benchmarks/render.py [--sizes 224 112] [--frames 60] [--demo-episodes 4]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from open_liv.envs import metaworld as mw


def per_second(fn, n: int) -> float:
    fn()
    start = time.perf_counter()
    for _ in range(n):
        fn()
    return n / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[224, 112])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--task", default="drawer-open")
    parser.add_argument("--demo-tasks", default="drawer-open,button-press")
    parser.add_argument("--demo-episodes", type=int, default=4, help="per task; 0 skips the liv demos table")
    args = parser.parse_args()
    backend = mw.select_gl_backend()
    import metaworld

    print(f"# render benchmark, MUJOCO_GL={backend}, {os.cpu_count()} cores")
    print(f"{'px':>4} {'default frames/s':>17} {'open-liv frames/s':>18} {'ratio':>6} "
          f"{'steps/s (physics+policy+render)':>32} {'mean |diff|':>11}")
    task = mw.get_task(args.task)
    keep = []  # closing gymnasium's viewer breaks GL contexts made after it: close all at the end
    for size in args.sizes:
        ours = mw.make_env(task.name, size=size, seed=0)
        bench = metaworld.MT1(task.env_name, seed=0)
        default = bench.train_classes[task.env_name](render_mode="rgb_array", camera_name="corner", width=size,
                                                     height=size)
        default.set_task(bench.train_tasks[0])
        default.reset()
        ours.env.set_task(bench.train_tasks[0])  # the same placement in both
        ours.env.reset()
        diff = np.abs(ours.render().astype(int) - default.render()[::-1, ::-1].astype(int)).mean()
        default_fps = per_second(default.render, max(args.frames // 4, 5))
        fast_fps = per_second(ours.render, args.frames)
        policy = mw.expert_policy(task)
        state = {"obs": ours.reset()[0]}

        def step():  # run at once, inside this iteration
            state["obs"], *_ = ours.step(policy.get_action(state["obs"]))  # noqa: B023
            ours.render()  # noqa: B023

        steps = per_second(step, args.frames)
        print(f"{size:>4} {default_fps:>17.1f} {fast_fps:>18.1f} {fast_fps / default_fps:>5.1f}x {steps:>32.1f} "
              f"{diff:>11.1f}")
        ours.close()
        keep.append(default)
    for default in keep:
        default.close()
    if args.demo_episodes:
        demos_table(args)


def demos_table(args) -> None:
    """`liv demos` end to end: frames written per second with 1 simulator process vs one per core."""
    from open_liv.envs.demos import DemoConfig, generate

    workers = min(os.cpu_count() or 1, len(args.demo_tasks.split(",")))
    print(f"\n# liv demos end to end ({args.demo_tasks}, {args.demo_episodes} expert episodes per task)")
    print(f"{'px':>4} {'1 process frames/s':>19} {f'{workers} processes frames/s':>21} {'ratio':>6}")
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes:
            rates = []
            for n in (1, workers):
                config = DemoConfig(out=Path(tmp) / f"{size}-{n}", tasks=[args.demo_tasks], episodes=args.demo_episodes,
                                    size=size, workers=n)
                start = time.perf_counter()
                summary = generate(config, progress=False)
                rates.append(summary.frames / (time.perf_counter() - start))
            print(f"{size:>4} {rates[0]:>19.1f} {rates[1]:>21.1f} {rates[1] / rates[0]:>5.2f}x")


if __name__ == "__main__":
    import warnings

    warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
    main()
