"""The planning study: LIV rewards for model-based planning in MetaWorld (the paper's planning section,
LOREL's protocol on the true simulator instead of LOREL's learned SV2P video model).

Each episode starts from the scripted expert's state k steps before its first success on a held-out
placement (seeds no demo split uses). One open-loop CEM plan of 20 actions (200 sequences, top 10 %
elites, 1 or 3 iterations) is searched on the simulator, scored by the reward of each sequence's final
frame (or, for the oracle, MetaWorld's reward of the final state), and the best sequence is executed;
success = MetaWorld's flag at any executed step.

Stages, each saved as it finishes (a rerun skips finished work; episodes are saved one by one):
  1. k per task: the largest of K_CANDIDATES at which random actions succeed in <= 10 % and the oracle
     (CEM-1) in >= 80 % of the episodes (the scan stops at the first k where the oracle falls below 80 %;
     when no grid point meets the rule, the steps between the last two are tried); both rates are
     reported for every k tried.
  2. CEM-1 for every reward: oracle, cpu-small-vipl (LIV + VIP-L, the reward study's choice until its
     decision made plain LIV the `cpu-small` preset on 2026-12-15), LIV, CLIP, untrained.
  3. The random-goal control: CEM-1 under another task's instruction (success on the intended task
     must fall).
  4. MPPI with a receding horizon for the oracle and the best learned reward (cpu-small-vipl).
  5. CEM-3 for every reward (a stronger optimiser exploits weak rewards; the longest stage, last).
The learned rewards are the reward study's rows (benchmarks/study_rewards.py), trained by this script
into the reward study's OUT when their model is missing (about 12 min each, studylib.train_reward_row),
the same models the reward study scores. Writes RESULTS/study.md (the tables) beside the per-cell JSON files.

    python benchmarks/study_planning.py --reward-out runs/study           # the study (~3.5 h on 2 cores)
    python benchmarks/study_planning.py --table                           # study.md from the cells so far
    python benchmarks/study_planning.py --smoke --out /tmp/p --reward-out /tmp/p/reward --results /tmp/p/results
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import studylib

HERE = Path(__file__).resolve().parent
TASKS = ["drawer-close", "button-press", "faucet-open", "drawer-open", "door-open"]
K_CANDIDATES = (5, 10, 15, 20, 30)
# reward name -> the reward study's row (None: MetaWorld's own reward)
REWARDS = {"oracle": None, "cpu-small-vipl": "best", "liv": "liv", "clip": "clip", "untrained": "untrained"}
LABELS = {"oracle": "oracle (MetaWorld reward)", "cpu-small-vipl": "cpu-small-vipl (LIV + VIP-L)", "liv": "LIV",
          "clip": "CLIP (InfoNCE only)", "untrained": "untrained", "random": "random actions"}


def models(args) -> dict[str, Path]:
    """A model directory per learned reward: the reward study's runs (trained when missing)."""
    dirs = {}
    for name in args.rewards:
        row_name = REWARDS[name]
        if row_name is None:
            continue
        target = args.out / "models" / f"{row_name}__seed{args.model_seed}"
        if not (target / "model.safetensors").is_file():
            run = args.reward_out / "runs" / f"{row_name}__seed{args.model_seed}"
            if (run / "checkpoints").is_dir() and not (run / "final" / "model.safetensors").is_file():
                raise RuntimeError(f"{run} is a reward-study run that has not finished (it may be training now); "
                                   f"let the reward study finish it first")
            print(f"== model for {name}: the reward study's row {row_name!r}, seed {args.model_seed}", flush=True)
            studylib.train_reward_row(row_name, args.model_seed, args.reward_out, args.smoke).save_pretrained(target)
        dirs[name] = target
    return dirs


def settings_for(task: str, reward: str, k: int, args, model_dirs, *, planner="cem", iterations=1, text=None):
    from open_liv.modelspec import ModelSpec
    from open_liv.planning import CEMConfig, MPPIConfig, PlanSettings

    learned = reward not in ("oracle", "random")
    return PlanSettings(task=task, planner="random" if reward == "random" else planner,
                        reward="none" if reward == "random" else ("oracle" if reward == "oracle" else "model"),
                        model=ModelSpec(str(model_dirs[reward])) if learned else None,
                        text=text, steps_before_success=k, size=args.size,
                        cem=CEMConfig(horizon=args.horizon, population=args.population, iterations=iterations),
                        mppi=MPPIConfig(), steps=args.horizon, seed=args.seed)


def cell(name: str, settings, args, model_dirs, reward: str) -> dict:
    """One (task, reward, planner) cell: its episodes planned (resumably) and its summary saved."""
    from open_liv.planning import plan_to_folder, settings_record

    path = args.results / "cells" / f"{name}.json"
    model_id = str(model_dirs.get(reward)) if reward in model_dirs else None
    if path.exists():
        saved = json.loads(path.read_text())
        if saved["settings"] != settings_record(settings, model_id):
            raise ValueError(f"{path} was planned with other settings (e.g. another k); delete it to plan it again")
        if saved["episodes"] + saved["skipped"] != args.episodes:
            raise ValueError(f"{path} holds {saved['episodes'] + saved['skipped']} episodes, not --episodes "
                             f"{args.episodes}; delete it to plan it again")
        return saved
    start = time.perf_counter()
    summary = plan_to_folder(settings, args.episodes, args.out / "cells" / name, model_id=model_id,
                             workers=args.workers, videos=args.videos, progress=not args.smoke)
    summary = {"cell": name, **{k: summary[k] for k in ("task", "planner", "reward", "text", "steps_before_success",
                                                         "episodes", "successes", "success_rate", "skipped",
                                                         "seconds_per_episode", "seconds_split")},
               "settings": summary["settings"], "wall_seconds": round(time.perf_counter() - start, 1)}
    if reward not in ("oracle", "random"):
        summary["value_gain"] = value_gain(args.out / "cells" / name / "episodes")
    path.parent.mkdir(parents=True, exist_ok=True)
    studylib.save_json(path, summary, indent=2)
    print(f"   {name}: {summary['successes']}/{summary['episodes']} ({summary['wall_seconds']:.0f} s)", flush=True)
    return summary


def choose_k(task: str, args, model_dirs) -> dict:
    """Scan K_CANDIDATES upwards; keep the largest k with random <= 10 % and oracle >= 80 %."""
    path = args.results / "k" / f"{task}.json"
    study = {k: getattr(args, k) for k in ("episodes", "population", "horizon", "size", "seed", "model_seed")}
    study["k_candidates"] = list(args.k_candidates)
    if path.exists():
        saved = json.loads(path.read_text())
        if saved.get("study") != study:
            raise ValueError(f"{path} chose k in a study with other settings ({saved.get('study')}); pick another "
                             f"--results or delete it")
        return saved
    tried, chosen = [], None

    def attempt(k: int) -> dict:
        rates = {}
        for reward in ("random", "oracle"):
            summary = cell(f"k/{task}__k{k}__{reward}", settings_for(task, reward, k, args, model_dirs), args,
                           model_dirs, reward)
            rates[reward] = summary["success_rate"]
        tried.append({"k": k, **rates})
        return rates

    for k in args.k_candidates:
        rates = attempt(k)
        if rates["oracle"] < 0.8:
            break  # harder starts only lower the oracle's rate
        if rates["random"] <= 0.1:
            chosen = k
    if chosen is None and len(tried) >= 2:  # the grid stepped over the window: try the steps in between
        for k in range(tried[-2]["k"] + 1, tried[-1]["k"]):
            rates = attempt(k)
            if rates["oracle"] < 0.8:
                break
            if rates["random"] <= 0.1:
                chosen = k
        tried.sort(key=lambda t: t["k"])
    fallback = chosen is None
    if fallback:  # no k meets both: the one that separates the oracle from random the most
        chosen = max(tried, key=lambda t: t["oracle"] - t["random"])["k"]
    result = {"task": task, "k": chosen, "meets_rule": not fallback, "tried": tried, "study": study}
    path.parent.mkdir(parents=True, exist_ok=True)
    studylib.save_json(path, result, indent=2)
    print(f"== {task}: k = {chosen} ({'meets' if not fallback else 'no k meets'} the rule; tried "
          + ", ".join(f"k {t['k']}: random {t['random']:.0%} oracle {t['oracle']:.0%}" for t in tried) + ")",
          flush=True)
    return result


def other_instruction(task: str) -> tuple[str, str]:
    """The random-goal control's instruction for a task: the next task's in the study's list."""
    from open_liv.tasks import get_task

    other = TASKS[(TASKS.index(task) + 1) % len(TASKS)] if task in TASKS else "button-press"
    return other, get_task(other).instruction


def rate(results: dict, name: str) -> str:
    r = results.get(name)
    return "–" if r is None or r["success_rate"] is None else f"{r['success_rate']:.0%}"


def value_gain(episodes_dir: Path) -> dict:
    """Mean value gain of the executed plan (its final value minus the start's) over the solved and the
    failed episodes of a cell, with their counts (saved in the cell, so the table needs no episode files)."""
    episodes = [json.loads(p.read_text()) for p in sorted(episodes_dir.glob("*.json"))]
    gains = {ok: [e["plan_scores"][0] - e["values"][0] for e in episodes if e["success"] is ok] for ok in (True, False)}
    return {kind: {"mean": round(float(np.mean(g)), 6) if g else None, "episodes": len(g)}
            for kind, g in zip(("solved", "failed"), gains.values())}


def value_gains(results: dict, args, suffix: str) -> list[str]:
    """The value-gain table: does a learned value rank a solved plan above a failed one of the same task?"""
    out = ["", f"Value gain of the executed plan ({suffix}), solved / failed episodes (count), learned rewards:", "",
           "| reward | " + " | ".join(args.tasks) + " |", "|---|" + "---|" * len(args.tasks)]
    for reward in [r for r in REWARDS if r != "oracle"]:
        gains = [results.get(f"{task}__{reward}__{suffix}", {}).get("value_gain") for task in args.tasks]
        if all(gains):
            out.append(f"| {LABELS[reward]} | " + " | ".join(
                " / ".join("– (0)" if g[kind]["mean"] is None else f"{g[kind]['mean']:.3f} ({g[kind]['episodes']})"
                           for kind in ("solved", "failed")) for g in gains) + " |")
    return out if len(out) > 5 else []


def tables(args) -> str:
    results = {json.loads(p.read_text())["cell"]: json.loads(p.read_text())
               for p in (args.results / "cells").rglob("*.json")}
    ks = {t: json.loads((args.results / "k" / f"{t}.json").read_text()) for t in args.tasks
          if (args.results / "k" / f"{t}.json").exists()}
    lines = [f"Planning study: {len(args.tasks)} tasks, {args.episodes} episodes per cell, CEM {args.population} "
             f"sequences x {args.horizon} actions, top 10 % elites; rewards from the reward study's seed-"
             f"{args.model_seed} models.", "", "Warm starts (k expert steps before success) and the rule's check:", "",
             "| task | k | random actions | oracle CEM-1 | k tried (random / oracle) |", "|---|---|---|---|---|"]
    for task, k in ks.items():
        chosen = next(t for t in k["tried"] if t["k"] == k["k"])
        lines.append(f"| {task} | {k['k']}{'' if k['meets_rule'] else ' (rule not met)'} | {chosen['random']:.0%} | "
                     f"{chosen['oracle']:.0%} | " + ", ".join(f"{t['k']}: {t['random']:.0%} / {t['oracle']:.0%}"
                                                             for t in k["tried"]) + " |")

    def grid(title: str, suffix: str, rewards) -> list[str]:
        out = ["", title, "", "| reward | " + " | ".join(args.tasks) + " | mean | episodes |",
               "|---|" + "---|" * (len(args.tasks) + 2)]
        for reward in rewards:
            names = [f"{task}__{reward}__{suffix}" for task in args.tasks]
            found = [results[n] for n in names if n in results]
            if not found:
                continue
            mean = np.mean([r["success_rate"] for r in found])
            partial = "" if len(found) == len(names) else f" ({len(found)} of {len(names)} tasks)"
            out.append(f"| {LABELS[reward]} | " + " | ".join(rate(results, n) for n in names)
                       + f" | **{mean:.0%}**{partial} | {sum(r['episodes'] for r in found)} |")
        return out if len(out) > 5 else out[:3] + ["(not run yet)"]

    lines += grid("CEM, 1 iteration (success rate per task):", "cem1", REWARDS)
    lines += grid("CEM, 3 iterations:", "cem3", REWARDS)
    lines += grid("Random-goal control, CEM-1 under the next task's instruction (success on the intended task):",
                  "cem1-othergoal", [r for r in REWARDS if r != "oracle"])
    lines += grid("MPPI, receding horizon (VIP's defaults: horizon 12, 32 sequences, kappa 5 on S / (1 - gamma)), "
                  "20 steps:",
                  "mppi", ["oracle", "cpu-small-vipl"])
    lines += value_gains(results, args, "cem3")
    walls = sum(r["wall_seconds"] for r in results.values())
    lines += ["", f"Wall time of all cells: {walls / 3600:.2f} h ({args.workers} planning process"
              f"{'es' if args.workers > 1 else ''})."]
    return "\n".join(lines) + "\n"


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("runs/study_planning"), help="episodes and models")
    parser.add_argument("--reward-out", type=Path, default=Path("runs/study"),
                        help="the reward study's OUT: its demos and trained runs (models are trained there if missing)")
    parser.add_argument("--results", type=Path, default=HERE / "study_planning")
    parser.add_argument("--tasks", nargs="+", default=TASKS)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--population", type=int, default=200)
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--size", type=int, default=112)
    parser.add_argument("--model-seed", type=int, default=1, help="which seed of the reward study's rows")
    parser.add_argument("--seed", type=int, default=0, help="placements and planner noise")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--videos", type=int, default=1, help="MP4 + GIF of the first N episodes per cell")
    parser.add_argument("--rewards", nargs="+", default=list(REWARDS), choices=list(REWARDS))
    parser.add_argument("--stages", nargs="+", default=["cem1", "othergoal", "mppi", "cem3"],
                        choices=["cem1", "othergoal", "cem3", "mppi"])
    parser.add_argument("--table", action="store_true", help="only write study.md from the saved cells")
    parser.add_argument("--smoke", action="store_true",
                        help="1 task, 1 episode, 3 rewards, one k, small plans, 32 px, 1 worker")
    args = parser.parse_args(argv)
    args.k_candidates = K_CANDIDATES
    if args.smoke:
        args.tasks, args.episodes, args.population, args.horizon = ["button-press"], 1, 16, 6
        args.size, args.workers, args.videos, args.k_candidates = 32, 1, 0, (5,)
        args.rewards = ["oracle", "cpu-small-vipl", "untrained"]
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    start = time.perf_counter()
    args.results.mkdir(parents=True, exist_ok=True)
    if args.table:
        (args.results / "study.md").write_text(tables(args))
        print((args.results / "study.md").read_text())
        return 0
    model_dirs = models(args)
    ks = {task: choose_k(task, args, model_dirs)["k"] for task in args.tasks}
    stages = {
        "cem1": [(task, reward, "cem1", dict(iterations=1)) for task in args.tasks for reward in args.rewards],
        "othergoal": [(task, reward, "cem1-othergoal", dict(iterations=1, text=other_instruction(task)[1]))
                      for task in args.tasks for reward in args.rewards if reward != "oracle"],
        "cem3": [(task, reward, "cem3", dict(iterations=3)) for task in args.tasks for reward in args.rewards],
        "mppi": [(task, reward, "mppi", dict(planner="mppi")) for task in args.tasks for reward in args.rewards
                 if reward in ("oracle", "cpu-small-vipl")],
    }
    for stage in args.stages:
        for task, reward, suffix, options in stages[stage]:
            cell(f"{task}__{reward}__{suffix}", settings_for(task, reward, ks[task], args, model_dirs, **options),
                 args, model_dirs, reward)
    text = tables(args)
    (args.results / "study.md").write_text(text)
    print(text)
    print(f"wrote {args.results}/study.md ({(time.perf_counter() - start) / 60:.1f} min this run)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
