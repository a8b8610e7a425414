"""Where the LCBC study's policy loss plateaus: sets `study_bc.py --steps`.

One policy (LIV encoder of the reward study, one-hot task, hand proprioception, the default MLP) on the
study's demos, trained for --steps with a checkpoint every --every steps; each checkpoint's action MSE on
held-out expert demos (the heldout split's placements, never the rollout placements) beside the training
loss. The study's step count is the first checkpoint whose held-out MSE is within --tolerance of the best.
Writes RESULTS/plateau.json and prints the table.

    python benchmarks/bc_plateau.py --reward-out runs/study          # ~15 min on 2 cores (demos cached)
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import studylib


def heldout_demos(args) -> Path:
    from open_liv.envs.demos import DemoConfig, generate

    target = args.out / "data" / f"heldout{args.val_demos}-{args.size}px"
    if not (target / ".complete").exists():
        shutil.rmtree(target, ignore_errors=True)
        generate(DemoConfig(out=target, tasks=args.tasks, episodes=args.val_demos, size=args.size, split="heldout",
                            workers=args.workers))
        (target / ".complete").write_text("")
    return target


def main(argv=None) -> int:
    import torch

    from open_liv.data import open_dataset
    from open_liv.policy import BCConfig, load_policy, train_bc
    from open_liv.policy.cloning import checkpoint_paths, demo_arrays

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=40000)
    parser.add_argument("--every", type=int, default=2500)
    parser.add_argument("--val-demos", type=int, default=5, help="held-out expert demos per task")
    parser.add_argument("--tolerance", type=float, default=0.05, help="relative to the best held-out MSE")
    own, rest = parser.parse_known_args(argv)
    args = studylib.parse_bc_args(rest + ["--encoders", "liv"])
    args.val_demos = own.val_demos
    dirs = studylib.bc_encoders(args)
    data, val = studylib.bc_demos(args), heldout_demos(args)
    run = args.out / "plateau"
    config = BCConfig(data=data, out=run, encoder={"model": str(dirs["liv"])}, task_encoding="onehot",
                      steps=own.steps, checkpoint_every=own.every, log_every=own.every // 5, seed=0)
    start = time.perf_counter()
    shutil.rmtree(run, ignore_errors=True)
    train_bc(config)
    seconds = time.perf_counter() - start
    inputs, actions, _, _ = demo_arrays(open_dataset(val), config, config.encoder.load())
    logged = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if '"loss"' in line]
    rows = []
    for path in checkpoint_paths(run):
        policy, _, step = load_policy(run, path)
        with torch.no_grad():
            mse = float(torch.nn.functional.mse_loss(policy(torch.from_numpy(inputs)), torch.from_numpy(actions)))
        train = [r["loss"] for r in logged if step - own.every < r["step"] <= step]
        rows.append({"step": step, "train_loss": float(np.mean(train)), "heldout_mse": mse})
    best = min(r["heldout_mse"] for r in rows)
    chosen = next(r["step"] for r in rows if r["heldout_mse"] <= best * (1 + own.tolerance))
    result = {"rows": rows, "chosen_steps": chosen, "tolerance": own.tolerance, "train_seconds": round(seconds, 1),
              "heldout_frames": len(actions), "demos_per_task": args.demos, "tasks": args.tasks,
              "command": "python benchmarks/bc_plateau.py " + " ".join(argv or sys.argv[1:])}
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / "plateau.json").write_text(json.dumps(result, indent=2) + "\n")
    print("| step | training loss | held-out action MSE |\n|---|---|---|")
    for r in rows:
        print(f"| {r['step']} | {r['train_loss']:.4f} | {r['heldout_mse']:.4f} |")
    print(f"chosen --steps {chosen}: the first checkpoint within {own.tolerance:.0%} of the best held-out MSE "
          f"({best:.4f}); training took {seconds:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
