"""The LCBC study: frozen representations for language-conditioned behaviour cloning in MetaWorld (the
paper's LCBC section), scored by rollouts on held-out placements.

Six tasks, --demos expert demos per task (the train split's placements, 112 px). Encoders: untrained
and trained by the reward study's rows (LIV, CLIP, VIP-I, TCN+CLIP 0.1; trained by this script into the
reward study's OUT when missing, about 12 min each, the same models the reward study scores), plus the
`--no-image` baseline. Task encodings: one-hot for every encoder; text for the encoders whose text tower
was trained (LIV, CLIP, TCN+CLIP): language vs one-hot is read only there. --seeds policy seeds each;
every policy is rolled out --episodes per task at its half-way and final checkpoints. The scripted
expert on the same placements is the ceiling. Every policy's evaluation is saved as it finishes
(RESULTS/<config>__seed<k>.json); a rerun skips finished ones. Writes RESULTS/study.md.

    python benchmarks/bc_plateau.py --reward-out runs/study        # sets --steps (15 000), ~15 min
    python benchmarks/study_bc.py --reward-out runs/study          # the study (~2.5 h on 2 cores)
    python benchmarks/study_bc.py --smoke --out /tmp/b --reward-out /tmp/b/reward --results /tmp/b/results
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np
from study_planning import reward_study

HERE = Path(__file__).resolve().parent
# encoder name -> the reward study's row
ENCODERS = {"untrained": "untrained", "liv": "liv", "clip": "clip", "vip": "vip", "tcn+clip": "tcn-0.1"}
TEXT_TRAINED = ("liv", "clip", "tcn+clip")
LABELS = {"untrained": "untrained", "liv": "LIV", "clip": "CLIP (InfoNCE only)", "vip": "VIP-I",
          "tcn+clip": "TCN+CLIP 0.1", "none": "no image (task + proprioception)"}


def configs(args) -> list[dict]:
    """(encoder, task encoding, no image) of every policy configuration."""
    out = [{"name": f"{e}__onehot", "encoder": e, "task_encoding": "onehot"} for e in args.encoders]
    out += [{"name": f"{e}__text", "encoder": e, "task_encoding": "text"} for e in args.encoders if e in TEXT_TRAINED]
    out.append({"name": "none__onehot", "encoder": "none", "task_encoding": "onehot", "no_image": True})
    return out


def encoders(args) -> dict[str, Path]:
    study = reward_study()
    reward_args = study.parse_args(["--out", str(args.reward_out)] + (["--smoke"] if args.smoke else []))
    rows = {r.name: r for r in study.rows(3)}
    dirs, train_data = {}, None
    for name in args.encoders:
        target = args.out / "encoders" / f"{ENCODERS[name]}__seed{args.model_seed}"
        if not (target / "model.safetensors").is_file():
            print(f"== encoder {name}: the reward study's row {ENCODERS[name]!r}, seed {args.model_seed}", flush=True)
            if train_data is None:
                train_data = study.make_set(args.reward_out, "train", reward_args, episodes=reward_args.episodes,
                                            failures=0, failure_kind="random", split="train")
            model, _ = study.train_row(rows[ENCODERS[name]], args.model_seed, train_data, args.reward_out,
                                       reward_args)
            model.save_pretrained(target)
        dirs[name] = target
    return dirs


def demos(args) -> Path:
    import zlib

    from open_liv.envs.demos import DemoConfig, generate

    target = args.out / "data" / f"train{args.demos}-{args.size}px-{zlib.crc32(' '.join(args.tasks).encode()):08x}"
    if not (target / ".complete").exists():
        shutil.rmtree(target, ignore_errors=True)
        generate(DemoConfig(out=target, tasks=args.tasks, episodes=args.demos, size=args.size, split="train",
                            workers=args.workers), progress=not args.smoke)
        (target / ".complete").write_text("")
    return target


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
                              lambda frames, obs: np.stack([expert.get_action(o) for o in obs]),
                              max_steps=args.max_steps)
        rates[task] = result.rate
        for env in envs:
            env.close()
    out = {"per_task": rates, "mean": float(np.mean(list(rates.values()))), "settings": study_settings(args)}
    path.write_text(json.dumps(out, indent=2) + "\n")
    return out


def table(args, results: dict[str, list[dict]], ceiling: dict) -> str:
    def ms(values):
        return f"{np.mean(values):.0%} ± {np.std(values):.0%}" if len(values) > 1 else f"{values[0]:.0%}"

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
    from open_liv.quickstart import DEFAULT_TASKS

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("runs/study_bc"))
    parser.add_argument("--reward-out", type=Path, default=Path("runs/study"))
    parser.add_argument("--results", type=Path, default=HERE / "study_bc")
    parser.add_argument("--tasks", nargs="+", default=DEFAULT_TASKS)
    parser.add_argument("--encoders", nargs="+", default=list(ENCODERS), choices=list(ENCODERS))
    parser.add_argument("--demos", type=int, default=50, help="expert demos per task")
    parser.add_argument("--steps", type=int, default=15000,  # where bc_plateau.py's held-out MSE flattens
                        help="policy steps (checkpoints at half and end)")
    parser.add_argument("--episodes", type=int, default=10, help="rollouts per task and checkpoint")
    parser.add_argument("--max-steps", type=int, default=150)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--model-seed", type=int, default=1, help="which seed of the reward study's rows")
    parser.add_argument("--size", type=int, default=112)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--table", action="store_true", help="only write study.md from the saved results")
    parser.add_argument("--smoke", action="store_true", help="1 task, 1 demo, 2 encoders, 20 steps, 1 episode")
    args = parser.parse_args(argv)
    if args.smoke:
        args.tasks, args.encoders = ["button-press"], ["untrained", "liv"]
        args.demos, args.steps, args.episodes = 1, 20, 1
        args.max_steps, args.seeds, args.size, args.workers = 10, 1, 32, 1
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    start = time.perf_counter()
    args.results.mkdir(parents=True, exist_ok=True)
    if not args.table:
        dirs, data = encoders(args), demos(args)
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
                path.write_text(json.dumps(result) + "\n")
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
