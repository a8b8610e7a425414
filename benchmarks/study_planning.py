"""The planning study: LIV rewards for model-based planning in MetaWorld (the paper's planning section):
LOREL's CEM settings, but on the true simulator instead of the paper's learned SV2P video model, in
one-object MetaWorld v3 scenes instead of LOREL's shared tabletop, and from expert warm starts LOREL does
not have (RESULTS.md lists every departure).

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
  5. CEM-3 for every reward (a stronger optimiser exploits weak rewards; the longest stage).
  6. k-heldout: k chosen again by the same rule on --k-seed's placements, which no evaluated cell uses.
  7. ceiling: the oracle's cells with every candidate's success recorded (`candidate_success_rate`): at
     CEM-1 the candidates do not depend on the reward, so that is every CEM-1 cell's ceiling. A cell saved
     before candidates were recorded is planned again and must reproduce its saved successes.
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
LABELS = {"oracle": "oracle (MetaWorld's shaped reward of the final state)",  # a reference, not a ceiling
          "cpu-small-vipl": "cpu-small-vipl (LIV + VIP-L)", "liv": "LIV",
          "clip": "CLIP (InfoNCE only)", "untrained": "untrained", "random": "random actions"}


def models(args) -> dict[str, Path]:
    """A model directory per learned reward: the reward study's runs (trained when missing)."""
    dirs = {}
    for name in args.rewards:
        row_name = REWARDS[name]
        if row_name is None:
            continue
        target = args.out / "models" / (f"{row_name}__seed{args.model_seed}"
                                        + ("" if args.image_size is None else f"-{args.image_size}px"))
        if not (target / "model.safetensors").is_file():
            run = args.reward_out / "runs" / f"{row_name}__seed{args.model_seed}"
            if (run / "checkpoints").is_dir() and not (run / "final" / "model.safetensors").is_file():
                raise RuntimeError(f"{run} is a reward-study run that has not finished (it may be training now); "
                                   f"let the reward study finish it first")
            print(f"== model for {name}: the reward study's row {row_name!r}, seed {args.model_seed}", flush=True)
            studylib.train_reward_row(row_name, args.model_seed, args.reward_out, args.smoke,
                                      image_size=args.image_size).save_pretrained(target)
        dirs[name] = target
    return dirs


def settings_for(task: str, reward: str, k: int, args, model_dirs, *, planner="cem", iterations=1, text=None,
                 seed=None):
    from open_liv.modelspec import ModelSpec
    from open_liv.planning import CEMConfig, MPPIConfig, PlanSettings

    learned = reward not in ("oracle", "random")
    return PlanSettings(task=task, planner="random" if reward == "random" else planner,
                        reward="none" if reward == "random" else ("oracle" if reward == "oracle" else "model"),
                        model=ModelSpec(str(model_dirs[reward])) if learned else None,
                        text=text, steps_before_success=k, size=args.size,
                        cem=CEMConfig(horizon=args.horizon, population=args.population, iterations=iterations),
                        mppi=MPPIConfig(), steps=args.horizon, seed=args.seed if seed is None else seed)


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
                                                         "seconds_per_episode", "seconds_split",
                                                         "candidate_success_rate")},
               "settings": summary["settings"], "wall_seconds": round(time.perf_counter() - start, 1)}
    if reward not in ("oracle", "random"):
        summary["value_gain"] = value_gain(args.out / "cells" / name / "episodes")
    path.parent.mkdir(parents=True, exist_ok=True)
    studylib.save_json(path, summary, indent=2)
    print(f"   {name}: {summary['successes']}/{summary['episodes']} ({summary['wall_seconds']:.0f} s)", flush=True)
    return summary


def choose_k(task: str, args, model_dirs, seed: int | None = None) -> dict:
    """Scan K_CANDIDATES upwards; keep the largest k with random <= 10 % and oracle >= 80 %. With `seed`
    (the --k-seed stage), on that planner seed's placements, which the evaluated cells never start from."""
    folder = "k" if seed is None else f"k-seed{seed}"
    path = args.results / folder / f"{task}.json"
    study = {k: getattr(args, k) for k in ("episodes", "population", "horizon", "size", "seed", "model_seed")}
    study["k_candidates"] = list(args.k_candidates)
    if seed is not None:
        study["seed"] = seed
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
            summary = cell(f"{folder}/{task}__k{k}__{reward}",
                           settings_for(task, reward, k, args, model_dirs, seed=seed), args, model_dirs, reward)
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


def record_ceiling(name: str, settings, args, model_dirs) -> dict:
    """The oracle cell `name` planned again with every candidate's success recorded (cells saved before
    `candidate_reached` existed lack it): its candidate success rate is the search's ceiling, the same for
    every reward at CEM-1 (the first iteration samples before any score). The re-planned successes must
    reproduce the saved ones; both are kept."""
    from open_liv.planning import plan_to_folder

    path = args.results / "cells" / f"{name}.json"
    saved = cell(name, settings, args, model_dirs, "oracle")
    if saved.get("candidate_success_rate") is not None:
        return saved
    again = plan_to_folder(settings, args.episodes, args.out / "cells-ceiling" / name, workers=args.workers, videos=0,
                           progress=not args.smoke)
    saved["candidate_success_rate"] = again["candidate_success_rate"]
    saved["ceiling_replan"] = {"successes": again["successes"], "episodes": again["episodes"],
                               "reproduces": again["successes"] == saved["successes"]}
    studylib.save_json(path, saved, indent=2)
    print(f"   {name}: ceiling {again['candidate_success_rate']:.0%} (re-planned {again['successes']}/"
          f"{again['episodes']}, saved {saved['successes']}/{saved['episodes']})", flush=True)
    return saved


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


def row_estimate(results: dict, reward: str, suffix: str, tasks: list[str]) -> studylib.Estimate | None:
    """A reward's success over a stage's cells (one model seed): the binomial error of its episodes."""
    found = [results.get(f"{task}__{reward}__{suffix}") for task in tasks]
    if not all(found):
        return None
    episodes = sum(r["episodes"] for r in found)
    return studylib.rate_estimate([sum(r["successes"] for r in found) / episodes], episodes, shared=True)


def claims(results: dict, tasks: list[str]) -> list[studylib.Claim]:
    """The planning section's readings over `tasks`, each a comparison by the verdict rule."""
    out = []

    def add(claim, a, b, expect="a"):
        ea, eb = row_estimate(results, *a, tasks), row_estimate(results, *b, tasks)
        if ea is not None and eb is not None:
            out.append(studylib.Claim(claim, f"{LABELS[a[0]]} {a[1]}", ea, f"{LABELS[b[0]]} {b[1]}", eb, expect,
                                      ".0%"))

    add("fine-tuned LIV beats CLIP (InfoNCE only) as a reward", ("liv", "cem1"), ("clip", "cem1"))
    add("fine-tuned LIV (+ VIP-L) beats CLIP as a reward", ("cpu-small-vipl", "cem1"), ("clip", "cem1"))
    add("a reward trained in-domain beats the untrained model", ("liv", "cem1"), ("untrained", "cem1"))
    add("a reward trained in-domain beats the untrained model", ("clip", "cem1"), ("untrained", "cem1"))
    add("VIP-L's words-blind progress plans better than LIV (this study's reading)", ("cpu-small-vipl", "cem1"),
        ("liv", "cem1"))
    for reward in ("cpu-small-vipl", "liv", "clip", "untrained"):
        add("success falls under another task's instruction (random-goal control)", (reward, "cem1"),
            (reward, "cem1-othergoal"))
    for reward in ("oracle", "cpu-small-vipl", "liv", "clip"):
        add("with 3 CEM iterations in-domain rewards improve", (reward, "cem3"), (reward, "cem1"))
    add("zero-shot rewards fall with 3 iterations (here: the untrained model)", ("untrained", "cem3"),
        ("untrained", "cem1"), expect="b")
    add("MPPI with a receding horizon beats one CEM plan (this study's reading)", ("cpu-small-vipl", "mppi"),
        ("cpu-small-vipl", "cem1"))
    return out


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
    heldout = {t: json.loads((args.results / f"k-seed{args.k_seed}" / f"{t}.json").read_text()) for t in args.tasks
               if (args.results / f"k-seed{args.k_seed}" / f"{t}.json").exists()}
    if heldout:
        lines += ["", f"k chosen again by the same rule on placements no evaluated cell starts from (planner seed "
                  f"{args.k_seed}; the cells above chose k on the placements they are evaluated on):", "",
                  f"| task | k (evaluation placements) | k (seed {args.k_seed}) | k tried (random / oracle) |",
                  "|---|---|---|---|"]
        for task, k in heldout.items():
            lines.append(f"| {task} | {ks[task]['k'] if task in ks else '–'} | {k['k']}"
                         f"{'' if k['meets_rule'] else ' (rule not met)'} | "
                         + ", ".join(f"{t['k']}: {t['random']:.0%} / {t['oracle']:.0%}" for t in k["tried"]) + " |")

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

    def ceiling(suffix: str, label: str) -> list[str]:
        names = [f"{task}__oracle__{suffix}" for task in args.tasks]
        rates = [results[n].get("candidate_success_rate") for n in names if n in results]
        if not rates or any(r is None for r in rates) or len(rates) < len(names):
            return []
        episodes = sum(results[n]["episodes"] for n in names)
        return [f"| {label} | " + " | ".join(f"{r:.0%}" for r in rates) + f" | **{np.mean(rates):.0%}** | "
                f"{episodes} |"]

    lines += grid("CEM, 1 iteration (success rate per task):", "cem1", REWARDS)
    lines += ceiling("cem1", "search ceiling: some candidate reaches success (the same 200 for every reward)")
    lines += grid("CEM, 3 iterations:", "cem3", REWARDS)
    lines += ceiling("cem3", "oracle's search: some candidate reaches success (learned rewards' not measured)")
    lines += grid("Random-goal control, CEM-1 under the next task's instruction (success on the intended task):",
                  "cem1-othergoal", [r for r in REWARDS if r != "oracle"])
    lines += grid("MPPI, receding horizon (VIP's defaults: horizon 12, 32 sequences, kappa 5 on S / (1 - gamma)), "
                  "20 steps:",
                  "mppi", ["oracle", "cpu-small-vipl"])
    lines += ceiling("mppi", "oracle's search: some path of some step reaches success")
    replans = [r["ceiling_replan"] for r in results.values() if "ceiling_replan" in r]
    if replans:
        lines += ["", f"The ceilings come from the oracle's cells planned again with every candidate's success "
                  f"recorded: {sum(r['reproduces'] for r in replans)} of {len(replans)} re-planned cells reproduce "
                  "the saved successes exactly."]
    lines += value_gains(results, args, "cem3")
    found = claims(results, args.tasks)
    if found:
        lines += ["", "Claims by the verdict rule (one model seed per reward: the error is the episodes' binomial "
                  "one alone, seed noise is not measured):", "", *studylib.claims_table(found), "",
                  f"The rule: {studylib.VERDICT_RULE}"]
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
    parser.add_argument("--stages", nargs="+", default=["cem1", "othergoal", "mppi", "cem3", "k-heldout", "ceiling"],
                        choices=["cem1", "othergoal", "cem3", "mppi", "k-heldout", "ceiling"],
                        help="k-heldout: k chosen again on --k-seed's placements (never evaluated); ceiling: the "
                             "oracle's cells with every candidate's success recorded (the search's ceiling)")
    parser.add_argument("--k-seed", type=int, default=1, help="planner seed of the k-heldout stage's placements")
    parser.add_argument("--table", action="store_true", help="only write study.md from the saved cells")
    parser.add_argument("--smoke", action="store_true",
                        help="1 task, 1 episode, 3 rewards, one k, small plans, 32 px, 1 worker")
    parser.add_argument("--image-size", type=int, default=None,
                        help="the learned rewards' model input size (default: the arch's own, 112 px for tiny-rn; "
                             "give an --out and a --reward-out of their own); the tests' smoke runs use 32 px")
    args = parser.parse_args(argv)
    if args.k_seed == args.seed:
        parser.error(f"--k-seed {args.k_seed} is --seed: k would be chosen on the evaluated placements again")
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
    if "k-heldout" in args.stages:  # k again, on placements the evaluated cells never start from
        for task in args.tasks:
            choose_k(task, args, model_dirs, seed=args.k_seed)
    if "ceiling" in args.stages:
        for task in args.tasks:
            for suffix, options in (("cem1", dict(iterations=1)), ("cem3", dict(iterations=3)),
                                    ("mppi", dict(planner="mppi"))):
                record_ceiling(f"{task}__oracle__{suffix}", settings_for(task, "oracle", ks[task], args, model_dirs,
                                                                         **options), args, model_dirs)
    stages = {
        "cem1": [(task, reward, "cem1", dict(iterations=1)) for task in args.tasks for reward in args.rewards],
        "othergoal": [(task, reward, "cem1-othergoal", dict(iterations=1, text=other_instruction(task)[1]))
                      for task in args.tasks for reward in args.rewards if reward != "oracle"],
        "cem3": [(task, reward, "cem3", dict(iterations=3)) for task in args.tasks for reward in args.rewards],
        "mppi": [(task, reward, "mppi", dict(planner="mppi")) for task in args.tasks for reward in args.rewards
                 if reward in ("oracle", "cpu-small-vipl")],
    }
    for stage in [s for s in args.stages if s in stages]:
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
