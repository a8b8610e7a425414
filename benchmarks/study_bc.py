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


def run_policy(config: dict, seed: int, data: Path, encoder_dir: Path | None, args, name: str,
               placement_set: int = 0) -> dict:
    from open_liv.policy import BCConfig, evaluate_run, train_bc
    from open_liv.policy.cloning import checkpoint_paths

    run = args.out / "policies" / name
    start = time.perf_counter()
    encoder = {"model": str(encoder_dir or "tiny-rn")}
    wanted = BCConfig(data=data, out=run, encoder=encoder, task_encoding=config["task_encoding"],
                      no_image=config.get("no_image", False), steps=args.steps, checkpoint_every=args.steps // 2,
                      seed=seed, progress=not args.smoke)
    done = (checkpoint_paths(run) and int(checkpoint_paths(run)[-1].stem.split("_")[1]) == args.steps
            and json.loads((run / "policy.json").read_text())["config"] == wanted.to_dict())
    if not done:  # a killed or differently configured training starts over: a policy trains in minutes
        shutil.rmtree(run, ignore_errors=True)
        train_bc(wanted)
    if json.loads((run / "policy.json").read_text()).get("goal_marker", True) == args.hide_goal_marker:
        raise RuntimeError(f"{run} was trained on demos {'with' if args.hide_goal_marker else 'without'} MetaWorld's "
                           f"goal marker, this study runs {'without' if args.hide_goal_marker else 'with'} it; give "
                           f"the study its own --out")
    trained = time.perf_counter() - start
    summary = evaluate_run(run, episodes_per_task=args.episodes, max_steps=args.max_steps, workers=args.workers,
                           checkpoints=args.checkpoints, videos=1 if seed == 0 else 0, placement_set=placement_set,
                           progress=not args.smoke)
    losses = [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines()
              if "loss" in line]
    return {"config": config["name"], "seed": seed, "steps": args.steps, "loss_curve": losses,
            "best": summary["best_mean_success"], "last": summary["last_mean_success"],
            "per_task_last": {t: r["success"] for t, r in
                              summary["checkpoints"][str(summary["last"])]["per_task"].items()},
            "rollouts": sum(r["episodes"] for r in summary["checkpoints"][str(summary["last"])]["per_task"].values()),
            "placement_set": placement_set,
            "h264_cosine": summary["h264_cosine"], "train_seconds": round(trained, 1),
            "seconds": round(time.perf_counter() - start, 1), "settings": study_settings(args)}


def study_settings(args) -> dict:
    """What a saved result depends on: a rerun with other settings must not reuse it."""
    settings = {k: getattr(args, k) for k in ("tasks", "demos", "steps", "episodes", "max_steps", "size", "model_seed")}
    if args.encoder_seeds is not None:  # the multi-seed design (absent from the first study's records)
        settings.update(encoder_seeds=args.encoder_seeds, placements=args.placements, checkpoints=args.checkpoints)
        del settings["model_seed"]
    for name, default in (("placements", "shared"), ("checkpoints", "all")):  # recorded whenever not the default
        if getattr(args, name) != default:
            settings[name] = getattr(args, name)
    if args.hide_goal_marker:
        settings["hide_goal_marker"] = True
    if getattr(args, "image_size", None) is not None:  # absent at its default: saved results still match
        settings["image_size"] = args.image_size
    return settings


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
        envs = [MetaWorldEnv(task, size=args.size, goal_marker=not args.hide_goal_marker) for _ in range(args.episodes)]
        result = rollout_task(envs, placement_seeds(task, args.episodes),
                              lambda frames, obs: np.stack([expert.get_action(o) for o in obs]),  # noqa: B023
                              max_steps=args.max_steps)
        rates[task] = result.rate
        for env in envs:
            env.close()
    out = {"per_task": rates, "mean": float(np.mean(list(rates.values()))), "settings": study_settings(args)}
    studylib.save_json(path, out, indent=2)
    return out


def shared_placements(runs: list[dict]) -> bool:
    """Whether a row's policies were rolled out on the same placements (the first study's design; one
    policy's placements are shared by all the row has)."""
    return len(runs) == 1 or len({r.get("placement_set", 0) for r in runs}) < len(runs)


def row_estimate(runs: list[dict]) -> studylib.Estimate:
    """A configuration's last-checkpoint success by the verdict rule (placement noise included)."""
    rollouts = runs[0].get("rollouts") or runs[0]["settings"]["episodes"] * len(runs[0]["per_task_last"])
    return studylib.rate_estimate([r["last"] for r in runs], rollouts, shared_placements(runs))


def claims(results: dict[str, list[dict]]) -> list[studylib.Claim]:
    """The readings of the LCBC section, each a comparison by the verdict rule."""
    est = {name: row_estimate(runs) for name, runs in results.items() if runs}
    out = []

    def add(claim, a, b, expect="a"):
        if a in est and b in est:
            out.append(studylib.Claim(claim, f"{LABELS[a.split('__')[0]]} {a.split('__')[1]}", est[a],
                                      f"{LABELS[b.split('__')[0]]} {b.split('__')[1]}", est[b], expect, ".0%"))

    for name in ("liv__onehot", "liv__text", "clip__onehot", "clip__text", "tcn+clip__onehot", "vip__onehot"):
        add("vision helps (a trained encoder beats no image)", name, "none__onehot")
    add("an untrained encoder is worse than no image (this study's reading, not the paper's)", "untrained__onehot",
        "none__onehot", expect="b")
    for encoding in ("onehot", "text"):
        add("LIV beats CLIP (InfoNCE only)", f"liv__{encoding}", f"clip__{encoding}")
        add("LIV beats TCN+CLIP 0.1", f"liv__{encoding}", f"tcn+clip__{encoding}")
    add("LIV beats VIP-I", "liv__onehot", "vip__onehot")
    add("language helps LIV (text beats one-hot)", "liv__text", "liv__onehot")
    add("language hurts CLIP (the paper: it hurts the baselines)", "clip__text", "clip__onehot", expect="b")
    add("language hurts TCN+CLIP (the paper: it hurts the baselines)", "tcn+clip__text", "tcn+clip__onehot",
        expect="b")
    return out


def table(args, results: dict[str, list[dict]], ceiling: dict) -> str:
    def ms(values):
        return studylib.mean_std(values, ".0%")

    everything = [r for runs in results.values() for r in runs]
    per_policy = bool(everything) and not any(shared_placements(runs) for runs in results.values() if len(runs) > 1)
    both = args.checkpoints == "all"
    encoder_seeds = sorted({r["encoder_seed"] for r in everything if r.get("encoder_seed") is not None})
    design = (f"encoder seeds {', '.join(map(str, encoder_seeds))} ({len(encoder_seeds)} models per objective), "
              if len(encoder_seeds) > 1 else f"one encoder per objective (model seed {args.model_seed}), ")
    design += ("each policy on its own placements" if per_policy else "every policy on the same placements")
    lines = [f"LCBC study: {len(args.tasks)} tasks, {args.demos} demos per task, {args.steps} steps, "
             f"{args.episodes} rollouts per task and checkpoint ({'half-way and final' if both else 'final only'}), "
             f"{design}; mean success over tasks, mean ± sample std (ddof 1) over the policies.", "",
             "| encoder | task encoding | policies | last | " + ("best of 2 | " if both else "")
             + " | ".join(args.tasks) + " (last) |",
             "|---|---|---|---|" + ("---|" if both else "") + "---|" * len(args.tasks)]
    for config in configs(args):
        runs = results.get(config["name"], [])
        if not runs:
            continue
        lines.append(f"| {LABELS[config['encoder']]} | {config['task_encoding']} | {len(runs)} | "
                     f"{ms([r['last'] for r in runs])} | " + (f"{ms([r['best'] for r in runs])} | " if both else "")
                     + " | ".join(f"{np.mean([r['per_task_last'][t] for r in runs]):.0%}" for t in args.tasks) + " |")
    if ceiling:
        lines.append(f"| scripted expert (ceiling, placement set 0) | – | – | {ceiling['mean']:.0%} | "
                     + ("– | " if both else "") + " | ".join(f"{ceiling['per_task'][t]:.0%}" for t in args.tasks)
                     + " |")
    cosines = {c["encoder"]: np.mean([r["h264_cosine"] for r in results[c["name"]]]) for c in configs(args)
               if results.get(c["name"]) and results[c["name"]][0].get("h264_cosine") is not None}
    if cosines:
        lines += ["", "Mean cosine between a rendered frame's embedding and its h264-decoded copy's (training frames "
                  "come from mp4, rollout frames are raw renders): "
                  + ", ".join(f"{LABELS[e]} {c:.4f}" for e, c in cosines.items()) + "."]
    found = claims(results)
    if found:
        lines += ["", "Claims by the verdict rule (last checkpoint):", "", *studylib.claims_table(found), "",
                  f"The rule: {studylib.VERDICT_RULE}"]
    walls = sum(r["seconds"] for runs in results.values() for r in runs)
    lines += ["", f"Wall time of the policies (training + evaluation): {walls / 3600:.2f} h."]
    return "\n".join(lines) + "\n"


def parse_args(argv=None):
    """The study's command line (studylib.parse_bc_args, with this module's docstring as its help)."""
    return studylib.parse_bc_args(argv, description=__doc__)


def policies(args) -> list[tuple[dict, int, int | None, str, int]]:
    """Every policy of the study: (configuration, policy seed, encoder seed, name, placement set), every
    configuration's first policy first. The first study: one encoder seed (--model-seed), every policy on the
    same placements. With --encoder-seeds: each encoder seed's --seeds policies, and with --placements
    per-policy the k-th policy of a configuration on the k-th placement set (the no-image baseline, which has no
    encoder, takes as many policy seeds as the others have policies)."""
    out = []
    encoder_seeds = args.encoder_seeds or [args.model_seed]
    for k in range(len(encoder_seeds) * args.seeds):
        e, seed = encoder_seeds[k % len(encoder_seeds)], k // len(encoder_seeds)
        placement_set = k if args.placements == "per-policy" else 0
        for config in configs(args):
            if args.encoder_seeds is None:
                out.append((config, seed, e, f"{config['name']}__seed{seed}", placement_set))
            elif config.get("no_image"):
                out.append((config, k, None, f"{config['name']}__seed{k}", placement_set))
            else:
                out.append((config, seed, e, f"{config['name']}__enc{e}__seed{seed}", placement_set))
    return out


def main(argv=None) -> int:
    args = parse_args(argv)
    start = time.perf_counter()
    args.results.mkdir(parents=True, exist_ok=True)
    if not args.table:
        data = studylib.bc_demos(args)
    ceiling = saved(args.results / "expert.json", args) if args.table else expert_ceiling(args)
    results: dict[str, list[dict]] = {}
    dirs: dict[int, dict[str, Path]] = {}
    for config, seed, encoder_seed, name, placement_set in policies(args):
        path = args.results / f"{name}.json"
        if saved(path, args) is None:
            if args.table:
                continue
            if encoder_seed is not None and encoder_seed not in dirs:  # trained when first needed
                dirs[encoder_seed] = studylib.bc_encoders(args, encoder_seed)
            encoder_dir = None if config.get("no_image") else dirs.get(encoder_seed, {}).get(config["encoder"])
            print(f"== {name}", flush=True)
            result = run_policy(config, seed, data, encoder_dir, args, name, placement_set)
            result["encoder_seed"] = encoder_seed
            studylib.save_json(path, result)
            print(f"   {name}: last {result['last']:.0%}, best {result['best']:.0%} ({result['seconds']:.0f} s)",
                  flush=True)
        results.setdefault(config["name"], []).append(json.loads(path.read_text()))
    text = table(args, results, ceiling)
    (args.results / "study.md").write_text(text)
    print(text)
    print(f"wrote {args.results}/study.md ({(time.perf_counter() - start) / 60:.1f} min this run)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
