"""The RL study: what the LIV reward is worth to SAC in MetaWorld (`liv rl train`), next to the sparse
success, FuRL's mix and MetaWorld's shaped reward (the oracle).

Stages, each resumable (a killed run continues from its checkpoint; a finished run's result is a JSON
file in --results, committed, so a new machine reruns only what is missing):

1. pilot: SAC with `oracle-dense`, seed 0, on the candidate tasks in order at --budget, until two reach
   >= 80 % held-out success at their last evaluation. If fewer than two do, the budget doubles once and the
   candidates are tried again at it, those that came closest first (their success at --budget, ties in the
   candidate order), until two reach the bar; with fewer still, the study stops. (This second round was
   written down after four candidates' first-budget results, before the last two's.) The budget and the two
   tasks are written to --results/pilot.json and fixed before any other row runs; runs at a budget other
   than --budget carry it in their names.
2. rows on both tasks, 3 seeds: liv (text goal), liv+sparse (FuRL's mix), sparse, oracle-dense.
3. rows on the first task, 2 seeds: clip, untrained, liv with an image goal, liv under another task's
   instruction (the random-goal control).
4. --table: study.md (figures, final success with the sample std and n, claims by the verdict rule, the
   reward's exploits) from the saved results only.

The reward models are the reward study's rows (quickstart recipe: tiny-rn from random init, 600 steps,
the demos of its six tasks and of the pilot's tasks outside them: `reward_tasks`), model seed --model-seed,
trained into --reward-out (a task set beyond the six: a folder of its own beside it) when missing.

    nohup python benchmarks/study_rl.py > runs/study_rl.log 2>&1 &
    python benchmarks/study_rl.py --table
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import studylib  # noqa: E402

HERE = Path(__file__).resolve().parent
CANDIDATES = ("drawer-close", "door-close", "button-press-topdown", "window-close", "handle-press", "plate-slide",
              "window-open", "reach", "faucet-open", "button-press", "faucet-close", "door-open", "drawer-open")
"""The pilot's candidates in order (written 2026-12-25, before any run at the update schedule): drawer-close, the
one that passed before, then tasks single-task SAC is known to learn early on MetaWorld (reach, whose goal is
a point and not an object, last of them), then the quickstart's other five in the first pilot's order."""
PILOT_BAR = 0.8
MAIN_ROWS = ("liv", "liv+sparse", "sparse", "oracle-dense")
EXTRA_ROWS = ("clip", "untrained", "liv-image", "liv-other-goal")
LABELS = {"liv": "LIV (text goal)", "liv+sparse": "LIV + sparse (FuRL's mix)", "sparse": "sparse success",
          "oracle-dense": "MetaWorld's shaped reward (oracle)", "clip": "CLIP (same data)",
          "untrained": "untrained tiny-rn", "liv-image": "LIV (image goal)",
          "liv-other-goal": "LIV, another task's instruction"}
# the reward model of each row that reads one: the reward study's row
REWARD_ROWS = {"liv": "liv", "liv+sparse": "liv", "clip": "clip", "untrained": "untrained", "liv-image": "liv",
               "liv-other-goal": "liv"}
OTHER_GOAL = {"drawer-close": "open the drawer", "button-press": "turn the faucet on",
              "faucet-close": "open the door", "faucet-open": "close the drawer", "door-open": "press the button",
              "drawer-open": "turn the faucet off", "door-close": "open the drawer",
              "button-press-topdown": "turn the faucet off", "window-close": "open the drawer",
              "handle-press": "open the door", "plate-slide": "press the button", "window-open": "turn the faucet on",
              "reach": "close the drawer"}
"""The random-goal control's instruction per task: another task's, always one of the quickstart's six (which
every reward model is trained on), fixed here."""


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("runs/study_rl"))
    parser.add_argument("--reward-out", type=Path, default=Path("runs/study"))
    parser.add_argument("--results", type=Path, default=HERE / "study_rl")
    parser.add_argument("--budget", type=int, default=20_000, help="env steps per run (fixed by the pilot)")
    parser.add_argument("--episode-steps", type=int, default=150)
    parser.add_argument("--eval-every", type=int, default=2_500)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--updates-per-step", type=float, default=0.5)
    parser.add_argument("--learning-starts", type=int, default=1_500)
    parser.add_argument("--envs", type=int, default=1)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--extra-seeds", type=int, default=2)
    parser.add_argument("--model-seed", type=int, default=1, help="which seed of the reward study's rows")
    parser.add_argument("--size", type=int, default=112)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--model-weight", type=float, default=1.0, help="the model term's weight in liv rows")
    parser.add_argument("--mix-model-weight", type=float, default=1.0, help="the model term's weight in liv+sparse")
    parser.add_argument("--stages", nargs="+", default=["pilot", "main", "extra"],
                        choices=["pilot", "main", "extra"])
    parser.add_argument("--table", action="store_true", help="only write study.md from the saved results")
    parser.add_argument("--smoke", action="store_true", help="one candidate, 2 seeds' worth of tiny runs")
    parser.add_argument("--image-size", type=int, default=None, help="the reward models' input size (smoke: 32)")
    args = parser.parse_args(argv)
    args.study_tasks = []  # the pilot's, once fixed (`reward_tasks`)
    if args.smoke:
        args.budget, args.episode_steps, args.eval_every, args.eval_episodes = 40, 10, 20, 2
        args.learning_starts, args.seeds, args.extra_seeds, args.size = 10, 1, 1, 32
    return args


def settings(args) -> dict:
    """The settings a results folder is of. `updates_run_per_env_step` is what SAC runs (`update_schedule`):
    results from before the schedule, which ran 1 update per env step under `updates_per_step` 0.5, lack
    it, so their folder is refused rather than mixed with runs that do what the settings say."""
    from open_liv.rl.config import update_schedule

    keys = ("budget", "episode_steps", "eval_every", "eval_episodes", "updates_per_step", "learning_starts", "envs",
            "model_seed", "size", "model_weight", "mix_model_weight", "smoke", "image_size")
    return {**{k: getattr(args, k) for k in keys}, "updates_run_per_env_step": update_schedule(
        args.updates_per_step, args.envs, args.episode_steps).per_env_step}


def reward_tasks(study_tasks) -> list[str]:
    """The tasks a reward model of the study is trained on: the quickstart's six, and the study's tasks
    that are not among them (a model has to have seen a task to reward it)."""
    from open_liv.tasks import DEFAULT_TASKS

    return list(DEFAULT_TASKS) + [t for t in study_tasks if t not in DEFAULT_TASKS]


def reward_model_dir(args, row: str) -> Path:
    """The model directory of a row's reward (the reward study's row at --model-seed, on `reward_tasks`),
    trained when missing; a task set other than the six has its own reward study folder beside --reward-out."""
    from open_liv.tasks import DEFAULT_TASKS

    name = REWARD_ROWS[row]
    tasks = reward_tasks(args.study_tasks)
    extra = [t for t in tasks if t not in DEFAULT_TASKS]
    target = args.out / "models" / (f"{name}__seed{args.model_seed}" + (f"-{args.image_size}px" if args.image_size
                                                                         else "") + "".join(f"+{t}" for t in extra))
    if not (target / "model.safetensors").is_file():
        print(f"== reward model {name}: the reward study's row, seed {args.model_seed}, tasks {', '.join(tasks)}",
              flush=True)
        out = args.reward_out if not extra else args.reward_out.with_name(
            args.reward_out.name + "".join(f"+{t}" for t in extra))
        studylib.train_reward_row(name, args.model_seed, out, args.smoke, image_size=args.image_size,
                                  tasks=None if not extra else tasks).save_pretrained(target)
    return target


def goal_image(args, task: str) -> Path:
    """The image goal: the last frame of MetaWorld's expert on the task at the first held-out demo placement
    (a placement no RL run trains or evaluates on), at the render size."""
    from PIL import Image

    target = args.out / "goals" / f"{task}-{args.size}px.png"
    if target.is_file():
        return target
    from open_liv.envs.metaworld import MetaWorldEnv, expert_policy
    from open_liv.envs.placements import demo_seed

    env, expert = MetaWorldEnv(task, size=args.size), expert_policy(task)
    obs, _ = env.reset(seed=demo_seed("heldout", 0, task))
    for _ in range(env.max_path_length):
        obs, _, _, _, info = env.step(expert.get_action(obs))
        if info["success"]:
            break
    frame = env.render()
    env.close()
    target.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(frame).save(target)
    return target


def run_name(args, row: str, task: str, seed: int, budget: int) -> str:
    return f"{row}__{task}__seed{seed}" + ("" if budget == args.budget else f"__{budget}steps")


def run_config(args, row: str, task: str, seed: int, budget: int):
    from open_liv.modelspec import ModelSpec
    from open_liv.rl.learner import RLConfig

    out = args.out / "runs" / run_name(args, row, task, seed, budget)
    common = dict(task=task, out=out, steps=budget, episode_steps=args.episode_steps, seed=seed,
                  eval_every=args.eval_every, eval_episodes=args.eval_episodes, envs=args.envs,
                  updates_per_step=args.updates_per_step, learning_starts=args.learning_starts,
                  checkpoint_every=args.eval_every, threads=args.threads, size=args.size, progress=False)
    if row in ("sparse", "oracle-dense"):
        return RLConfig(reward=row, **common)
    # the smoke's models are 2-step ones at 32 px: torch skips the OpenVINO compile, which would be most of its time
    model = ModelSpec(model=str(reward_model_dir(args, row)), backend="torch" if args.smoke else "auto")
    kind = "model+sparse" if row == "liv+sparse" else "model"
    weight = args.mix_model_weight if row == "liv+sparse" else args.model_weight
    extra = {}
    if row == "liv-image":
        extra["goal_image"] = goal_image(args, task)
    elif row == "liv-other-goal":
        extra["text"] = OTHER_GOAL[task]
    return RLConfig(reward=kind, reward_model=model, model_weight=weight, **common, **extra)


def run_one(args, row: str, task: str, seed: int, budget: int) -> dict:
    """One run of `budget` env steps, trained (or continued) when its result is missing; its result saved."""
    from open_liv import runs
    from open_liv.rl.learner import resume_rl, train_rl

    name = run_name(args, row, task, seed, budget)
    path = args.results / f"{name}.json"
    if path.is_file():
        return json.loads(path.read_text())
    config = run_config(args, row, task, seed, budget)
    print(f"== {row} on {task}, seed {seed}, {budget} env steps", flush=True)
    start = time.time()
    if (config.out / "rl.json").is_file():
        result = resume_rl(config.out, progress=False)
    else:
        if config.out.exists():
            import shutil

            shutil.rmtree(config.out)
        result = train_rl(config)
    if result.stopped_by:
        raise SystemExit(f"stopped by {result.stopped_by}: {config.out} is checkpointed; the same command continues")
    records = runs.read_metrics(config.out / runs.METRICS)
    evals = [r for r in records if "eval/success_rate" in r]
    seconds = max((r.get("seconds", 0.0) for r in records), default=0.0)
    from open_liv.rl.evaluate import evaluate_run

    final = evaluate_run(config.out, episodes=args.eval_episodes, videos=not args.smoke)  # the episodes, kept
    exploit = None
    if config.mix.uses_model:
        exploit = exploit_strip(config.out, final["episodes"], args.results / f"{name}_exploit.png")
    data = {"row": row, "task": task, "seed": seed, "budget": budget, "settings": settings(args), "records": records,
            "final_success": evals[-1]["eval/success_rate"], "final_episodes": final["episodes"],
            "exploit": exploit, "train_seconds": seconds, "wall_seconds": round(time.time() - start, 1),
            "machine": studylib.describe()}
    args.results.mkdir(parents=True, exist_ok=True)
    studylib.save_json(path, data)
    print(f"   final held-out success {data['final_success']:.0%} ({seconds / 60:.1f} min)", flush=True)
    return data


def exploit_strip(run: Path, episodes: list[dict], path: Path) -> dict | None:
    """Where the policy exploits the reward: the failed held-out episode whose final value is highest, when
    it is above the mean final value of the successful ones (or, with no success, above the episodes' first
    values): replayed from the run's policy, six frames with their values saved to `path`."""
    from PIL import Image

    from open_liv.rl.evaluate import load_policy, make_eval_env, run_episode

    failures = [e for e in episodes if not e["success"]]
    if not failures:
        return None
    worst = max(failures, key=lambda e: e["final_value"])
    successes = [e["final_value"] for e in episodes if e["success"]]
    reference = float(np.mean(successes)) if successes else float(np.mean([e["values"][0] for e in episodes]))
    found = {"seed": worst["seed"], "final_value": worst["final_value"], "max_value": worst["max_value"],
             "reference": reference, "reference_is": "successes' mean final value" if successes else
             "mean first value", "exploit": worst["final_value"] > reference}
    if found["exploit"]:
        policy, config, settings_, _ = load_policy(run)
        env = make_eval_env(config, int(settings_["render_size"]))
        frames = run_episode(policy, env, worst["seed"], render=True)["frames"]
        env.close()
        picks = np.linspace(0, len(frames) - 1, 6).round().astype(int)
        Image.fromarray(np.concatenate([frames[i] for i in picks], axis=1)).save(path)
        found |= {"frames": path.name, "frame_steps": picks.tolist(),
                  "frame_values": [worst["values"][i] for i in picks]}
    return found


def pilot(args) -> dict:
    """The two tasks and the budget, fixed once (pilot.json) before any other row."""
    path = args.results / "pilot.json"
    if path.is_file():
        return json.loads(path.read_text())
    candidates = list(CANDIDATES[:1] if args.smoke else CANDIDATES)
    tried: list[dict] = []
    for budget in (args.budget, 2 * args.budget):
        if budget != args.budget:  # the second round: the closest first
            first = {t["task"]: t["final_success"] for t in tried}
            candidates.sort(key=lambda task: -first[task])
        passed = []
        for task in candidates:
            result = run_one(args, "oracle-dense", task, 0, budget)
            tried.append({"task": task, "budget": budget, "final_success": result["final_success"]})
            if result["final_success"] >= PILOT_BAR or args.smoke:
                passed.append(task)
            if len(passed) == 2 or (args.smoke and passed):
                break
        if len(passed) == 2 or (args.smoke and passed):
            break
    else:
        raise SystemExit(f"pilot: fewer than two candidates reached {PILOT_BAR:.0%} with oracle-dense in "
                         f"{2 * args.budget} steps: {tried}; give a larger --budget (and another --results)")
    data = {"tasks": passed, "budget": budget, "bar": PILOT_BAR, "tried": tried, "settings": settings(args),
            "rule": f"oracle-dense, seed 0, candidates in the order {list(CANDIDATES)}: the first two whose last "
                    f"held-out evaluation reaches {PILOT_BAR:.0%} at {args.budget} env steps, else at twice that, "
                    "the closest first"}
    path.parent.mkdir(parents=True, exist_ok=True)
    studylib.save_json(path, data, indent=1)
    return data


def plan(args, tasks: list[str]) -> list[tuple[str, str, int]]:
    runs = []
    if "main" in args.stages:
        # cheap rows first, so that a cut-short study has its references
        for row in ("oracle-dense", "sparse", "liv", "liv+sparse"):
            runs += [(row, task, seed) for seed in range(args.seeds) for task in tasks]
    if "extra" in args.stages:
        runs += [(row, tasks[0], seed) for row in EXTRA_ROWS for seed in range(args.extra_seeds)]
    return runs


def load_results(args, budget: int) -> list[dict]:
    """The saved runs of `budget` env steps (the pilot's runs at another budget left out)."""
    found = [json.loads(p.read_text()) for p in sorted(args.results.glob("*__seed*.json"))]
    return [r for r in found if r.get("budget", r["settings"]["budget"]) == budget]


def curves_figure(results: list[dict], task: str, path: Path) -> Path:
    """Held-out success against env steps on one task: each row's mean over its seeds, seeds as thin lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.6))
    for k, row in enumerate(MAIN_ROWS + EXTRA_ROWS):
        runs_ = [r for r in results if r["row"] == row and r["task"] == task]
        if not runs_:
            continue
        color = f"C{k}"
        curves = [[(e["step"], e["eval/success_rate"]) for e in r["records"] if "eval/success_rate" in e]
                  for r in runs_]
        for c in curves:
            ax.plot(*zip(*c), color=color, lw=0.6, alpha=0.35)
        steps = sorted({s for c in curves for s, _ in c if all(s in dict(x) for x in curves)})
        ax.plot(steps, [np.mean([dict(c)[s] for c in curves]) for s in steps], "o-", color=color, lw=2, ms=3,
                label=f"{LABELS[row]} (n {len(runs_)})")
    ax.set_xlabel("env step")
    ax.set_ylabel("held-out success rate")
    ax.set_ylim(-0.03, 1.03)
    ax.set_title(f"SAC on {task}: success against env steps", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path


CLAIMS = [  # (claim, row a, row b, which task: 0 the first, None each, the row expected ahead)
    ("LIV's reward alone beats the sparse success", "liv", "sparse", None, "a"),
    ("LIV + sparse beats the sparse success alone (FuRL's finding)", "liv+sparse", "sparse", None, "a"),
    ("the oracle beats LIV's reward (LIV is no shaped reward)", "oracle-dense", "liv", None, "a"),
    ("LIV beats CLIP trained on the same data", "liv", "clip", 0, "a"),
    ("LIV beats the untrained model", "liv", "untrained", 0, "a"),
    ("LIV's own instruction beats another task's (the reward follows the words)", "liv", "liv-other-goal", 0, "a"),
    ("LIV's image goal beats the sparse success", "liv-image", "sparse", 0, "a"),
]


def write_table(args) -> Path:
    """study.md from the saved results, by the verdict rule."""
    fixed = json.loads((args.results / "pilot.json").read_text())
    results = load_results(args, fixed["budget"])
    tasks = fixed["tasks"]
    m = fixed["settings"]["eval_episodes"]
    lines = ["# RL study (`benchmarks/study_rl.py`)", "",
             f"SAC (Stable-Baselines3) on MetaWorld's state vector; reward from 112 px frames through the model. "
             f"Budget {fixed['budget']} env steps per run, tasks {', '.join(tasks)} (pilot: {fixed['rule']}; tried "
             + ", ".join(f"{t['task']} {t['final_success']:.0%} ({t.get('budget', fixed['budget'])} steps)"
                         for t in fixed["tried"]) + "). Held-out success over "
             f"{m} placements (rl/eval set 0, the same for every run). Settings: `{json.dumps(fixed['settings'])}`.",
             "", "## Final held-out success (mean ± sample std, n seeds) and the success AUC (mean over evaluations)",
             "", "| row | " + " | ".join(tasks) + " | compute (min, mean per run) |",
             "|---|" + "---|" * (len(tasks) + 1)]
    for row in MAIN_ROWS + EXTRA_ROWS:
        cells, minutes = [], []
        for task in tasks:
            rs = [r for r in results if r["row"] == row and r["task"] == task]
            minutes += [r["train_seconds"] / 60 for r in rs]
            if not rs:
                cells.append("-")
                continue
            finals = [r["final_success"] for r in rs]
            aucs = [np.mean([e["eval/success_rate"] for e in r["records"] if "eval/success_rate" in e]) for r in rs]
            cells.append(f"{studylib.mean_std(finals)} (n {len(rs)}); AUC {studylib.mean_std(aucs)}")
        if any(c != "-" for c in cells):
            lines.append(f"| {LABELS[row]} | " + " | ".join(cells) + f" | {np.mean(minutes):.1f} |")
    for task in tasks:
        figure = curves_figure(results, task, args.results / f"success_{task}.png")
        lines += ["", f"![success on {task}]({figure.name})"]
    claims = []
    for claim, a, b, which, expect in CLAIMS:
        for task in (tasks if which is None else [tasks[which]]):
            ra = [r["final_success"] for r in results if r["row"] == a and r["task"] == task]
            rb = [r["final_success"] for r in results if r["row"] == b and r["task"] == task]
            if ra and rb:
                claims.append(studylib.Claim(f"{claim} ({task})", LABELS[a], studylib.rate_estimate(ra, m, True),
                                             LABELS[b], studylib.rate_estimate(rb, m, True), expect))
    lines += ["", "## Claims, by the verdict rule", "", studylib.VERDICT_RULE, ""] + studylib.claims_table(claims)
    lines += ["", "## Where the policy exploits the reward", "",
              "Per run of a model reward: the failed held-out episode with the highest final value, an exploit when "
              "that value is above the successful episodes' mean final value (or, with none, the episodes' mean "
              "first value).", "", "| run | final value (failure) | reference | exploit | frames |",
              "|---|---|---|---|---|"]
    for r in results:
        e = r.get("exploit")
        if e:
            frames = f"![]({e['frames']})" if e.get("frames") else ""
            lines.append(f"| {r['row']} {r['task']} seed {r['seed']} | {e['final_value']:.3f} | {e['reference']:.3f} "
                         f"({e['reference_is']}) | {'yes' if e['exploit'] else 'no'} | {frames} |")
    total = sum(r["train_seconds"] for r in results) / 3600
    machine = results[0]["machine"] if results else "-"
    lines += ["", f"Compute: {len(results)} runs, {total:.1f} h of training on {machine}."]
    path = args.results / "study.md"
    path.write_text("\n".join(lines) + "\n")
    print(f"wrote {path}")
    return path


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.table:
        write_table(args)
        return 0
    recorded = args.results / "settings.json"
    if recorded.is_file() and json.loads(recorded.read_text()) != settings(args):
        before, now = json.loads(recorded.read_text()), settings(args)
        differ = {k: (before.get(k, "(not recorded)"), now.get(k)) for k in sorted(set(before) | set(now))
                  if before.get(k, "(not recorded)") != now.get(k)}
        raise SystemExit(f"{recorded} holds other settings: " + ", ".join(f"{k} {a} there, {b} now" for k, (a, b)
                                                                           in differ.items())
                         + "; give another --results or the same settings")
    if not recorded.is_file():
        args.results.mkdir(parents=True, exist_ok=True)
        studylib.save_json(recorded, settings(args), indent=1)
    fixed = pilot(args)
    args.study_tasks = fixed["tasks"]
    for row, task, seed in plan(args, fixed["tasks"]):
        run_one(args, row, task, seed, fixed["budget"])
    write_table(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
