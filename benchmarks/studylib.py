"""What the studies and benchmarks in benchmarks/ share, in one module. Scripts import it as `import studylib`
(Python puts a script's own folder on sys.path when it runs as `python benchmarks/<script>.py`); no script
imports another.

- The reward study (study_rewards.py): its rows, the recipe search and its decision rule (`rows`,
  `search_rows`, `decide`), its shared settings (`parse_reward_args`), its demos and its training
  (`make_set`, `train_split`, `train_row`). The planning and LCBC studies reuse the reward study's models
  through `train_reward_row`, trained into the reward study's OUT exactly as the reward study trains them.
- The LCBC study (study_bc.py, bc_plateau.py): its settings, encoders and demos (`parse_bc_args`,
  `bc_encoders`, `bc_demos`).
- Results: `mean_std` (mean ± sample std over seeds, ddof 1), `save_json` (written atomically) and the one
  verdict rule every claims table follows (`VERDICT_RULE`, `Estimate`, `rate_estimate`, `compare`,
  `claims_table`).
- The inference paths that encode.py and reward.py compare (`INFERENCE_PATHS`), the machine a benchmark ran
  on and a model's FLOPs (encode.py, train.py: `describe`, `count_gflop`, `machine_fraction`).
- `factories()`: tests/factories.py (the test suite's synthetic videos and their fit), for encode.py and
  bf16_error.py: the one thing benchmarks take from outside the library, so the one place here that puts a
  folder (the repository root) on sys.path.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from open_liv.quickstart import DEFAULT_TASKS

HERE = Path(__file__).resolve().parent
RESULTS = Path(__file__).parent / "study_rewards"  # the reward study's results (its --results default)


# --- the reward study: rows, the recipe search and its decision rule -----------------------------------

@dataclass
class Row:
    name: str
    label: str
    overrides: dict = field(default_factory=dict)  # TrainConfig fields over the base below
    seeds: int = 1
    trained: bool = True


# The base of every row: the quickstart's data path and optimiser (sub-clips, Adam lr 1e-4, batch 32 and
# 600 steps from the command line), the LIV objective, with the objective-specific settings set per row.
# Fixed here, not taken from a preset, so a change of the presets never changes a row.
BASE = dict(objective="liv", num_negatives=0, temperature="none", sampling="subclip", lang_weight=None, lr=1e-4)


def rows(seeds: int, smoke: bool = False) -> list[Row]:
    """The paper's comparison (Fig. 5/6 and the ablations), as rows of the study, then the recipe search
    (with `smoke`, SMOKE_SEARCH_ROWS of the search and none of SMOKE_SKIP)."""
    if smoke:
        return [r for r in rows(seeds) if r.name not in SMOKE_SKIP
                and (not r.name.startswith(("l-", "s-")) or r.name in SMOKE_SEARCH_ROWS)]
    return [
        Row("untrained", "untrained", trained=False, seeds=1),
        Row("liv", "LIV (InfoNCE + VIP-I), sub-clips", {}, seeds),
        Row("clip", "CLIP (InfoNCE only)", {"objective": "clip"}, seeds),
        Row("vip", "VIP-I only", {"objective": "vip"}),
        Row("tcn-0.1", "TCN+CLIP, tcn_alpha 0.1", {"objective": "tcn+clip", "tcn_alpha": 0.1, "num_negatives": 3},
            seeds),
        Row("tcn-0.5", "TCN+CLIP, tcn_alpha 0.5", {"objective": "tcn+clip", "tcn_alpha": 0.5, "num_negatives": 3}),
        Row("liv-mask", "LIV + mask duplicate texts", {"mask_duplicate_texts": True}),
        Row("liv-episode", "LIV, whole-episode sampling", {"sampling": "episode"}),
        Row("vipl-0.1", "LIV + VIP-L 0.1", {"objective": "liv+vipl", "lang_weight": 0.1}),
        Row("vipl-1", "LIV + VIP-L 1, 3 negatives (temperature none)",
            {"objective": "liv+vipl", "num_negatives": 3}),
        Row("best", "LIV + VIP-L 1, 3 negatives, temperature 0.1 fixed (cpu-small)",
            {"objective": "liv+vipl", "num_negatives": 3, "temperature": "fixed", "temperature_value": 0.1}, seeds),
        Row("vipl-1-learnable", "LIV + VIP-L 1, 3 negatives, learnable temperature (from 0.1)",
            {"objective": "liv+vipl", "num_negatives": 3, "temperature": "learnable", "temperature_value": 0.1}),
        # --seeds caps a search row's seeds too (the ten-task suite runs a runner-up once)
        *[dataclasses.replace(r, seeds=min(r.seeds, seeds)) for r in search_rows()],
    ]


# The recipe search (at most 8 candidates, the quickstart's budget: tiny-rn, 600 steps x 32), each a change
# of cpu-small ("best", rows s-...) or of the LIV row (l-...). The decision rule was fixed before these runs:
# rank by the mean text VOC over 3 seeds on the validation set, subject to validation goal accuracy
# >= 0.97; a gap smaller than the larger seed std is a tie, and a tie keeps the pure LIV recipe. Seed 0
# first; a candidate is within reach (gets seeds 1 and 2) when its seed-0 validation text VOC is at least
# cpu-small's 3-seed mean minus its std.
# Amended 2026-12-15, before any search row had a result: also subject to a validation voc_other_text
# (text VOC under the other tasks' instructions, benchmarks/other_words.py) of at most 0.3. cpu-small's
# curves rise under any instruction (0.83-0.89 over 3 seeds, against its own 0.91-0.94; LIV, CLIP and
# TCN+CLIP 0.1 stay within -0.17..0.07): text VOC alone rewards visual progress, not language.
# Amended the same day, still before any search row had a result: "cpu-small + TCN 1" gave its place to
# "LIV + TCN 0.3" (the LIV row's objective, which follows the words, with the frame-order term that fixed
# drawer-close), run first: every other candidate starts from cpu-small, whose words-blindness they may
# inherit. Amended at 09:30 UTC, the first search row (l-tcn0.3) still training: cpu-small fails the
# other-words constraint, so "within reach" is measured from the best *eligible* of LIV and cpu-small
# (mean - std over its seeds) and needs seed 0 to meet the constraints; means over seeds throughout.
# `decide` applies the rule to the saved results (study.md's last table). Amended at 10:05 UTC, with
# l-tcn0.3 and s-tcn0.1 scored and s-tcn0.3 training: s-tcn0.1 kept cpu-small's blindness to the words
# (validation voc_other_text 0.90), so of the five candidates not yet started, four that change cpu-small
# (s-aug, s-lr3e-4, s-tcn0.3-lr3e-4, s-tcn0.3-aug) gave their places to changes of the LIV row, which
# follows the words: cpu-small's temperature and negatives without VIP-L (l-t0.1, also the test of
# whether VIP-L causes the blindness), lr 3e-4 (l-lr3e-4, l-t0.1-lr3e-4) and the augmentation (l-aug).
# s-neg7 (VIP-L with more negatives) stays. Choosing candidates on validation scores is what the
# validation set is for; every candidate still reports its test split once.
CPU_SMALL = {"objective": "liv+vipl", "num_negatives": 3, "temperature": "fixed", "temperature_value": 0.1}
SEARCH_SEEDS: dict[str, int] = {"l-t0.1": 3}  # candidates within reach and their seed count
# The smoke run (benchmarks/tests/test_study_rewards.py) keeps one row per objective and the search's augmentation; the
# other rows change a TrainConfig field that tests/test_train.py trains with already (duplicate-text
# masking, whole-episode sampling, a learnable temperature, a TCN weight) or an objective's weights.
SMOKE_SEARCH_ROWS = ("l-aug",)
SMOKE_SKIP = ("tcn-0.5", "vipl-0.1", "vipl-1", "liv-mask", "liv-episode", "vipl-1-learnable")


def search_rows() -> list[Row]:
    candidates = [
        ("l-tcn0.3", "LIV + TCN 0.3 (no VIP-L)", {"tcn_weight": 0.3}),  # on the LIV row, not cpu-small
        ("s-tcn0.1", "cpu-small + TCN 0.1", {"tcn_weight": 0.1}),
        ("s-tcn0.3", "cpu-small + TCN 0.3", {"tcn_weight": 0.3}),
        ("l-t0.1", "LIV, 3 negatives, temperature 0.1 fixed (cpu-small without VIP-L)",
         {"num_negatives": 3, "temperature": "fixed", "temperature_value": 0.1}),
        ("l-lr3e-4", "LIV, lr 3e-4", {"lr": 3e-4}),
        ("l-t0.1-lr3e-4", "LIV, 3 negatives, temperature 0.1, lr 3e-4",
         {"num_negatives": 3, "temperature": "fixed", "temperature_value": 0.1, "lr": 3e-4}),
        ("s-neg7", "cpu-small with 7 VIP negatives", {"num_negatives": 7}),
        ("l-aug", "LIV + metaworld augmentation", {"augment": "metaworld"}),
    ]
    return [Row(name, label, {**({} if name.startswith("l-") else CPU_SMALL), **changes}, SEARCH_SEEDS.get(name, 1))
            for name, label, changes in candidates]


# --- the reward study: data and training ---------------------------------------------------------------

def make_set(out: Path, name: str, args, **settings) -> Path:
    """One split of demos, generated once (a `.complete` marker: a killed generation starts over)."""
    from open_liv.envs.demos import DemoConfig, generate

    target = out / "data" / name
    done = target / ".complete"
    if not done.exists():
        if target.exists():
            shutil.rmtree(target)
        generate(DemoConfig(out=target, tasks=args.tasks, size=args.size, workers=args.workers,
                            hide_goal_marker=getattr(args, "hide_goal_marker", False), **settings),
                 progress=not args.smoke)
        done.write_text("")
    return target


def train_split(out: Path, args) -> Path:
    """The reward study's training split (the quickstart's: expert demos only), generated once into OUT/data."""
    return make_set(out, "train", args, episodes=args.episodes, failures=0, failure_kind="random", split="train")


def train_row(row: Row, seed: int, train_data: Path, out: Path, args):
    """The row's model for a seed, trained into OUT/runs/<row>__seed<k> (continued if killed) unless its
    final/ is there already; the untrained row is the trained rows' initialisation. Returns (model, steps)."""
    import torch

    from open_liv.model import create_model
    from open_liv.training import TrainConfig, checkpoint_paths, resume_config, train

    image_size = getattr(args, "image_size", None)  # None: the arch's own input size
    if not row.trained:
        torch.manual_seed(seed)  # the trained rows' initialisation
        return create_model(args.arch, image_size=image_size), 0
    run = out / "runs" / f"{row.name}__seed{seed}"
    final = run / "final"
    if (final / "model.safetensors").is_file() and not checkpoint_paths(run):
        return create_model(final), args.steps  # finished earlier (its checkpoints were removed)
    if checkpoint_paths(run):
        config = resume_config(run, progress=not args.smoke)
    else:
        if run.exists():
            shutil.rmtree(run)
        config = TrainConfig(**{**BASE, **row.overrides}, data=train_data, out=run, arch=args.arch,
                             steps=args.steps, batch_size=args.batch_size, seed=seed,
                             checkpoint_every=max(args.steps // 3, 1), keep_checkpoints=1, eval_data=None,
                             progress=not args.smoke, log_every=max(args.steps // 20, 1),
                             **({"image_size": image_size} if image_size is not None else {}))
    result = train(config)
    if result.interrupted:  # Ctrl-C: train checkpointed the run; this run of the study ends here
        raise SystemExit(f"interrupted at step {result.step}: {run} is checkpointed; the same command continues it")
    return create_model(result.final), result.step


def train_reward_row(row_name: str, seed: int, reward_out: Path, smoke: bool, hide_goal_marker: bool = False,
                     image_size: int | None = None, tasks: list[str] | None = None):
    """The model of the reward study's row `row_name` for `seed`, as the reward study trains it: in its OUT
    `reward_out` (continued if killed, reused if finished), on its training split (generated there once),
    with its settings (its --smoke ones with `smoke`; without MetaWorld's goal marker with `hide_goal_marker`;
    at model input size `image_size`, None: the arch's own, as the reward study's --image-size; on `tasks`,
    None: the reward study's six, as its --tasks)."""
    args = parse_reward_args(["--out", str(reward_out)] + (["--smoke"] if smoke else [])
                             + (["--hide-goal-marker"] if hide_goal_marker else [])
                             + (["--image-size", str(image_size)] if image_size is not None else [])
                             + (["--tasks", *tasks] if tasks else []))
    recorded = reward_out / "settings.json"
    if recorded.is_file() and json.loads(recorded.read_text()).get("hide_goal_marker", False) != hide_goal_marker:
        raise ValueError(f"{reward_out} holds the reward study {'with' if hide_goal_marker else 'without'} MetaWorld's "
                         f"goal marker ({recorded}); give a --reward-out of its own")
    model, _ = train_row({r.name: r for r in rows(3)}[row_name], seed, train_split(reward_out, args), reward_out, args)
    return model


def parse_reward_args(argv: list[str] | None = None, parser_out: list | None = None, description: str | None = None):
    """The reward study's settings (its command line; `description`: the --help text)."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", choices=("six", "ten"), default="six",
                        help="six: the quickstart's tasks; ten: open_liv.tasks.TEN_TASKS (its own --out and "
                             "--results defaults: runs/study-ten, RESULTS/ten)")
    parser.add_argument("--out", type=Path, default=None, help="data and training runs (default runs/study)")
    parser.add_argument("--results", type=Path, default=None,
                        help=f"per-run results, the table and the figure (default {RESULTS})")
    parser.add_argument("--tasks", nargs="+", default=None, help="tasks (default: the suite's)")
    parser.add_argument("--episodes", type=int, default=15, help="expert training episodes per task")
    parser.add_argument("--heldout-episodes", type=int, default=5)
    parser.add_argument("--heldout-failures", type=int, default=5)
    parser.add_argument("--size", type=int, default=112)
    parser.add_argument("--arch", default="tiny-rn")
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--seeds", type=int, default=3,
                        help="seeds of the LIV, CLIP, TCN+CLIP 0.1 and best-recipe rows "
                             "(at most that many for a search row)")
    parser.add_argument("--rows", nargs="*", default=None, help="run only these rows (names)")
    parser.add_argument("--workers", type=int, default=0, help="simulator processes for the demos (0: one per core)")
    parser.add_argument("--smoke", action="store_true", help="2 tasks, 1 episode, 2 steps, batch 4, 32 px, 1 seed")
    parser.add_argument("--rescore", action="store_true",
                        help="only add the extra held-out sets to saved results that lack them (no training)")
    parser.add_argument("--retrain", action="store_true",
                        help="with --rescore: train again the runs whose model is gone (same row, seed and data)")
    parser.add_argument("--table", action="store_true",
                        help="only write study.md from the saved results (no data, no training)")
    parser.add_argument("--hide-goal-marker", action="store_true",
                        help="every split rendered without MetaWorld's goal sites (give its own --out and --results)")
    parser.add_argument("--image-size", type=int, default=None,
                        help="model input size of every row (default: the arch's own, 112 px for tiny-rn); the "
                             "tests' smoke runs use 32 px to run in less time")
    args = parser.parse_args(argv)
    if args.retrain and not args.rescore:
        parser.error("--retrain applies with --rescore only (a plain run trains what is missing anyway)")
    ten = args.suite == "ten"
    args.out = args.out or Path("runs/study-ten" if ten else "runs/study")
    args.results = args.results or (RESULTS / "ten" if ten else RESULTS)
    if args.tasks is None:
        from open_liv.tasks import TEN_TASKS

        args.tasks = list(TEN_TASKS) if ten else list(DEFAULT_TASKS)
    elif ten:
        parser.error("--suite ten runs the ten tasks of open_liv.tasks.TEN_TASKS; give --tasks or --suite, not both")
    if args.smoke:
        args.tasks = ["button-press", "drawer-close"]
        args.episodes, args.heldout_episodes, args.heldout_failures = 1, 1, 1
        args.size, args.steps, args.batch_size, args.seeds, args.workers = 32, 2, 4, 1, 1
    if parser_out is not None:
        parser_out.append(parser)
    return args


# The rows the decision ranks: the LIV recipe, cpu-small and the search's candidates (CLIP and TCN+CLIP are
# the paper's baselines, shown beside them, never chosen).
DECISION_REFERENCES = ("clip", "tcn-0.1")


def decide(results: dict[str, list[dict]], study_rows: list[Row], other_words: dict | None = None) -> str:
    """The decision rule fixed before the search, applied to the validation scores: mean text VOC over
    3 seeds, subject to goal accuracy >= 0.97 and voc_other_text <= 0.3; a gap to the leader below the
    larger of the two seed stds is a tie, and a tie keeps the LIV recipe. A leader that does not also
    beat LIV on the mt1 set by more than the larger std has not won (the issue's two-set rule). `other_words` fills
    voc_other_text for runs saved before it was a metric (benchmarks/other_words.py's results)."""
    other_words = other_words or {}

    def scores(row: str) -> list[dict]:
        out = []
        for r in results.get(row, []):
            v = r.get("sets", {}).get("validation")
            if v is not None:
                other = v.get("voc_other_text")
                if other is None:
                    other = other_words.get(f"{row}__seed{r['seed']}/validation", {}).get("voc_other_text")
                out.append({"seed": r["seed"], "voc_text": v["voc_text"], "goal_accuracy": v["goal_accuracy"],
                            "voc_other_text": other})
        return out

    names = ["liv", "best", *[r.name for r in search_rows()]]
    labels = {r.name: r.label for r in study_rows}
    stats = {}
    for name in [*names, *DECISION_REFERENCES]:
        runs = scores(name)
        if not runs:
            continue
        voc = [r["voc_text"] for r in runs]
        others = [r["voc_other_text"] for r in runs if r["voc_other_text"] is not None]
        stats[name] = dict(seeds=len(runs), mean=float(np.mean(voc)), std=float(np.std(voc)),
                           seed0=next((r["voc_text"] for r in runs if r["seed"] == 0), None),
                           goal=float(np.mean([r["goal_accuracy"] for r in runs])),
                           other=float(np.mean(others)) if others else None)
    for st in stats.values():
        st["eligible"] = st["goal"] >= 0.97 and st["other"] is not None and st["other"] <= 0.3
    ranked = sorted((n for n in names if n in stats and stats[n]["eligible"] and stats[n]["seeds"] >= 3),
                    key=lambda n: -stats[n]["mean"])
    anchors = [stats[n]["mean"] - stats[n]["std"] for n in ("liv", "best") if n in stats and stats[n]["eligible"]
               and stats[n]["seeds"] >= 2]
    reach = max(anchors) if anchors else None
    # (the rule and its amendments lived in study_rewards.py until they moved here; study.md keeps the words)
    lines = ["", "", "Decision (validation set; rule fixed before the search, see `study_rewards.py`):", "",
             "| row | seeds | VOC text | seed 0 | goal acc. | other-words VOC | meets the constraints |"
             " within reach |", "|---|---|---|---|---|---|---|---|"]
    for name, st in stats.items():
        within = "-" if reach is None or st["seed0"] is None or name in ("liv", "best", *DECISION_REFERENCES) else (
            "yes" if st["seed0"] >= reach and st["eligible"] else "no")  # seed 0's constraints, as it is all there is
        other = "-" if st["other"] is None else f"{st['other']:.2f}"
        ref = " (reference)" if name in DECISION_REFERENCES else ""
        seed0 = "-" if st["seed0"] is None else f"{st['seed0']:.2f}"
        # 3 decimals where 2 would round across the constraint (0.969 is not >= 0.97)
        goal = f"{st['goal']:.3f}" if (st["goal"] >= 0.97) != (round(st["goal"], 2) >= 0.97) else f"{st['goal']:.2f}"
        lines.append(f"| {labels.get(name, name)}{ref} | {st['seeds']} | {st['mean']:.2f} ± {st['std']:.2f} | "
                     f"{seed0} | {goal} | {other} | {'yes' if st['eligible'] else 'no'} | {within} |")
    if not ranked:
        verdict = "no eligible row has 3 seeds yet: no decision"
    else:
        leader = ranked[0]
        ties = [n for n in ranked[1:] if stats[leader]["mean"] - stats[n]["mean"]
                < max(stats[leader]["std"], stats[n]["std"])]
        lead_mt1, liv_mt1 = _set_vocs(results, leader, "mt1"), _set_vocs(results, "liv", "mt1")
        if leader != "liv" and "liv" in ties:
            verdict = f"{labels[leader]} ties the LIV recipe: the tie keeps LIV"
        elif leader != "liv" and lead_mt1 and liv_mt1 and (
                np.mean(lead_mt1) - np.mean(liv_mt1) < max(np.std(lead_mt1), np.std(liv_mt1))):
            verdict = (f"{labels[leader]} leads on validation but not on mt1 (text VOC {np.mean(lead_mt1):.2f} vs "
                       f"LIV's {np.mean(liv_mt1):.2f}): a recipe that wins on one set and not the other has not won; "
                       "LIV stays")
        else:
            verdict = f"winner: {labels.get(leader, leader)}" + (f" (ties: {', '.join(labels[n] for n in ties)})"
                                                               if ties else "")
    waiting = [n for n in names[2:] if n in stats and stats[n]["seeds"] < 3]
    if waiting and reach is not None:
        pending = [n for n in waiting if stats[n]["eligible"] and stats[n]["seed0"] is not None
                   and stats[n]["seed0"] >= reach]
        verdict += f"; within-reach threshold {reach:.2f} (the best eligible of LIV and cpu-small: mean − std)"
        if not pending:
            verdict += ": every candidate within it has its 3 seeds, so the decision is final"
        elif ranked and not any(_could_win([r["voc_text"] for r in scores(n)], stats[ranked[0]]) for n in pending):
            verdict += (f": final all the same, since no text VOC in [-1, 1] for the missing seeds of "
                        f"{', '.join(labels[n] for n in pending)} would clear the tie band")
        else:
            verdict += ": candidates within it get seeds 1 and 2 before the decision is final"
    return "\n".join(lines + ["", verdict + "."])


def _set_vocs(results: dict[str, list[dict]], row: str, name: str) -> list[float]:
    """A row's text VOC per seed on one of the extra held-out sets (validation, mt1)."""
    return [r["sets"][name]["voc_text"] for r in results.get(row, []) if name in r.get("sets", {})]


def _could_win(vocs: list[float], leader: dict, seeds: int = 3) -> bool:
    """Whether some text VOCs for the missing seeds (a grid over [-1, 1]) would put a candidate with
    `vocs` ahead of `leader` (its mean and std) by more than the larger std: a win under the rule."""
    grid = np.linspace(-1, 1, 201 if seeds - len(vocs) == 1 else 101)
    missing = np.stack(np.meshgrid(*[grid] * (seeds - len(vocs))), -1).reshape(-1, seeds - len(vocs))
    runs = np.concatenate([np.broadcast_to(vocs, (len(missing), len(vocs))), missing], 1)
    gap = runs.mean(1) - leader["mean"]
    return bool((gap > np.maximum(runs.std(1), leader["std"])).any())


# --- the LCBC study: settings, encoders, demos ---------------------------------------------------------

# encoder name -> the reward study's row
ENCODERS = {"untrained": "untrained", "liv": "liv", "clip": "clip", "vip": "vip", "tcn+clip": "tcn-0.1"}


def bc_encoders(args, seed: int | None = None) -> dict[str, Path]:
    """A model directory per encoder of the LCBC study: the reward study's rows at model seed `seed`
    (default --model-seed), trained when missing."""
    seed = args.model_seed if seed is None else seed
    dirs = {}
    for name in args.encoders:
        image_size = getattr(args, "image_size", None)
        target = args.out / "encoders" / (f"{ENCODERS[name]}__seed{seed}{'-nomarker' if args.hide_goal_marker else ''}"
                                          + (f"-{image_size}px" if image_size is not None else ""))
        if not (target / "model.safetensors").is_file():
            print(f"== encoder {name}: the reward study's row {ENCODERS[name]!r}, seed {seed}", flush=True)
            train_reward_row(ENCODERS[name], seed, args.reward_out, args.smoke, args.hide_goal_marker,
                             image_size).save_pretrained(target)
        dirs[name] = target
    return dirs


def bc_demos(args) -> Path:
    """The LCBC study's expert demos (the train split's placements), generated once into OUT/data."""
    import zlib

    from open_liv.envs.demos import DemoConfig, generate

    target = args.out / "data" / (f"train{args.demos}-{args.size}px-{zlib.crc32(' '.join(args.tasks).encode()):08x}"
                                  + ("-nomarker" if args.hide_goal_marker else ""))
    if not (target / ".complete").exists():
        shutil.rmtree(target, ignore_errors=True)
        generate(DemoConfig(out=target, tasks=args.tasks, episodes=args.demos, size=args.size, split="train",
                            workers=args.workers, hide_goal_marker=args.hide_goal_marker), progress=not args.smoke)
        (target / ".complete").write_text("")
    return target


def parse_bc_args(argv=None, description: str | None = None):
    """The LCBC study's settings (its command line; `description`: the --help text)."""
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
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
    parser.add_argument("--encoder-seeds", type=int, nargs="+", default=None,
                        help="several seeds of the reward study's rows, --seeds policies each (objectives, not models)")
    parser.add_argument("--placements", choices=("shared", "per-policy"), default="shared",
                        help="per-policy: each policy of a configuration on its own evaluation placements, so the "
                             "spread between policies includes placement noise")
    parser.add_argument("--checkpoints", choices=("all", "last"), default="all",
                        help="the checkpoints rolled out (all: half-way and final)")
    parser.add_argument("--hide-goal-marker", action="store_true",
                        help="demos, encoders (give a --reward-out of its own) and rollouts without MetaWorld's goal "
                             "sites")
    parser.add_argument("--size", type=int, default=112)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--table", action="store_true", help="only write study.md from the saved results")
    parser.add_argument("--smoke", action="store_true", help="1 task, 1 demo, 2 encoders, 20 steps, 1 episode")
    parser.add_argument("--image-size", type=int, default=None,
                        help="the encoders' model input size (default: the arch's own, 112 px for tiny-rn; give a "
                             "--reward-out of its own); the tests' smoke runs use 32 px to run in less time")
    args = parser.parse_args(argv)
    if args.smoke:
        args.tasks, args.encoders = ["button-press"], ["untrained", "liv"]
        args.demos, args.steps, args.episodes = 1, 20, 1
        args.max_steps, args.seeds, args.size, args.workers = 10, 1, 32, 1
    return args


# --- results ---------------------------------------------------------------------------------------------

def mean_std(values: list[float], spec: str = ".2f") -> str:
    """Mean ± sample std (ddof 1) of the finite values, each formatted with `spec` (one value: itself; none: "-")."""
    values = [v for v in values if v is not None and np.isfinite(v)]
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:{spec}}"
    return f"{np.mean(values):{spec}} ± {np.std(values, ddof=1):{spec}}"


# --- the verdict rule --------------------------------------------------------------------------------------

VERDICT_RULE = (
    "A row's estimate is the mean over its n seeds; its standard error is sqrt(s^2 / n + e^2), with s the sample "
    "std over seeds (ddof 1) and e the evaluation set's own sampling error where every seed was scored on the same "
    "set (placements or episodes): for a success rate over m rollouts the binomial error with Agresti-Coull's "
    "p~ = (successes + 2) / (m + 4), sqrt(p~ (1 - p~) / (m + 4)) (never 0 at 0 or 100 %), and for a metric averaged "
    "over m episodes the per-episode std over sqrt(m); e = 0 where each seed had its own set, whose noise is then "
    "inside s. With one seed s is unknown and the error is e alone (marked 'one seed'). A gap d between two rows "
    "decides a comparison when |d| > t * sqrt(SE_a^2 + SE_b^2), t the two-sided 95 % quantile of Student's t with "
    "Welch-Satterthwaite degrees of freedom (the s terms count n - 1 each, the e terms as known: 1.96 when only e "
    "terms remain); otherwise it is a tie. Where both rows were scored on the same episodes and the per-episode "
    "scores are kept (the reward study), the two e terms are replaced by one, the e of the per-episode differences "
    "(paired). A claim is 'agree' when decided in the paper's direction, 'disagree' when decided against it, "
    "'inconclusive' on a tie.")


@dataclass
class Estimate:
    """A row's mean over seeds and its standard error by `VERDICT_RULE`."""

    mean: float
    n: int
    std: float | None
    """Sample std over the seeds (ddof 1); None with one seed."""
    shared_error: float = 0.0
    """e: the sampling error of an evaluation set every seed shared (0 when each seed had its own)."""

    @property
    def seed_variance(self) -> float:
        return 0.0 if self.std is None else self.std ** 2 / self.n

    @property
    def se(self) -> float:
        return float(np.sqrt(self.seed_variance + self.shared_error ** 2))

    def text(self, spec: str = ".2f") -> str:
        spread = f" ± {self.std:{spec}}" if self.std is not None else ""
        return f"{self.mean:{spec}}{spread} (n {self.n}{', one seed' if self.n == 1 else ''})"


def estimate(values: list[float], shared_error: float = 0.0) -> Estimate:
    """The estimate of per-seed values (`shared_error`: e of `VERDICT_RULE`)."""
    values = [float(v) for v in values]
    if not values:
        raise ValueError("no values to estimate from")
    std = float(np.std(values, ddof=1)) if len(values) > 1 else None
    return Estimate(float(np.mean(values)), len(values), std, shared_error)


def rate_estimate(rates: list[float], rollouts: int, shared: bool) -> Estimate:
    """A success rate's estimate: per-seed rates over `rollouts` each; `shared`: every seed rolled out on the
    same placements (so their binomial error does not average out across seeds; always so for one seed)."""
    if not shared and len(rates) > 1:
        return estimate(rates)
    p = (float(np.mean(rates)) * rollouts + 2.0) / (rollouts + 4.0)  # Agresti-Coull
    return estimate(rates, float(np.sqrt(p * (1 - p) / (rollouts + 4.0))))


def episode_error(per_seed_episodes: list[list[float]]) -> float:
    """e for a metric averaged over a shared set of episodes: the per-episode std (ddof 1) over sqrt(m),
    averaged over the seeds' sets."""
    errors = [np.std(v, ddof=1) / np.sqrt(len(v)) for v in per_seed_episodes if len(v) > 1]
    return float(np.mean(errors)) if errors else 0.0


def critical_t(a: Estimate, b: Estimate, variance: float) -> float:
    """The two-sided 95 % Student's t quantile at the Welch-Satterthwaite degrees of freedom of `variance`
    (its seed terms have n - 1 each; its sampling terms count as known)."""
    from scipy.stats import t

    seeds = [(e.seed_variance, e.n - 1) for e in (a, b) if e.n > 1]
    spread = sum(v ** 2 / df for v, df in seeds)
    df = variance ** 2 / spread if spread > 0 else np.inf
    return float(t.ppf(0.975, df))


def compare(a: Estimate, b: Estimate, paired_error: float | None = None) -> tuple[float, float, str]:
    """(d = a - b, its decision threshold t SE_d, 'a' | 'b' | 'tie') by `VERDICT_RULE` (`paired_error`: the
    e of per-episode differences on a set both rows were scored on, in place of their own e terms)."""
    d = a.mean - b.mean
    if paired_error is None:
        variance = a.se ** 2 + b.se ** 2
    else:
        variance = a.seed_variance + b.seed_variance + paired_error ** 2
    threshold = critical_t(a, b, variance) * float(np.sqrt(variance)) if variance > 0 else 0.0
    return d, threshold, ("a" if d > threshold else "b" if d < -threshold else "tie")


def paired_error(per_seed_a: list[list[float]], per_seed_b: list[list[float]]) -> float:
    """e of the per-episode differences a - b (ddof 1, over sqrt(m)), averaged over the seeds both have."""
    errors = []
    for a, b in zip(per_seed_a, per_seed_b):
        diff = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
        if len(diff) > 1:
            errors.append(np.std(diff, ddof=1) / np.sqrt(len(diff)))
    return float(np.mean(errors)) if errors else 0.0


def verdict(a: Estimate, b: Estimate, expect: str = "a", paired: float | None = None) -> str:
    """agree / disagree / inconclusive for a claim that expects row `expect` ('a' or 'b') ahead."""
    winner = compare(a, b, paired)[2]
    if winner == "tie":
        return "inconclusive"
    return "agree" if winner == expect else "disagree"


@dataclass
class Claim:
    """One comparison of a claims table: `a` vs `b` on one metric, the paper expecting `expect` ahead."""

    claim: str
    a_label: str
    a: Estimate
    b_label: str
    b: Estimate
    expect: str = "a"
    spec: str = ".2f"
    paired_error: float | None = None
    """e of the per-episode differences, where both rows were scored on the same episodes."""


def claims_table(claims: list[Claim]) -> list[str]:
    """Markdown lines: each claim with both estimates, the gap against its threshold and the verdict."""
    out = ["| claim | A | B | A − B (threshold t SE) | verdict |", "|---|---|---|---|---|"]
    for c in claims:
        d, threshold, _ = compare(c.a, c.b, c.paired_error)
        note = " (one seed)" if 1 in (c.a.n, c.b.n) else ""
        out.append(f"| {c.claim} | {c.a_label}: {c.a.text(c.spec)} | {c.b_label}: {c.b.text(c.spec)} | "
                   f"{d:+{c.spec}} (±{threshold:{c.spec}}) | **{verdict(c.a, c.b, c.expect, c.paired_error)}**"
                   f"{note} |")
    return out


def save_json(path: Path, data, indent: int | None = None) -> None:
    """`data` as JSON and a newline, written to a temporary file beside `path` first (a killed run leaves no
    half-written result)."""
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=indent) + "\n")
    tmp.replace(path)


# --- inference paths (encode.py, reward.py) --------------------------------------------------------------

# path -> (precision, backend) of create_model
INFERENCE_PATHS = {"fp32": ("fp32", "torch"), "torch": ("auto", "torch"), "compile": ("auto", "compile"),
                   "openvino": ("auto", "openvino")}


# --- the machine a benchmark ran on ------------------------------------------------------------------------

# The machine a benchmark ran on, its peak FLOP/s per numerics path, and a model's FLOPs: so that a
# ratio or an absolute figure means something on any CPU.
#
# Peak = cores x clock x FLOP per cycle per core, with FLOP per cycle from the ISA that
# `open_liv.model.cpu_isa` reports (the CPU's features capped by ATEN_CPU_CAPABILITY and
# ONEDNN_MAX_CPU_ISA) and the numerics path:
#   fp32 on AVX2          2 FMA units x 8 lanes x 2 FLOP    =   32
#   fp32 on AVX-512       2 FMA units x 16 lanes x 2 FLOP   =   64
#   bf16 on AVX512-BF16   2 units x 16 lanes x 2 pairs x 2  =  128  (vdpbf16ps)
#   bf16 on AMX-BF16      1 tile unit                       = 1024  (Intel's figure for TMUL)
#   bf16 without those    emulated: counted at the fp32 peak
# The clock is the highest `cpu MHz` in /proc/cpuinfo (the nominal clock in a VM; turbo can pass it),
# cores are torch's threads. Two FMA units per core is what the Xeons (Sapphire Rapids and later) and
# the EPYCs (Zen 2 and later, 256-bit) of this project have; a CPU with one halves its real peak.
# FLOPs are counted by `torch.utils.flop_counter` (convolutions and matrix products, 2 per
# multiply-add); elementwise work (BatchNorm, activations, softmax) is not counted, so a small model's
# fraction of peak understates how busy the machine is.

FLOP_PER_CYCLE = {("AVX2", "fp32"): 32, ("AVX512", "fp32"): 64, ("AVX512-BF16", "fp32"): 64,
                  ("AMX-BF16", "fp32"): 64, ("AVX512-BF16", "bf16"): 128, ("AMX-BF16", "bf16"): 1024}


def clock_ghz() -> float | None:
    """The highest `cpu MHz` of /proc/cpuinfo in GHz (None where there is none)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return None
    mhz = [float(line.split(":")[1]) for line in lines if line.startswith("cpu MHz")]
    return max(mhz) / 1000 if mhz else None


def cpu_name() -> str:
    """The CPU's model name (/proc/cpuinfo, else what `platform` says)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def peak_gflops(dtype: str) -> float | None:
    """The machine's peak GFLOP/s for the "fp32" or "bf16" path (see the comment above FLOP_PER_CYCLE)."""
    import torch

    from open_liv.model import cpu_isa

    isa, ghz = cpu_isa(), clock_ghz()
    per_cycle = FLOP_PER_CYCLE.get((isa, dtype)) or FLOP_PER_CYCLE.get((isa, "fp32"))
    if per_cycle is None or ghz is None:
        return None
    return torch.get_num_threads() * ghz * per_cycle


def describe() -> str:
    """One line: the CPU, its ISA as the kernels see it, threads, clock, peaks and torch's version."""
    import torch

    from open_liv.model import cpu_isa

    ghz, isa = clock_ghz(), cpu_isa()
    paths = ("fp32", "bf16") if (isa, "bf16") in FLOP_PER_CYCLE else ("fp32",)
    peaks = ", ".join(f"{d} peak {p:.0f} GFLOP/s" for d in paths if (p := peak_gflops(d)) is not None)
    clock = f"{ghz:.2f} GHz" if ghz else "? GHz"
    return f"{cpu_name()}: ISA {isa}, {torch.get_num_threads()} threads at {clock}, {peaks}; torch {torch.__version__}"


def count_gflop(fn, *args, **kwargs) -> float:
    """GFLOP of one call of `fn` (its backward too, if it runs one), counted by torch's flop counter."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn(*args, **kwargs)
    return counter.get_total_flops() / 1e9


def machine_fraction(gflops: float, dtype: str) -> str:
    """`gflops` as a percentage of the peak of `dtype`'s path ("?" where the peak is unknown)."""
    peak = peak_gflops(dtype)
    return "?" if not peak else f"{100 * gflops / peak:.1f} %"


def factories():
    """tests/factories.py (the test suite's synthetic videos, `fit_to_video`), imported from the repository
    root: the one thing benchmarks take from outside the library."""
    root = str(HERE.parent)
    if root not in sys.path:
        sys.path.insert(0, root)
    import tests.factories

    return tests.factories
