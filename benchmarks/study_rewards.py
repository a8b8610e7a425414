"""The reward-side study: the paper's fine-tuning comparison of objectives on the MetaWorld suite.

Every row trains the same architecture from the same random initialisation (per seed) on the same
expert demos for the same number of steps, and is scored on the same held-out split (expert episodes
on unseen placements plus random-action failures) with `open_liv.evaluation.evaluate_dataset`: VOC with
the text goal and the image goal, goal accuracy, correct-minus-random, success AUC, and goal accuracy
and VOC with the task table's held-out paraphrases. Each run's result is saved as soon as it
finishes (RESULTS/<row>__seed<k>.json, small, meant to be committed) and a rerun skips finished
runs, so the study can be run in parts; seed 0 of every row runs before the extra seeds. At the end it
writes RESULTS/study.md (the table, mean ± std over seeds) and RESULTS/study_curves.png (average value
curves, text and image goal: LIV vs CLIP vs VIP-I). Data and training runs go to OUT.

Every run is also scored on two more held-out sets (EXTRA_SETS): `validation`, where recipes are
chosen (other placements, mixed failures: success AUC against random-action and other-expert failures
apart), and `mt1` (MetaWorld's own placement list, random failures of another length). `--rescore`
adds them to saved results that lack them, from the run's final model in OUT/runs.

    python benchmarks/study_rewards.py                      # the full study (about 2.5 h on 2 cores)
    python benchmarks/study_rewards.py --rows liv clip      # some rows only
    python benchmarks/study_rewards.py --rescore            # score saved runs on the extra held-out sets
    python benchmarks/study_rewards.py --rescore --retrain --rows best   # ... training again runs whose model is gone
    python benchmarks/study_rewards.py --suite ten --seeds 1 --rows untrained liv clip best   # all ten tasks
    python benchmarks/study_rewards.py --smoke --out /tmp/s --results /tmp/s/results   # tests
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from open_liv.quickstart import DEFAULT_TASKS

RESULTS = Path(__file__).parent / "study_rewards"
METRICS = ("voc_text", "voc_image", "goal_accuracy", "correct_minus_random", "success_auc",
           "paraphrase_goal_accuracy", "paraphrase_voc_text")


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
# The smoke run (tests/test_study.py) keeps one row per objective and the search's augmentation; the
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


# Held-out sets besides the reported test split (which keeps its settings above): each run is scored on
# them too. "validation" is where recipes are chosen (other placements: the heldout split's seed + 1;
# failures mixed, random-action and another task's expert); "mt1" is drawn another way (MetaWorld's own
# placement list, random-action failures of another length), a check that a win is not our split's.
EXTRA_SETS = {
    "validation": dict(split="heldout", seed=1, failure_kind="mixed"),
    "mt1": dict(split="heldout", placements="mt1", failure_kind="random", failure_steps=100),
}


def make_set(out: Path, name: str, args, **settings) -> Path:
    """One split of demos, generated once (a `.complete` marker: a killed generation starts over)."""
    from open_liv.envs.demos import DemoConfig, generate

    target = out / "data" / name
    done = target / ".complete"
    if not done.exists():
        if target.exists():
            shutil.rmtree(target)
        generate(DemoConfig(out=target, tasks=args.tasks, size=args.size, workers=args.workers, **settings),
                 progress=not args.smoke)
        done.write_text("")
    return target


def make_data(out: Path, args) -> tuple[Path, Path]:
    """The quickstart's splits (the same seeds and sizes), generated once."""
    train = make_set(out, "train", args, episodes=args.episodes, failures=0, failure_kind="random", split="train")
    heldout = make_set(out, "heldout", args, episodes=args.heldout_episodes, failures=args.heldout_failures,
                       failure_kind="random", split="heldout")
    return train, heldout


def score_sets(model, out: Path, args) -> dict:
    """The model's metrics on every extra held-out set (see EXTRA_SETS)."""
    from open_liv.data import open_dataset
    from open_liv.evaluation import evaluate_dataset

    scores = {}
    for name, settings in EXTRA_SETS.items():
        data = make_set(out, name, args, episodes=args.heldout_episodes, failures=args.heldout_failures, **settings)
        metrics = evaluate_dataset(model, open_dataset(data), progress=False)
        scores[name] = {k: metrics.get(k) for k in (*METRICS[:5], "voc_other_text", "voc_per_task",
                                                    "success_auc_by_failure_kind",
                                                    "episodes", "successful_episodes")}
    return scores


def train_row(row: Row, seed: int, train_data: Path, out: Path, args):
    """The row's model for a seed, trained into OUT/runs/<row>__seed<k> (continued if killed) unless its
    final/ is there already; the untrained row is the trained rows' initialisation. Returns (model, steps)."""
    import torch

    from open_liv.model import create_model
    from open_liv.training import TrainConfig, checkpoint_paths, resume_config, train

    if not row.trained:
        torch.manual_seed(seed)  # the trained rows' initialisation
        return create_model(args.arch), 0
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
                             progress=not args.smoke, log_every=max(args.steps // 20, 1))
    result = train(config)
    if result.interrupted:  # Ctrl-C: train checkpointed the run; this run of the study ends here
        raise SystemExit(f"interrupted at step {result.step}: {run} is checkpointed; the same command continues it")
    return create_model(result.final), result.step


def run_one(row: Row, seed: int, train_data: Path, heldout: Path, out: Path, args) -> dict:
    from open_liv.data import open_dataset
    from open_liv.evaluation import evaluate_dataset
    from open_liv.tasks import TASKS

    start = time.perf_counter()
    model, steps = train_row(row, seed, train_data, out, args)
    paraphrases = {t.instruction: t.paraphrases for t in TASKS.values()}
    metrics = evaluate_dataset(model, open_dataset(heldout), paraphrases=paraphrases, progress=False)
    return {"sets": score_sets(model, out, args), "row": row.name, "label": row.label, "seed": seed, "steps": steps,
            "seconds": round(time.perf_counter() - start, 1), "overrides": row.overrides,
            **{k: metrics.get(k) for k in (*METRICS, "voc_other_text", "voc_per_task", "episodes",
                                           "successful_episodes")},
            "curves": [{"success": True, **{k: np.round(c[k], 4).tolist() for k in ("value_text", "value_image")}}
                       for c in metrics["curves"] if c["success"]]}


def mean_std(values: list[float]) -> str:
    values = [v for v in values if v is not None and np.isfinite(v)]
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{np.mean(values):.2f} ± {np.std(values):.2f}"


def table(results: dict[str, list[dict]], study_rows: list[Row]) -> str:
    head = ["row", "seeds", "VOC text", "VOC image", "goal acc.", "correct − random", "success AUC",
            "paraphrase goal acc.", "paraphrase VOC"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in study_rows:
        runs = results.get(row.name, [])
        if runs:
            cells = [mean_std([r[m] for r in runs]) for m in METRICS]
            lines.append(f"| {row.label} | {len(runs)} | " + " | ".join(cells) + " |")
    tasks = sorted({t for runs in results.values() for r in runs for t in (r.get("voc_per_task") or {})})
    if tasks:
        lines += ["", "Per task, VOC with the text goal (mean over seeds):", "",
                  "| row | " + " | ".join(tasks) + " |", "|" + "---|" * (len(tasks) + 1)]
        for row in study_rows:
            runs = results.get(row.name, [])
            if runs:
                cells = [f"{np.mean([r['voc_per_task'].get(t, np.nan) for r in runs]):.2f}" for t in tasks]
                lines.append(f"| {row.label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def rescore(results_dir: Path, train_data: Path, heldout: Path, out: Path, args,
            study_rows: list[Row]) -> tuple[int, list[str]]:
    """Add the extra held-out sets to saved results that lack them, from each run's final model (kept in
    OUT/runs; with --retrain, a model that is gone trains again and its test-split text VOC is recorded
    beside the saved one); returns (rescored, names of results whose model is gone)."""
    import torch

    from open_liv.data import open_dataset
    from open_liv.evaluation import evaluate_dataset
    from open_liv.model import create_model

    by_name = {r.name: r for r in study_rows}
    done, missing = 0, []
    for path in sorted(results_dir.glob("*__seed*.json")):
        result = json.loads(path.read_text())
        if "sets" in result or result["row"] not in by_name or (args.rows and result["row"] not in args.rows):
            continue
        row = by_name[result["row"]]
        if row.trained:
            final = out / "runs" / path.stem / "final"
            if not final.is_dir() and not args.retrain:
                missing.append(path.stem)
                continue
            if final.is_dir():
                model = create_model(final)
            else:  # the same row, seed and data: a deterministic retrain gives the saved model back
                model, _ = train_row(row, result["seed"], train_data, out, args)
                shutil.rmtree(out / "runs" / path.stem / "checkpoints", ignore_errors=True)
                again = evaluate_dataset(model, open_dataset(heldout), progress=False)["voc_text"]
                result["retrained_voc_text"] = again
                print(f"   retrained {path.stem}: test-split VOC text {again:.4f} (saved {result['voc_text']:.4f})")
        else:
            torch.manual_seed(result["seed"])  # the trained rows' initialisation, as run_one makes it
            model = create_model(args.arch)
        result["sets"] = score_sets(model, out, args)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(result) + "\n")
        tmp.replace(path)
        done += 1
        print(f"   rescored {path.stem}: " + "; ".join(
            f"{name} VOC text {m['voc_text']:.2f}, success AUC {m['success_auc'] or float('nan'):.2f}"
            for name, m in result["sets"].items()), flush=True)
    return done, missing


def sets_table(results: dict[str, list[dict]], study_rows: list[Row]) -> str:
    """Per extra held-out set: the rows' means ± std over the seeds scored on it."""
    lines = []
    for name in EXTRA_SETS:
        head = ["row", "seeds", "VOC text", "VOC image", "goal acc.", "success AUC", "AUC vs random",
                "AUC vs other-expert"]
        rows = []
        for row in study_rows:
            scored = [r["sets"][name] for r in results.get(row.name, []) if name in r.get("sets", {})]
            if scored:
                kinds = [s.get("success_auc_by_failure_kind") or {} for s in scored]
                cells = [mean_std([s[m] for s in scored]) for m in ("voc_text", "voc_image", "goal_accuracy",
                                                                   "success_auc")]
                cells += [mean_std([k.get(kind) for k in kinds]) for kind in ("random", "other-expert")]
                rows.append(f"| {row.label} | {len(scored)} | " + " | ".join(cells) + " |")
        if rows:
            lines += ["", f"Held-out set `{name}` ({EXTRA_SETS[name]}):", "", "| " + " | ".join(head) + " |",
                      "|" + "---|" * len(head), *rows]
    return "\n".join(lines)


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


def parse_args(argv: list[str] | None = None, parser_out: list | None = None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", choices=("six", "ten"), default="six",
                        help="six: the quickstart's tasks; ten: every task of the task table (its own --out and "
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
    args = parser.parse_args(argv)
    if args.retrain and not args.rescore:
        parser.error("--retrain applies with --rescore only (a plain run trains what is missing anyway)")
    ten = args.suite == "ten"
    args.out = args.out or Path("runs/study-ten" if ten else "runs/study")
    args.results = args.results or (RESULTS / "ten" if ten else RESULTS)
    if args.tasks is None:
        from open_liv.tasks import TASKS

        args.tasks = list(TASKS) if ten else list(DEFAULT_TASKS)
    elif ten:
        parser.error("--suite ten runs every task of the task table; give --tasks or --suite, not both")
    if args.smoke:
        args.tasks = ["button-press", "drawer-close"]
        args.episodes, args.heldout_episodes, args.heldout_failures = 1, 1, 1
        args.size, args.steps, args.batch_size, args.seeds, args.workers = 32, 2, 4, 1, 1
    if parser_out is not None:
        parser_out.append(parser)
    return args


def main(argv: list[str] | None = None) -> int:
    found: list = []
    args = parse_args(argv, found)
    parser = found[0]
    study_rows = rows(args.seeds, smoke=args.smoke)
    unknown = set(args.rows or []) - {r.name for r in study_rows}
    if unknown:
        parser.error(f"unknown rows {sorted(unknown)}; rows: {', '.join(r.name for r in study_rows)}")
    out = args.out
    skip = ("out", "results", "rows", "smoke", "seeds", "rescore", "retrain", "suite", "workers")
    settings = {k: v for k, v in vars(args).items() if k not in skip}
    results_dir = args.results
    # what the saved results and the generated data depend on (seeds may be added later)
    for folder, flag in ((results_dir, "--results"), (out, "--out")):
        saved = folder / "settings.json"
        if saved.exists() and json.loads(saved.read_text()) != settings:
            parser.error(f"{folder} holds a study with other settings ({saved}); pick another {flag}")
    for folder in (results_dir, out):
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "settings.json").write_text(json.dumps(settings, indent=2) + "\n")
    start = time.perf_counter()
    train_data, heldout = make_data(out, args)
    if args.rescore:
        done, missing = rescore(results_dir, train_data, heldout, out, args, study_rows)
        print(f"rescored {done} results" + (f"; {len(missing)} have no model left in {out / 'runs'} (their runs "
                                              f"must train again, --retrain: {', '.join(missing)})" if missing else ""))
    for seed in range(max(r.seeds for r in study_rows)):  # seed 0 of every row first
        for row in study_rows:
            if (args.rows and row.name not in args.rows) or seed >= row.seeds:
                continue
            path = results_dir / f"{row.name}__seed{seed}.json"
            if path.exists() or args.rescore:
                continue
            print(f"== {row.label}, seed {seed}", flush=True)
            result = run_one(row, seed, train_data, heldout, out, args)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(result) + "\n")
            tmp.replace(path)
            # final/ is all a finished run needs; each checkpoint holds the Adam state too (~240 MB)
            shutil.rmtree(out / "runs" / f"{row.name}__seed{seed}" / "checkpoints", ignore_errors=True)
            print(f"   {row.name} seed {seed}: " + ", ".join(f"{k} {result[k]:.2f}" for k in METRICS
                                                            if result[k] is not None) + f" ({result['seconds']:.0f} s)",
                  flush=True)
    results: dict[str, list[dict]] = {}
    for path in sorted(results_dir.glob("*__seed*.json")):
        r = json.loads(path.read_text())
        results.setdefault(r["row"], []).append(r)
    other_words = results_dir / "other_words.json"
    text = table(results, study_rows) + sets_table(results, study_rows)
    if args.suite == "six":  # the recipe is chosen on the six tasks; the ten-task suite reports it
        text += decide(results, study_rows, json.loads(other_words.read_text()) if other_words.is_file() else None)
    (results_dir / "study.md").write_text(text + "\n")
    print(text)
    compared = {label: results[name] for name, label in (("liv", "LIV"), ("clip", "CLIP"), ("vip", "VIP-I"))
                if name in results}
    if compared:
        from open_liv.plots import progress_curves

        progress_curves({name: [c for run in runs for c in run["curves"]] for name, runs in compared.items()},
                        results_dir / "study_curves.png", title=f"held-out expert episodes, {len(args.tasks)} tasks, "
                        f"{args.steps} steps from random init (all seeds pooled)")
    print(f"wrote {results_dir}/study.md" + (f", {results_dir}/study_curves.png" if compared else "")
          + f" ({(time.perf_counter() - start) / 60:.1f} min this run)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
