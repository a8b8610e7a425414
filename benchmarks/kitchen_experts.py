"""FrankaKitchen: the scripted experts' success table, and the failure kinds beside them.

Every kitchen task, over N placements the experts were never tuned on (`envs.placements.expert_check_seeds`:
a range of its own): the expert (noise-free, and with the demos' action noise), random actions, and another
task's expert on this task (the demos' two failure kinds). Success is gymnasium-robotics' rule (the task's
joints within 0.3 of their goal) at the end of the episode; "steps" is the first step that succeeds.
Writes benchmarks/kitchen_experts.json (resumable: a task already there is kept) and prints the table;
the verdict rule: every task's expert (with noise) >= 90 %.

    MUJOCO_GL=egl python benchmarks/kitchen_experts.py [--episodes 25] [--noise 0.1]
    MUJOCO_GL=egl python benchmarks/kitchen_experts.py --figure docs/kitchen_tasks.png   # the tasks' picture
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from open_liv.envs.placements import expert_check_seeds
from open_liv.envs.suite import get_suite

OUT = Path(__file__).with_name("kitchen_experts.json")
BAR = 0.9


def run_episode(env, seed: int, act, rng: np.random.Generator, noise: float) -> tuple[bool, int | None]:
    obs, _ = env.reset(seed=seed)
    first = None
    for t in range(env.max_path_length):
        action = np.clip(act(obs) + noise * rng.standard_normal(env.action_space.shape[0]), -1.0, 1.0)
        obs, _, _, truncated, info = env.step(action)
        if info["success"] and first is None:
            first = t
        if truncated:
            break
    return env.success(), first


def task_row(suite, task: str, episodes: int, noise: float) -> dict:
    env = suite.env(task, size=64)
    others = [t for t in suite.tasks if t != task]
    rows: dict = {}
    try:
        seeds = expert_check_seeds(task, episodes)
        kinds = {
            "expert": (lambda: suite.expert(env), 0.0),
            "expert+noise": (lambda: suite.expert(env), noise),
            "random": (None, 0.0),
            "other-expert": ("other", 0.0),
        }
        for kind, (make, kind_noise) in kinds.items():
            rng = np.random.default_rng(1)
            outcomes, steps = [], []
            start = time.perf_counter()
            for i, seed in enumerate(seeds):
                if make is None:
                    def act(obs, rng=rng):
                        return rng.uniform(-1.0, 1.0, size=env.action_space.shape[0])
                else:
                    policy = (suite.expert(env, others[i % len(others)]) if make == "other" else make())
                    act = policy.get_action
                ok, first = run_episode(env, seed, act, rng, kind_noise)
                outcomes.append(bool(ok))
                if first is not None:
                    steps.append(first + 1)
            rows[kind] = {"success": float(np.mean(outcomes)), "episodes": len(outcomes),
                          "successes": int(sum(outcomes)),
                          "median_steps": float(np.median(steps)) if steps else None,
                          "max_steps": int(max(steps)) if steps else None,
                          "seconds": round(time.perf_counter() - start, 1)}
    finally:
        env.close()
    return rows


def figure(path: Path, size: int = 160) -> None:
    """Each task's first frame and the frame where its expert succeeds (the default view), in one picture."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suite = get_suite("kitchen")
    tasks = list(suite.tasks)
    fig, axes = plt.subplots(2, len(tasks), figsize=(1.9 * len(tasks), 4.1))
    for k, task in enumerate(tasks):
        env = suite.env(task, size=size)
        env.reset(seed=expert_check_seeds(task, 1)[0])
        first = env.render()
        policy = suite.expert(env)
        for _ in range(env.max_path_length):
            if env.step(policy.get_action(None))[4]["success"]:
                break
        for row, image in enumerate((first, env.render())):
            axes[row, k].imshow(image)
            axes[row, k].set_xticks([])
            axes[row, k].set_yticks([])
        info = suite.tasks[task]
        axes[0, k].set_title(f"{task}\n\"{info.instruction}\"" + ("\n(paper)" if info.paper else ""), fontsize=8)
        env.close()
    axes[0, 0].set_ylabel("start")
    axes[1, 0].set_ylabel("expert's success")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--figure", type=Path, default=None, help="draw the tasks' picture here instead")
    parser.add_argument("--episodes", type=int, default=25)
    parser.add_argument("--noise", type=float, default=0.1, help="the demos' action noise (std)")
    parser.add_argument("--tasks", nargs="*", default=None)
    parser.add_argument("--fresh", action="store_true", help="recompute every task")
    args = parser.parse_args()
    if args.figure:
        figure(args.figure)
        return
    suite = get_suite("kitchen")
    record = json.loads(OUT.read_text()) if OUT.exists() and not args.fresh else {}
    if record.get("episodes") != args.episodes or record.get("noise") != args.noise:
        record = {}
    record.update(episodes=args.episodes, noise=args.noise, episode_steps=suite.episode_steps,
                  machine=platform.processor() or platform.machine(), rule=f"every task's expert+noise >= {BAR:.0%}")
    tasks = record.setdefault("tasks", {})
    for task in args.tasks or list(suite.tasks):
        if task in tasks:
            continue
        tasks[task] = task_row(suite, task, args.episodes, args.noise)
        OUT.write_text(json.dumps(record, indent=2) + "\n")
        print(task, {k: v["success"] for k, v in tasks[task].items()}, flush=True)
    print(f"\n{'task':<15} {'expert':>7} {'+noise':>7} {'steps (median/max)':>19} {'random':>7} {'other':>7}")
    for task, row in tasks.items():
        e, n = row["expert"], row["expert+noise"]
        steps = f"{n['median_steps']} / {n['max_steps']}"
        print(f"{task:<15} {e['success']:>7.0%} {n['success']:>7.0%} {steps:>19}"
              f" {row['random']['success']:>7.0%} {row['other-expert']['success']:>7.0%}")
    passed = all(row["expert+noise"]["success"] >= BAR for row in tasks.values())
    record["verdict"] = "pass" if passed else "fail"
    OUT.write_text(json.dumps(record, indent=2) + "\n")
    print(f"verdict ({record['rule']}): {record['verdict']}")


if __name__ == "__main__":
    main()
