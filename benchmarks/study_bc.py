"""The LCBC study: frozen representations for language-conditioned behaviour cloning in MetaWorld (the
paper's LCBC section), scored by rollouts on held-out placements.

Six tasks, --demos expert demos per task (the train split's placements, 112 px). Encoders: untrained
and trained by the reward study's rows (LIV, CLIP, VIP-I, TCN+CLIP 0.1; trained by this script into the
reward study's OUT when missing, about 12 min each, the same models the reward study scores), plus the
`--no-image` baseline. Task encodings: one-hot for every encoder; text for the encoders whose text tower
was trained (LIV, CLIP, TCN+CLIP): language vs one-hot is read only there. --seeds policy seeds each;
every policy is rolled out --episodes per task at its half-way and final checkpoints. The scripted
expert on the same placements is the ceiling. Every policy's evaluation is saved as it finishes
(RESULTS/<config>__seed<k>.json); a rerun skips finished ones. Writes RESULTS/study.md. The settings, the
encoders and the demos are in studylib.py (shared with bc_plateau.py).

    python benchmarks/bc_plateau.py --reward-out runs/study        # sets --steps (15 000), ~15 min
    python benchmarks/study_bc.py --reward-out runs/study          # the study (~2.5 h on 2 cores)
    python benchmarks/study_bc.py --smoke --out /tmp/b --reward-out /tmp/b/reward --results /tmp/b/results
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import studylib

TEXT_TRAINED = ("liv", "clip", "tcn+clip")
LABELS = {"untrained": "untrained", "liv": "LIV", "clip": "CLIP (InfoNCE only)", "vip": "VIP-I",
          "tcn+clip": "TCN+CLIP 0.1", "none": "no image (task + proprioception)"}


def configs(args) -> list[dict]:
    """(encoder, task encoding, no image) of every policy configuration."""
    out = [{"name": f"{e}__onehot", "encoder": e, "task_encoding": "onehot"} for e in args.encoders]
    out += [{"name": f"{e}__text", "encoder": e, "task_encoding": "text"} for e in args.encoders if e in TEXT_TRAINED]
    out.append({"name": "none__onehot", "encoder": "none", "task_encoding": "onehot", "no_image": True})
    return out


def run_policy(config: dict, seed: int, data: Path, dirs: dict, args) -> dict:
    from open_liv.policy import BCConfig, evaluate_run, train_bc
    from open_liv.policy.training import checkpoint_paths

    run = args.out / "policies" / f"{config['name']}__seed{seed}"
    start = time.perf_counter()
    encoder = {"model": str(dirs.get(config["encoder"], dirs.get("untrained", "tiny-rn")))}
    wanted = BCConfig(data=data, out=run, encoder=encoder, task_encoding=config["task_encoding"],
                      no_image=config.get("no_image", False), steps=args.steps, checkpoint_every=args.steps // 2,
                      seed=seed, progress=not args.smoke)
    done = (checkpoint_paths(run) and int(checkpoint_paths(run)[-1].stem.split("_")[1]) == args.steps
            and json.loads((run / "policy.json").read_text())["config"] == wanted.to_dict())
    if not done:  # a killed or differently configured training starts over: a policy trains in minutes
        shutil.rmtree(run, ignore_errors=True)
        train_bc(wanted)
    trained = time.perf_counter() - start
    summary = evaluate_run(run, episodes_per_task=args.episodes, max_steps=args.max_steps, workers=args.workers,
                           videos=1 if seed == 0 else 0, progress=not args.smoke)
    losses = [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines()
              if "loss" in line]
    return {"config": config["name"], "seed": seed, "steps": args.steps, "loss_curve": losses,
            "best": summary["best_mean_success"], "last": summary["last_mean_success"],
            "per_task_last": {t: r["success"] for t, r in
                              summary["checkpoints"][str(summary["last"])]["per_task"].items()},
            "h264_cosine": summary["h264_cosine"], "train_seconds": round(trained, 1),
            "seconds": round(time.perf_counter() - start, 1), "settings": study_settings(args)}


def study_settings(args) -> dict:
    """What a saved result depends on: a rerun with other settings must not reuse it."""
    return {k: getattr(args, k) for k in ("tasks", "demos", "steps", "episodes", "max_steps", "size", "model_seed")}


def saved(path: Path, args) -> dict | None:
    if not path.exists():
        return None
    result = json.loads(path.read_text())
    if result.get("settings") != study_settings(args):
        raise ValueError(f"{path} comes from a study with other settings ({result.get('settings')}); pick another "
                         f"--results or delete it")
    return result


def expert_ceiling(args) -> dict:
    """The scripted expert (noise-free) on the evaluation placements: the ceiling."""
    import warnings

    from open_liv.envs.metaworld import MetaWorldEnv, expert_policy
    from open_liv.policy.rollouts import placement_seeds, rollout_task

    path = args.results / "expert.json"
    if saved(path, args) is not None:
        return saved(path, args)
    warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
    rates = {}
    for task in args.tasks:
        expert = expert_policy(task)
        envs = [MetaWorldEnv(task, size=args.size) for _ in range(args.episodes)]
        result = rollout_task(envs, placement_seeds(task, args.episodes),
                              lambda frames, obs: np.stack([expert.get_action(o) for o in obs]),  # noqa: B023
                              max_steps=args.max_steps)
        rates[task] = result.rate
        for env in envs:
            env.close()
    out = {"per_task": rates, "mean": float(np.mean(list(rates.values()))), "settings": study_settings(args)}
    studylib.save_json(path, out, indent=2)
    return out


def table(args, results: dict[str, list[dict]], ceiling: dict) -> str:
    def ms(values):
        return studylib.mean_std(values, ".0%")

    lines = [f"LCBC study: {len(args.tasks)} tasks, {args.demos} demos per task, {args.steps} steps, "
             f"{args.episodes} rollouts per task and checkpoint (half-way and final), mean success over tasks, "
             "mean ± population std over policy seeds.", "",
             "| encoder | task encoding | seeds | last | best of 2 | " + " | ".join(args.tasks) + " (last) |",
             "|---|---|---|---|---|" + "---|" * len(args.tasks)]
    for config in configs(args):
        runs = results.get(config["name"], [])
        if not runs:
            continue
        lines.append(f"| {LABELS[config['encoder']]} | {config['task_encoding']} | {len(runs)} | "
                     f"{ms([r['last'] for r in runs])} | {ms([r['best'] for r in runs])} | "
                     + " | ".join(f"{np.mean([r['per_task_last'][t] for r in runs]):.0%}" for t in args.tasks) + " |")
    lines.append(f"| scripted expert (ceiling) | – | – | {ceiling['mean']:.0%} | – | "
                 + " | ".join(f"{ceiling['per_task'][t]:.0%}" for t in args.tasks) + " |")
    cosines = {c["encoder"]: np.mean([r["h264_cosine"] for r in results[c["name"]]]) for c in configs(args)
               if results.get(c["name"]) and results[c["name"]][0].get("h264_cosine") is not None}
    if cosines:
        lines += ["", "Mean cosine between a rendered frame's embedding and its h264-decoded copy's (training frames "
                  "come from mp4, rollout frames are raw renders): "
                  + ", ".join(f"{LABELS[e]} {c:.4f}" for e, c in cosines.items()) + "."]
    walls = sum(r["seconds"] for runs in results.values() for r in runs)
    lines += ["", f"Wall time of the policies (training + evaluation): {walls / 3600:.2f} h."]
    return "\n".join(lines) + "\n"


def parse_args(argv=None):
    """The study's command line (studylib.parse_bc_args, with this module's docstring as its help)."""
    return studylib.parse_bc_args(argv, description=__doc__)


def main(argv=None) -> int:
    args = parse_args(argv)
    start = time.perf_counter()
    args.results.mkdir(parents=True, exist_ok=True)
    if not args.table:
        dirs, data = studylib.bc_encoders(args), studylib.bc_demos(args)
    ceiling = saved(args.results / "expert.json", args) if args.table else expert_ceiling(args)
    results: dict[str, list[dict]] = {}
    for seed in range(args.seeds):  # every configuration's seed 0 first
        for config in configs(args):
            path = args.results / f"{config['name']}__seed{seed}.json"
            if saved(path, args) is None:
                if args.table:
                    continue
                print(f"== {config['name']}, seed {seed}", flush=True)
                result = run_policy(config, seed, data, dirs, args)
                studylib.save_json(path, result)
                print(f"   {config['name']} seed {seed}: last {result['last']:.0%}, best {result['best']:.0%} "
                      f"({result['seconds']:.0f} s)", flush=True)
            results.setdefault(config["name"], []).append(json.loads(path.read_text()))
    text = table(args, results, ceiling)
    (args.results / "study.md").write_text(text)
    print(text)
    print(f"wrote {args.results}/study.md ({(time.perf_counter() - start) / 60:.1f} min this run)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
