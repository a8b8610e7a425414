"""Reward per CPU-second: LIV's quality against training compute, and the levers that buy more of it.

The reward study's data, held-out sets and rows (studylib), trained past its 600 steps. A run trains in
stages to each step count asked for (RUN resumes from its last checkpoint, so 2 400 steps is the 1 200-step
run continued, exactly as one uninterrupted run: the optimiser and the sampler carry over), and every
stage's model is scored as it finishes on the test split, `validation` (where recipes are chosen) and
`mt1`: RESULTS/<recipe>__seed<k>__<steps>.json. A rerun skips what is saved and continues a killed stage.

Compute is counted as quiet-machine training seconds: steps x the recipe's seconds per step, timed by
`--time` on this machine with nothing else running (RESULTS/step_seconds.json, keyed by the CPU and the
numerics path), so a stage that shared the cores with other work still lands at the right place on
the figure. The figure (RESULTS/compute.png) is quality against those seconds, one line per recipe.

    python benchmarks/study_compute.py --recipes liv --steps 600 1200 2400      # the compute curve
    python benchmarks/study_compute.py --time --recipes liv liv-64               # seconds per step, quiet
    python benchmarks/study_compute.py --table                                   # tables + figure only
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import studylib

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "study_compute"

# Recipes: TrainConfig overrides over studylib.BASE (the reward study's LIV row: sub-clips, Adam 1e-4,
# batch 32, InfoNCE + VIP-I). The reward study's rows keep their names.
RECIPES: dict[str, tuple[str, dict]] = {
    "liv": ("LIV (InfoNCE + VIP-I)", {}),
    "tcn-0.1": ("TCN+CLIP 0.1", {"objective": "tcn+clip", "tcn_alpha": 0.1, "num_negatives": 3}),
    "best": ("cpu-small-vipl (LIV + VIP-L 1)", studylib.CPU_SMALL),
    # a cheaper step: the input size
    "liv-96": ("LIV, 96 px", {"image_size": 96}),
    "liv-80": ("LIV, 80 px", {"image_size": 80}),
    "liv-64": ("LIV, 64 px", {"image_size": 64}),
    # more pairs per encoded frame: 4 consecutive transitions per sample (8 frames encoded, not 5)
    "liv-pairs4": ("LIV, 4 transitions per sample", {"vip_pairs": 4}),
    # the words' direction: the progress term (departs from the paper)
    "liv-progress": ("LIV + progress term 1", {"progress_weight": 1.0}),
    "liv-64-progress": ("LIV + progress term 1, 64 px", {"progress_weight": 1.0, "image_size": 64}),
    # VIP-L's rise under the own text, the progress term against its blindness to the words
    "vipl-progress": ("cpu-small-vipl + progress term 1", {**studylib.CPU_SMALL, "progress_weight": 1.0}),
    "vipl-progress5": ("cpu-small-vipl + progress term 5", {**studylib.CPU_SMALL, "progress_weight": 5.0}),
    "vipl-progress20": ("cpu-small-vipl + progress term 20", {**studylib.CPU_SMALL, "progress_weight": 20.0}),
    # batch against steps: twice the batch, about half the steps in the same time
    "liv-b64": ("LIV, batch 64", {"batch_size": 64}),
}

# The screen's budget: the quiet-machine training seconds of LIV's 600 steps (the reward study's budget,
# where LIV has 3 seeds: validation text VOC 0.70 +- 0.03). Every lever is run at that many seconds.
SCREEN_RECIPES = ("liv-progress", "liv-64-progress", "liv-64", "liv-pairs4", "liv-b64", "vipl-progress",
                  "vipl-progress5", "vipl-progress20")

# The decision rule, fixed on 2026-12-17 at 19:40 UTC before any result of this study (the LIV compute
# curve's first stage was training; liv-b64 joined the screen at 19:55 and vipl-progress at 20:14, before
# any screen result; at 20:35, with liv-progress and vipl-progress scored, vipl-progress5 joined and
# liv-64-progress left, unrun, as liv-progress had fallen below LIV; at 21:06, every other lever scored,
# vipl-progress20 joined, since the other-words VOC fell with the weight, 0.87 / 0.62 / 0.37 at 0 / 1 / 5): among
# the recipes scored at the screen budget (seed 0), eligible are those whose validation goal accuracy
# >= 0.97, other-words VOC <= 0.0 and success AUC >= 0.98 (at two decimals; random-action and
# other-expert failures); the eligible one with the highest validation text VOC gets seeds 1 and 2. It
# replaces LIV as the `cpu-small` preset when, over its 3 seeds, it meets the same constraints on the
# means and beats LIV's validation text VOC (3 seeds, 600 steps) by the verdict rule (studylib.compare,
# seed spread only: the screen's seeds are its error); otherwise LIV stays.
# Amended at 20:50 UTC, after liv-64's seed 0 (eligible, the leader so far) and before its seeds 1-2 and
# any quality measured on the AVX2 path: a leader that ties LIV by that rule, meets the constraints on
# its means and takes at most 2/3 of LIV's step time on the AVX2 path (so an AVX2 machine trains at
# least 1.5x LIV's steps in the same minutes) becomes the preset too: the same quality where bf16 is
# native, more steps where it is not.
AVX2_STEP_RATIO = 2 / 3
CONSTRAINTS = {"goal_accuracy": (">=", 0.97), "voc_other_text": ("<=", 0.0), "success_auc": (">=", 0.975)}
SETS = ("test", "validation", "mt1")
METRICS = ("voc_text", "voc_image", "goal_accuracy", "success_auc", "voc_other_text")


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recipes", nargs="+", default=["liv"], help=f"of {', '.join(RECIPES)}")
    parser.add_argument("--steps", nargs="+", type=int, default=[600, 1200, 2400], help="stages (total steps)")
    parser.add_argument("--seconds", nargs="+", type=float, default=None,
                        help="stages as quiet-machine training seconds instead of --steps (from --time's step "
                             "seconds on this machine)")
    parser.add_argument("--screen", action="store_true", help="one stage: the screen's budget (LIV's 600 steps' time)")
    parser.add_argument("--minutes", type=float, default=None,
                        help="one run per recipe on this wall-clock budget, on this process's numerics path")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--reward-out", type=Path, default=Path("runs/study"),
                        help="the reward study's OUT: its data (generated there once if missing)")
    parser.add_argument("--out", type=Path, default=Path("runs/compute"), help="training runs")
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--time", action="store_true", help="only time each recipe's step (quiet machine)")
    parser.add_argument("--time-steps", type=int, default=30)
    parser.add_argument("--table", action="store_true", help="only the tables and the figure")
    parser.add_argument("--leader", action="store_true", help="only print the screen's leader (none: nothing)")
    parser.add_argument("--smoke", action="store_true", help="the reward study's smoke data and sizes")
    parser.add_argument("--image-size", type=int, default=None,
                        help="model input size of a recipe that sets none (default: the arch's own, 112 px for "
                             "tiny-rn; give an --out of its own); the tests' smoke runs use 32 px")
    args = parser.parse_args(argv)
    unknown = set(args.recipes) - set(RECIPES)
    if unknown:
        parser.error(f"unknown recipes {sorted(unknown)}; recipes: {', '.join(RECIPES)}")
    if args.seconds is not None or args.screen:
        timing = json.loads((args.results / "step_seconds.json").read_text()).get(machine_key(), {})
        if args.screen:
            args.seconds = [600 * timing["liv"]]
        missing = [r for r in args.recipes if r not in timing]
        if missing:
            parser.error(f"no step time for {missing} on this machine: run --time --recipes {' '.join(missing)} first")
        args.steps_of = {r: sorted({max(1, round(sec / timing[r])) for sec in args.seconds}) for r in args.recipes}
    else:
        args.steps_of = {r: args.steps for r in args.recipes}
    if sorted(set(args.steps)) != args.steps or args.steps[0] < 1:
        parser.error("--steps: distinct, increasing, >= 1")
    size = [] if args.image_size is None else ["--image-size", str(args.image_size)]
    args.reward = studylib.parse_reward_args(["--out", str(args.reward_out)] + (["--smoke"] if args.smoke else [])
                                             + size)
    return args


def machine_key() -> str:
    import torch

    from open_liv.model import fast_dtype, numerics_path

    return f"{studylib.cpu_name()} / {numerics_path(torch.device('cpu'), fast_dtype(torch.device('cpu')))}"


def config_for(recipe: str, seed: int, steps: int, run: Path, args):
    from open_liv.training import TrainConfig

    reward = args.reward
    train_data = studylib.train_split(args.reward_out, reward)
    settings = dict(data=train_data, out=run, arch=reward.arch, steps=steps, batch_size=reward.batch_size, seed=seed,
                    checkpoint_every=600, keep_checkpoints=1, eval_data=None, progress=sys.stderr.isatty(),
                    log_every=20)
    if reward.image_size is not None:  # --image-size; a recipe's own input size comes first
        settings["image_size"] = reward.image_size
    return TrainConfig(**{**settings, **studylib.BASE, **RECIPES[recipe][1]})


def time_recipes(args) -> None:
    """Seconds per step of each recipe, after 5 warm-up steps (nothing else should run meanwhile)."""
    import tempfile

    from open_liv.training import train

    path = args.results / "step_seconds.json"
    saved = json.loads(path.read_text()) if path.is_file() else {}
    key = machine_key()
    for recipe in args.recipes:
        with tempfile.TemporaryDirectory() as tmp:
            config = config_for(recipe, 0, 5, Path(tmp) / "run", args)
            config.progress = False
            train(config)
            config = config_for(recipe, 0, 5 + args.time_steps, Path(tmp) / "run", args)
            config.resume, config.progress = config.out, False
            start = time.perf_counter()
            train(config)
            seconds = (time.perf_counter() - start) / args.time_steps
        saved.setdefault(key, {})[recipe] = round(seconds, 4)
        print(f"{recipe}: {seconds:.3f} s/step ({key})", flush=True)
        studylib.save_json(path, saved, indent=2)


def image_voc_per_task(metrics: dict) -> dict[str, float]:
    """Per task, the mean VOC with the image goal over the successful episodes' curves."""
    from open_liv.metrics import voc

    tasks: dict[str, list[float]] = {}
    for c in metrics["curves"]:
        if c["success"]:
            tasks.setdefault(c["text"], []).append(voc(np.asarray(c["value_image"])))
    return {t: float(np.mean(v)) for t, v in sorted(tasks.items())}


def score(model, args) -> dict:
    """The model's metrics on the test split, `validation` and `mt1` (the reward study's sets)."""
    import study_rewards

    from open_liv.data import open_dataset
    from open_liv.evaluation import evaluate_dataset

    reward = args.reward
    _, heldout = study_rewards.make_data(args.reward_out, reward)
    keep = (*METRICS, "voc_per_task", "success_auc_by_failure_kind")
    sets = {}
    for name, settings in {"test": None, **study_rewards.EXTRA_SETS}.items():
        data = heldout if settings is None else studylib.make_set(
            args.reward_out, name, reward, episodes=reward.heldout_episodes, failures=reward.heldout_failures,
            **settings)
        metrics = evaluate_dataset(model, open_dataset(data), progress=False)
        sets[name] = {**{k: metrics.get(k) for k in keep}, "voc_image_per_task": image_voc_per_task(metrics)}
    return sets


def run_budget(args) -> None:
    """One run per recipe and seed on a wall-clock budget (`--minutes`, as the quickstart trains: at most
    the steps the recipe makes in the screen's time on the first timed machine), on whatever numerics path
    this process runs (e.g. the AVX2 path under ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2)."""
    import torch

    from open_liv.model import create_model, fast_dtype, numerics_path
    from open_liv.training import checkpoint_paths, resume_config, train

    path_name = numerics_path(torch.device("cpu"), fast_dtype(torch.device("cpu"))).replace(" ", "-")
    timings = json.loads((args.results / "step_seconds.json").read_text())
    first = next(iter(timings.values()))
    for seed in args.seeds:
        for recipe in args.recipes:
            tag = f"{recipe}__seed{seed}__{args.minutes:g}min-{path_name}"
            path = args.results / f"{tag}.json"
            if path.exists():
                continue
            cap = round(600 * first["liv"] / first[recipe])
            run = args.out / tag
            print(f"== {recipe} seed {seed}: {args.minutes:g} min on {path_name} (at most {cap} steps)", flush=True)
            if checkpoint_paths(run):
                config = resume_config(run, progress=sys.stderr.isatty())
            else:
                config = config_for(recipe, seed, cap, run, args)
                config.minutes, config.checkpoint_every = args.minutes, 100
            result = train(config)
            if result.interrupted:
                raise SystemExit(f"interrupted at step {result.step}: the same command continues {run}")
            sets = score(create_model(result.final), args)
            studylib.save_json(path, {"recipe": recipe, "label": RECIPES[recipe][0], "seed": seed, "steps": result.step,
                                      "minutes": args.minutes, "train_seconds": round(result.seconds, 1),
                                      "numerics": path_name, "machine": machine_key(),
                                      "overrides": RECIPES[recipe][1], "sets": sets}, indent=1)
            t = sets["test"]
            print(f"   {result.step} steps in {result.seconds / 60:.1f} min; test: text VOC {t['voc_text']:.2f}, image "
                  f"{t['voc_image']:.2f}, goal acc. {t['goal_accuracy']:.2f}, success AUC {t['success_auc']:.2f}",
                  flush=True)


def budget_table(results: Path) -> list[str]:
    """The budget runs: steps reached and the test split's quickstart metrics."""
    runs = [json.loads(p.read_text()) for p in sorted(results.glob("*min-*.json"))]
    lines = ["| recipe | seed | numerics | steps in budget | text VOC | image VOC | goal acc. | success AUC | "
             "validation text VOC |", "|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        t, v = r["sets"]["test"], r["sets"]["validation"]
        lines.append(f"| {r['label']} | {r['seed']} | {r['numerics']} | {r['steps']} ({r['minutes']:g} min) | "
                     f"{t['voc_text']:.2f} | {t['voc_image']:.2f} | {t['goal_accuracy']:.2f} | "
                     f"{t['success_auc']:.2f} | {v['voc_text']:.2f} |")
    return lines if runs else []


def run_stages(args) -> None:
    from open_liv.model import create_model
    from open_liv.training import checkpoint_paths, resume_config, train

    for seed in args.seeds:
        for recipe in args.recipes:
            run = args.out / f"{recipe}__seed{seed}"
            for steps in args.steps_of[recipe]:
                path = args.results / f"{recipe}__seed{seed}__{steps}.json"
                if path.exists():
                    continue
                done = json.loads((run / "stage.json").read_text())["steps"] if (run / "stage.json").is_file() else 0
                if done > steps:
                    raise SystemExit(f"{run} is past {steps} steps ({done}) and {path.name} is missing: remove "
                                     f"{run} to train it again")
                print(f"== {recipe} seed {seed} to {steps} steps", flush=True)
                start, cpu = time.perf_counter(), time.process_time()
                if checkpoint_paths(run):
                    config = resume_config(run, steps=steps, progress=sys.stderr.isatty())
                else:
                    config = config_for(recipe, seed, steps, run, args)
                result = train(config)
                if result.interrupted:
                    raise SystemExit(f"interrupted at step {result.step}: the same command continues {run}")
                seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
                (run / "stage.json").write_text(json.dumps({"steps": steps}))
                sets = score(create_model(result.final), args)
                studylib.save_json(path, {"recipe": recipe, "label": RECIPES[recipe][0], "seed": seed,
                                          "steps": steps, "stage_wall_seconds": round(seconds, 1),
                                          "stage_cpu_seconds": round(cpu, 1), "machine": machine_key(),
                                          "overrides": RECIPES[recipe][1], "sets": sets,
                                          **({"screen": args.seconds[0]} if args.screen else {})}, indent=1)
                v = sets["validation"]
                print(f"   validation: text VOC {v['voc_text']:.2f}, image {v['voc_image']:.2f}, goal acc. "
                      f"{v['goal_accuracy']:.2f}, other words {v['voc_other_text']:.2f}; per task "
                      + ", ".join(f"{t} {x:.2f}" for t, x in v["voc_per_task"].items()), flush=True)


def load(results: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(results.glob("*__seed*__*.json")) if "min-" not in p.name]


def reward_study(recipe: str = "liv") -> list[dict]:
    """A recipe's runs at 600 steps from the reward study (LIV, TCN+CLIP 0.1 and cpu-small-vipl have 3
    seeds there), in this study's form: the 600-step point of the curve, and LIV's the screen's baseline."""
    found = []
    for path in sorted(studylib.RESULTS.glob(f"{recipe}__seed*.json")):
        r = json.loads(path.read_text())
        found.append({"recipe": recipe, "seed": r["seed"], "steps": r["steps"], "source": "reward study",
                      "sets": {"validation": r["sets"]["validation"], "mt1": r["sets"]["mt1"],
                               "test": {k: r.get(k) for k in (*METRICS, "voc_per_task")}}})
    return found


def all_results(results: Path, borrow: bool = True) -> list[dict]:
    """This study's runs, and (`borrow`) the reward study's 600-step runs of the curve's recipes where this
    study has none of that recipe, seed and step count."""
    own = load(results)
    if not borrow:
        return own
    have = {(r["recipe"], r["seed"], r["steps"]) for r in own}
    borrowed = [r for recipe in ("liv", "tcn-0.1", "best") for r in reward_study(recipe)
                if (r["recipe"], r["seed"], r["steps"]) not in have]
    return own + borrowed


DRAWERS = ("open the drawer", "close the drawer")


def curve_table(results: list[dict], timing: dict, set_name: str = "validation") -> list[str]:
    """Per recipe and step count: quality on `set_name`, mean ± sample std over seeds."""
    head = ["recipe", "steps", "seeds", "quiet s (this CPU)", "text VOC", "image VOC", "worst task (text)",
            "drawer-open text / image", "drawer-close text / image", "goal acc.", "other words", "success AUC"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    groups: dict[tuple[str, int], list[dict]] = {}
    for r in results:
        groups.setdefault((r["recipe"], r["steps"]), []).append(r)
    for (recipe, steps), runs in sorted(groups.items(), key=lambda kv: (list(RECIPES).index(kv[0][0]), kv[0][1])):
        sets = [r["sets"][set_name] for r in runs]

        def cell(get, spec=".2f", sets=sets):
            values = [get(x) for x in sets]
            values = [v for v in values if v is not None]
            return studylib.mean_std(values, spec) if values else "-"

        drawer = [" / ".join([cell(lambda x, t=t: x["voc_per_task"].get(t)),
                              cell(lambda x, t=t: (x.get("voc_image_per_task") or {}).get(t))]) for t in DRAWERS]
        seconds = f"{steps * timing[recipe]:.0f}" if recipe in timing else "-"
        lines.append(f"| {RECIPES[recipe][0]} | {steps} | {len(runs)} | {seconds} | {cell(lambda x: x['voc_text'])} | "
                     f"{cell(lambda x: x['voc_image'])} | {cell(lambda x: min(x['voc_per_task'].values()))} | "
                     f"{drawer[0]} | {drawer[1]} | {cell(lambda x: x['goal_accuracy'])} | "
                     f"{cell(lambda x: x.get('voc_other_text'))} | {cell(lambda x: x.get('success_auc'))} |")
    return lines


def figure(results: list[dict], timings: dict[str, dict], path: Path) -> None:
    """Validation text VOC and the worst task's against quiet training minutes, one colour per recipe;
    circles and solid lines: the first CPU kind timed, squares and dashed lines: the others (the same
    runs, placed by each kind's step time)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    fig, axes = plt.subplots(1, 2, figsize=(13, 4.6), sharex=True)
    colours = dict(zip(RECIPES, plt.get_cmap("tab10").colors + plt.get_cmap("Dark2").colors))
    shown: dict[str, str] = {}
    for k, timing in enumerate(timings.values()):
        for recipe in RECIPES:
            runs = [r for r in results if r["recipe"] == recipe]
            if not runs or recipe not in timing:
                continue
            steps = sorted({r["steps"] for r in runs})
            for ax, get in zip(axes, (lambda v: v["voc_text"], lambda v: min(v["voc_per_task"].values()))):
                ys = [np.mean([get(r["sets"]["validation"]) for r in runs if r["steps"] == s]) for s in steps]
                ax.plot([s * timing[recipe] / 60 for s in steps], ys, "o-" if k == 0 else "s--",
                        color=colours[recipe], alpha=1 if k == 0 else 0.55, ms=6)
            shown[recipe] = RECIPES[recipe][0]
    for ax, title in zip(axes, ("validation text VOC", "worst task's text VOC (validation)")):
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xticks([5, 10, 20, 40])
        ax.set_xlabel("training time on a quiet 2-core CPU (min)")
        ax.set_title(title, fontsize=10)
        ax.axvline(10, color="grey", lw=0.8, ls=":")
        ax.grid(alpha=0.3)
    axes[0].axhline(0.85, color="grey", lw=0.8, ls="--")
    axes[1].axhline(0.5, color="grey", lw=0.8, ls="--")
    kinds = list(timings)
    handles = [Line2D([], [], color=colours[r], lw=3, label=label) for r, label in shown.items()]
    handles += [Line2D([], [], color="k", marker="o", ls="-", label=kinds[0])]
    handles += [Line2D([], [], color="k", marker="s", ls="--", alpha=0.55, label=kind) for kind in kinds[1:]]
    fig.legend(handles=handles, loc="center right", fontsize=8, frameon=False)
    fig.suptitle("Reward quality per CPU-minute (mean over seeds; the issue's goals dashed, the 10-minute "
                 "budget dotted)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 0.78, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def meets(scores: dict) -> list[str]:
    """The constraints a set of (mean) validation scores fails, by name."""
    failed = []
    for metric, (op, bound) in CONSTRAINTS.items():
        x = scores.get(metric)
        if x is None or not (x >= bound if op == ">=" else x <= bound):
            failed.append(metric)
    return failed


def decide(results: list[dict], timing: dict, liv: list[dict] | None = None,
           avx2: dict | None = None) -> tuple[str | None, str, list[str]]:
    """The rule above on the saved results: (the screen's leader or None, the preset's recipe, the table);
    `liv`: the baseline's runs (default: the reward study's LIV at 600 steps); `avx2`: step times on the
    AVX2 path (for the amendment)."""
    screened = [r for r in results if r.get("screen")]
    budget = screened[0]["screen"] if screened else 600 * timing["liv"]
    liv = [r for r in reward_study("liv") if r["steps"] == 600] if liv is None else liv
    lines = [f"The screen: every lever at LIV's 600 steps of quiet training time ({budget:.0f} s here), seed 0; "
             "validation set.", "",
             "| recipe | steps | text VOC | worst task | goal acc. | other words | success AUC | fails |",
             "|---|---|---|---|---|---|---|---|"]
    leader, best = None, -2.0
    for recipe in SCREEN_RECIPES:
        run = next((r for r in screened if r["recipe"] == recipe and r["seed"] == 0), None)
        if run is None:
            continue
        steps = run["steps"]
        v = run["sets"]["validation"]
        failed = meets(v)
        lines.append(f"| {RECIPES[recipe][0]} | {steps} | {v['voc_text']:.2f} | "
                     f"{min(v['voc_per_task'].values()):.2f} | {v['goal_accuracy']:.3f} | {v['voc_other_text']:.2f} | "
                     f"{v['success_auc']:.3f} | {', '.join(failed) or '-'} |")
        if not failed and v["voc_text"] > best:
            leader, best = recipe, v["voc_text"]
    lines += ["", f"Leader (eligible, highest text VOC): {leader or 'none'}."]
    preset = "liv"
    if leader:
        runs = [r for r in screened if r["recipe"] == leader]
        if len(runs) >= 3:
            vals = {m: float(np.mean([r["sets"]["validation"][m] for r in runs])) for m in CONSTRAINTS}
            a = studylib.estimate([r["sets"]["validation"]["voc_text"] for r in runs])
            b = studylib.estimate([r["sets"]["validation"]["voc_text"] for r in liv])
            gap, threshold, word = studylib.compare(a, b)
            failed = meets(vals)
            verdict = {"a": "ahead", "b": "behind", "tie": "a tie"}[word]
            lines.append(f"Over its {len(runs)} seeds: validation text VOC "
                         f"{studylib.mean_std([r['sets']['validation']['voc_text'] for r in runs])} against LIV's "
                         f"{studylib.mean_std([r['sets']['validation']['voc_text'] for r in liv])}: gap {gap:+.2f}, "
                         f"threshold {threshold:.2f}, {verdict}; constraints on the means: "
                         f"{'met' if not failed else 'fails ' + ', '.join(failed)}.")
            ratio = (avx2[leader] / avx2["liv"]) if avx2 and leader in avx2 and "liv" in avx2 else None
            if ratio is not None:
                lines.append(f"On the AVX2 path its step takes {ratio:.2f} of LIV's.")
            if not failed and (word == "a" or (word == "tie" and ratio is not None and ratio <= AVX2_STEP_RATIO)):
                preset = leader
        else:
            lines.append(f"{leader} has {len(runs)} of 3 seeds: no decision yet.")
    lines.append(f"The `cpu-small` preset: {preset}.")
    return leader, preset, lines


def main(argv=None) -> int:
    args = parse_args(argv)
    args.results.mkdir(parents=True, exist_ok=True)
    if args.time:
        time_recipes(args)
        return 0
    if args.leader:
        timing = json.loads((args.results / "step_seconds.json").read_text())[machine_key()]
        print(decide(load(args.results), timing)[0] or "none")
        return 0
    avx2 = next((t for kind, t in json.loads((args.results / "step_seconds.json").read_text()).items()
                 if kind.endswith("AVX2 fp32")), None) if (args.results / "step_seconds.json").is_file() else None
    if args.minutes is not None and not args.table:
        run_budget(args)
    elif not args.table:
        run_stages(args)
    timings = json.loads((args.results / "step_seconds.json").read_text())
    here = timings.get(machine_key(), {})
    results = all_results(args.results, borrow=not args.smoke)
    if not here or "liv" not in here:
        print("no step times for this machine (run --time): no tables")
        return 0
    text = ["Validation set:", "", *curve_table(results, here), "", "mt1:", "", *curve_table(results, here, "mt1"),
            "", *decide(load(args.results), here, avx2=avx2)[2], "", "Budget runs (test split):", "",
            *budget_table(args.results),
            "", f"Step times (s per step, quiet machine): {json.dumps(timings)}", f"platform: {platform.platform()}"]
    (args.results / "study.md").write_text("\n".join(text) + "\n")
    figure(results, {kind.split(" / ")[-1]: t for kind, t in timings.items()}, args.results / "compute.png")
    print("\n".join(text))
    print(f"wrote {args.results / 'study.md'} and {args.results / 'compute.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
