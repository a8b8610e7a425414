"""What an RL study run costs, before and after issue 52's changes, in one process: SAC (SB3) on
drawer-close with the oracle reward and with a LIV model's reward (tiny-rn at random weights: its speed
does not depend on them), each under four settings, one change at a time:

- `as the pilot ran`: 1 update per env step (what `--updates-per-step 0.5` ran with one env before the
  update schedule), every evaluation scored in the model's reward, 2 torch threads;
- `1 thread`: the same at 1 torch thread (the study places two runs side by side, one per core);
- `+ final scoring`: evaluations before the last record success and the env's return only (no render,
  no encode: `--eval-reward final`, the default now);
- `+ 0.5 updates`: the settings' 0.5 updates per env step, as the schedule now runs them.

Reports env steps/s and CPU seconds per run (process time: every thread of the process).

    python benchmarks/rl_run_cost.py [--steps 2250] [--out benchmarks/rl_run_cost.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import studylib  # noqa: E402

TASK = "drawer-close"
SETTINGS = {  # name: (legacy schedule, --eval-reward, threads, --updates-per-step)
    "as the pilot ran": (True, "every", 2, 0.5),
    "1 thread": (True, "every", 1, 0.5),
    "+ final scoring": (True, "final", 1, 0.5),
    "+ 0.5 updates": (False, "final", 1, 0.5),
}


def one_run(reward: str, setting: str, steps: int, model: Path | None, out: Path) -> dict:
    import torch

    from open_liv.modelspec import ModelSpec
    from open_liv.rl import learner
    from open_liv.rl.config import RLConfig, legacy_schedule

    legacy, scoring, threads, per_step = SETTINGS[setting]
    config = RLConfig(task=TASK, out=out, reward=reward, steps=steps, episode_steps=150, learning_starts=steps // 3,
                      eval_every=steps // 3, eval_episodes=5, updates_per_step=per_step, eval_reward=scoring,
                      threads=threads, progress=False, size=112,
                      reward_model=ModelSpec(model=str(model)) if model is not None else ModelSpec())
    real = learner.run_schedule
    if legacy:  # what runs before the update schedule ran
        learner.run_schedule = lambda config, recorded, resume: legacy_schedule(config.updates_per_step, config.envs)
    try:
        cpu, wall = time.process_time(), time.perf_counter()
        result = learner.train_rl(config)
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    finally:
        learner.run_schedule = real
        torch.set_num_threads(2)
    updates = json.loads((out / "rl.json").read_text())["updates"]
    return {"steps": result.step, "cpu_s": round(cpu, 1), "wall_s": round(wall, 1),
            "steps_per_s": round(result.step / wall, 1), "updates_per_env_step": updates["per_env_step"]
            if not legacy else legacy_schedule(per_step, 1).per_env_step}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2250)
    parser.add_argument("--rewards", nargs="+", default=["oracle-dense", "model"])
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "rl_run_cost.json")
    args = parser.parse_args(argv)
    from open_liv import create_model
    from open_liv.envs.metaworld import select_gl_backend

    select_gl_backend()
    results: dict = {"machine": studylib.describe(), "task": TASK, "steps": args.steps, "runs": {}}
    with tempfile.TemporaryDirectory() as tmp:
        model = Path(tmp) / "tiny-rn"
        create_model("tiny-rn").save_pretrained(model)
        for reward in args.rewards:
            results["runs"][reward] = {}
            for setting in SETTINGS:
                row = one_run(reward, setting, args.steps, model if reward == "model" else None,
                              Path(tmp) / f"{reward}-{len(results['runs'][reward])}")
                results["runs"][reward][setting] = row
                print(f"{reward:13s} {setting:17s} {row['steps_per_s']:6.1f} env steps/s, {row['cpu_s']:6.1f} CPU-s, "
                      f"{row['wall_s']:6.1f} s wall ({row['updates_per_env_step']:g} updates per env step)", flush=True)
    args.out.write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
