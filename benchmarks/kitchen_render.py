"""FrankaKitchen rendering: open-liv's renderer (per view) vs gymnasium-robotics' default, same process.

open-liv's is one `mujoco.Renderer` per env with multisampling, shadows (the lights' too), reflections and the
skybox off, looking through a placed free camera (default, left, right). The default is what
`gym.make("FrankaKitchen-v1", render_mode="rgb_array")` renders: gymnasium's MujocoRenderer with its scene
flags, from the env's default free camera. Also: physics steps/s (no rendering), the expert's step
(physics + the controller), and how far the two pictures of the default view are apart (mean absolute
difference, 0-255). Writes benchmarks/kitchen_render.json.

    MUJOCO_GL=egl python benchmarks/kitchen_render.py [--sizes 112 224] [--frames 40]
"""

from __future__ import annotations

import argparse
import json
import platform
import warnings
from pathlib import Path

import numpy as np
from render import per_second  # benchmarks/render.py, MetaWorld's: the same timing

from open_liv.envs.suite import get_suite

OUT = Path(__file__).with_name("kitchen_render.json")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[112, 224])
    parser.add_argument("--frames", type=int, default=40)
    args = parser.parse_args()
    suite = get_suite("kitchen")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from gymnasium_robotics.envs.franka_kitchen.kitchen_env import KitchenEnv as GymKitchen
    import gymnasium_robotics
    import mujoco

    rows: dict = {"machine": platform.processor() or platform.machine(), "mujoco": mujoco.__version__,
                  "gymnasium_robotics": gymnasium_robotics.__version__, "sizes": {}}
    env = suite.env("microwave", size=64)
    env.reset(seed=0)
    zeros = np.zeros(9)
    rows["physics_steps_per_s"] = round(per_second(lambda: env.step(zeros), 200), 1)
    env.reset(seed=0)
    policy = suite.expert(env)
    rows["expert_steps_per_s"] = round(per_second(lambda: env.step(policy.get_action(None)), 60), 1)
    env.close()
    for size in args.sizes:
        row: dict = {}
        default = GymKitchen(tasks_to_complete=["microwave"], render_mode="rgb_array", width=size, height=size)
        default.reset(seed=0)
        row["gymnasium_default"] = round(per_second(default.render, args.frames), 1)
        theirs = default.render()
        for camera in suite.cameras:
            ours = suite.env("microwave", size=size, camera=camera)
            ours.reset(seed=0)
            row[camera] = round(per_second(ours.render, args.frames), 1)
            if camera == "default":
                mine = ours.render()
                difference = np.abs(mine.astype(int) - theirs.astype(int)).mean()
                row["default_view_mean_abs_diff"] = round(float(difference), 1)
            ours.close()
        default.close()
        row["speedup_default_view"] = round(row["default"] / row["gymnasium_default"], 1)
        rows["sizes"][str(size)] = row
        print(size, row, flush=True)
    print(f"physics {rows['physics_steps_per_s']} steps/s, expert (physics + controller) "
          f"{rows['expert_steps_per_s']} steps/s")
    OUT.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
