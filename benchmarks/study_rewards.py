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

The rows, the recipe search and its decision rule (fixed before the search, with its amendments), the
command line's settings and the training are in studylib.py: the planning and LCBC studies train and
reuse this study's models through it.

    python benchmarks/study_rewards.py                      # the full study (about 2.5 h on 2 cores)
    python benchmarks/study_rewards.py --rows liv clip      # some rows only
    python benchmarks/study_rewards.py --rescore            # score saved runs on the extra held-out sets
    python benchmarks/study_rewards.py --rescore --retrain --rows best   # ... training again runs whose model is gone
    python benchmarks/study_rewards.py --suite ten --seeds 1 --rows untrained liv clip best   # all ten tasks
    python benchmarks/study_rewards.py --smoke --out /tmp/s --results /tmp/s/results   # tests
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import studylib

METRICS = ("voc_text", "voc_image", "goal_accuracy", "correct_minus_random", "success_auc",
           "paraphrase_goal_accuracy", "paraphrase_voc_text")


# Held-out sets besides the reported test split (which keeps its settings, make_data's): each run is scored on
# them too. "validation" is where recipes are chosen (other placements: the heldout split's seed + 1;
# failures mixed, random-action and another task's expert); "mt1" is drawn another way (MetaWorld's own
# placement list, random-action failures of another length), a check that a win is not our split's.
EXTRA_SETS = {
    "validation": dict(split="heldout", seed=1, failure_kind="mixed"),
    "mt1": dict(split="heldout", placements="mt1", failure_kind="random", failure_steps=100),
}


def make_data(out: Path, args) -> tuple[Path, Path]:
    """The quickstart's splits (the same seeds and sizes), generated once."""
    train = studylib.train_split(out, args)
    heldout = studylib.make_set(out, "heldout", args, episodes=args.heldout_episodes,
                                failures=args.heldout_failures, failure_kind="random", split="heldout")
    return train, heldout


def score_sets(model, out: Path, args) -> dict:
    """The model's metrics on every extra held-out set (see EXTRA_SETS)."""
    from open_liv.data import open_dataset
    from open_liv.evaluation import evaluate_dataset

    scores = {}
    for name, settings in EXTRA_SETS.items():
        data = studylib.make_set(out, name, args, episodes=args.heldout_episodes, failures=args.heldout_failures,
                                 **settings)
        metrics = evaluate_dataset(model, open_dataset(data), progress=False)
        scores[name] = {k: metrics.get(k) for k in (*METRICS[:5], "voc_other_text", "voc_per_task",
                                                    "success_auc_by_failure_kind",
                                                    "episodes", "successful_episodes")}
    return scores


def run_one(row: studylib.Row, seed: int, train_data: Path, heldout: Path, out: Path, args) -> dict:
    from open_liv.data import open_dataset
    from open_liv.evaluation import evaluate_dataset
    from open_liv.tasks import TASKS

    start = time.perf_counter()
    model, steps = studylib.train_row(row, seed, train_data, out, args)
    paraphrases = {t.instruction: t.paraphrases for t in TASKS.values()}
    metrics = evaluate_dataset(model, open_dataset(heldout), paraphrases=paraphrases, progress=False)
    return {"sets": score_sets(model, out, args), "row": row.name, "label": row.label, "seed": seed, "steps": steps,
            "seconds": round(time.perf_counter() - start, 1), "overrides": row.overrides,
            **{k: metrics.get(k) for k in (*METRICS, "voc_other_text", "voc_per_task", "episodes",
                                           "successful_episodes")},
            "curves": [{"success": True, **{k: np.round(c[k], 4).tolist() for k in ("value_text", "value_image")}}
                       for c in metrics["curves"] if c["success"]]}


def table(results: dict[str, list[dict]], study_rows: list[studylib.Row]) -> str:
    head = ["row", "seeds", "VOC text", "VOC image", "goal acc.", "correct − random", "success AUC",
            "paraphrase goal acc.", "paraphrase VOC"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in study_rows:
        runs = results.get(row.name, [])
        if runs:
            cells = [studylib.mean_std([r[m] for r in runs]) for m in METRICS]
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
            study_rows: list[studylib.Row]) -> tuple[int, list[str]]:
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
                model, _ = studylib.train_row(row, result["seed"], train_data, out, args)
                shutil.rmtree(out / "runs" / path.stem / "checkpoints", ignore_errors=True)
                again = evaluate_dataset(model, open_dataset(heldout), progress=False)["voc_text"]
                result["retrained_voc_text"] = again
                print(f"   retrained {path.stem}: test-split VOC text {again:.4f} (saved {result['voc_text']:.4f})")
        else:
            torch.manual_seed(result["seed"])  # the trained rows' initialisation, as run_one makes it
            model = create_model(args.arch, image_size=args.image_size)
        result["sets"] = score_sets(model, out, args)
        studylib.save_json(path, result)
        done += 1
        print(f"   rescored {path.stem}: " + "; ".join(
            f"{name} VOC text {m['voc_text']:.2f}, success AUC {m['success_auc'] or float('nan'):.2f}"
            for name, m in result["sets"].items()), flush=True)
    return done, missing


def sets_table(results: dict[str, list[dict]], study_rows: list[studylib.Row]) -> str:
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
                cells = [studylib.mean_std([s[m] for s in scored])
                         for m in ("voc_text", "voc_image", "goal_accuracy", "success_auc")]
                cells += [studylib.mean_std([k.get(kind) for k in kinds]) for kind in ("random", "other-expert")]
                rows.append(f"| {row.label} | {len(scored)} | " + " | ".join(cells) + " |")
        if rows:
            lines += ["", f"Held-out set `{name}` ({EXTRA_SETS[name]}):", "", "| " + " | ".join(head) + " |",
                      "|" + "---|" * len(head), *rows]
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None, parser_out: list | None = None):
    """The reward study's command line (studylib.parse_reward_args, with this module's docstring as its help)."""
    return studylib.parse_reward_args(argv, parser_out, description=__doc__)


def main(argv: list[str] | None = None) -> int:
    found: list = []
    args = parse_args(argv, found)
    parser = found[0]
    study_rows = studylib.rows(args.seeds, smoke=args.smoke)
    unknown = set(args.rows or []) - {r.name for r in study_rows}
    if unknown:
        parser.error(f"unknown rows {sorted(unknown)}; rows: {', '.join(r.name for r in study_rows)}")
    out = args.out
    skip = ("out", "results", "rows", "smoke", "seeds", "rescore", "retrain", "suite", "workers", "table",
            "hide_goal_marker", "image_size")
    settings = {k: v for k, v in vars(args).items() if k not in skip}
    if args.hide_goal_marker:  # absent at its default: the studies saved before it existed still match
        settings["hide_goal_marker"] = True
    if args.image_size is not None:  # the same: recorded only when given
        settings["image_size"] = args.image_size
    results_dir = args.results
    # what the saved results and the generated data depend on (seeds may be added later)
    for folder, flag in ((results_dir, "--results"), (out, "--out")):
        saved = folder / "settings.json"
        if saved.exists() and json.loads(saved.read_text()) != settings:
            parser.error(f"{folder} holds a study with other settings ({saved}); pick another {flag}")
    for folder in (results_dir,) if args.table else (results_dir, out):
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "settings.json").write_text(json.dumps(settings, indent=2) + "\n")
    start = time.perf_counter()
    if not args.table:
        train(args, out, results_dir, study_rows)
    results: dict[str, list[dict]] = {}
    for path in sorted(results_dir.glob("*__seed*.json")):
        r = json.loads(path.read_text())
        results.setdefault(r["row"], []).append(r)
    other_words = results_dir / "other_words.json"
    text = table(results, study_rows) + sets_table(results, study_rows)
    if args.suite == "six":  # the recipe is chosen on the six tasks; the ten-task suite reports it
        text += studylib.decide(results, study_rows,
                                json.loads(other_words.read_text()) if other_words.is_file() else None)
    text += claims_text(results)
    (results_dir / "study.md").write_text(text + "\n")
    print(text)
    compared = {label: results[name] for name, label in (("liv", "LIV"), ("clip", "CLIP"), ("vip", "VIP-I"))
                if name in results}
    if compared and not args.table:
        from open_liv.plots import progress_curves

        progress_curves({name: [c for run in runs for c in run["curves"]] for name, runs in compared.items()},
                        results_dir / "study_curves.png", title=f"held-out expert episodes, {len(args.tasks)} tasks, "
                        f"{args.steps} steps from random init (all seeds pooled)")
    print(f"wrote {results_dir}/study.md" + (f", {results_dir}/study_curves.png" if compared and not args.table
                                            else "") + f" ({(time.perf_counter() - start) / 60:.1f} min this run)")
    return 0


def train(args, out: Path, results_dir: Path, study_rows: list[studylib.Row]) -> None:
    """Every missing (row, seed) trained and scored, seed 0 of every row first; each result saved as it
    finishes."""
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
            studylib.save_json(path, result)
            # final/ is all a finished run needs; each checkpoint holds the Adam state too (~240 MB)
            shutil.rmtree(out / "runs" / f"{row.name}__seed{seed}" / "checkpoints", ignore_errors=True)
            print(f"   {row.name} seed {seed}: " + ", ".join(f"{k} {result[k]:.2f}" for k in METRICS
                                                            if result[k] is not None) + f" ({result['seconds']:.0f} s)",
                  flush=True)


def episode_vocs(run: dict, key: str) -> list[float]:
    """The per-episode VOC of a result's held-out expert episodes (test split), `key` value_text or value_image."""
    from open_liv.metrics import voc

    return [voc(c[key]) for c in run["curves"] if c["success"]]


CLAIMS = [  # (claim, row a, row b, metric, the row the paper expects ahead)
    ("LIV fine-tunes better than CLIP alone (InfoNCE)", "liv", "clip", "voc_text", "a"),
    ("LIV fine-tunes better than CLIP alone (InfoNCE)", "liv", "clip", "voc_image", "a"),
    ("LIV better than VIP-I alone (image goals)", "liv", "vip", "voc_image", "a"),
    ("LIV better than TCN+CLIP", "liv", "tcn-0.1", "voc_text", "a"),
    ("TCN+CLIP: alpha 0.1 trains better than 0.5", "tcn-0.1", "tcn-0.5", "voc_text", "a"),
    ("VIP-L (weight 0.1) helps", "vipl-0.1", "liv", "voc_text", "a"),
    ("VIP-L (weight 1, 3 negatives, temperature 0.1) helps", "best", "liv", "voc_text", "a"),
    ("sub-clip sampling (Algorithm 1) beats whole episodes (the released code)", "liv", "liv-episode", "voc_text", "a"),
]


def claims_text(results: dict[str, list[dict]]) -> str:
    """The paper's claims on the test split by the verdict rule: VOC per seed, the episodes' error paired
    (every row is scored on the same held-out episodes)."""
    found = []
    for claim, a, b, metric, expect in CLAIMS:
        if not results.get(a) or not results.get(b) or "curves" not in results[a][0]:
            continue
        key = "value_text" if metric == "voc_text" else "value_image"
        runs_a, runs_b = ({r["seed"]: r for r in results[name]} for name in (a, b))
        per_a = [episode_vocs(r, key) for r in runs_a.values()]
        per_b = [episode_vocs(r, key) for r in runs_b.values()]
        common = sorted(set(runs_a) & set(runs_b)) or [min(runs_a)]
        paired = studylib.paired_error([episode_vocs(runs_a[s], key) for s in common if s in runs_a],
                                       [episode_vocs(runs_b.get(s, runs_b[min(runs_b)]), key) for s in common])
        ea = studylib.estimate([r[metric] for r in runs_a.values()], studylib.episode_error(per_a))
        eb = studylib.estimate([r[metric] for r in runs_b.values()], studylib.episode_error(per_b))
        label = "text VOC" if metric == "voc_text" else "image VOC"
        found.append(studylib.Claim(claim, f"{a} {label}", ea, f"{b} {label}", eb, expect, ".2f", paired))
    if not found:
        return ""
    return "\n".join(["", "", "The paper's claims by the verdict rule (test split, held-out expert episodes):", "",
                      *studylib.claims_table(found), "", f"The rule: {studylib.VERDICT_RULE}"])


if __name__ == "__main__":
    raise SystemExit(main())
