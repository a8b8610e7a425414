"""benchmarks/study_rewards.py end to end at its --smoke size: every row runs, results are saved per
run, a rerun skips them, and the table and figure are written; its rows and the recipe search's decision
rule (studylib)."""

import json
from pathlib import Path

import pytest
import study_rewards as study  # benchmarks/ is on sys.path (conftest.py)
import studylib

from open_liv.quickstart import DEFAULT_TASKS
from tests.conftest import requires_sim

# The smoke run's model input size (the study's --image-size; its default is tiny-rn's 112 px): a frame costs
# about a sixth to encode, and nothing this test checks depends on the size.
IMAGE_SIZE = ["--image-size", "32"]


@pytest.mark.slow
@requires_sim
def test_smoke_study_runs_every_row_and_resumes(tmp_path, reward_out, capsys):
    """Every row trained and scored (at 32 px model input, --image-size, on the session's copy of the smoke demos:
    conftest.py), results saved per run; a rerun skips them; --rescore and --rescore --retrain."""
    out = tmp_path / "study"
    flags = ["--smoke", "--out", str(reward_out), "--results", str(out), *IMAGE_SIZE]
    assert study.main(flags) == 0
    names = [r.name for r in studylib.rows(1, smoke=True)]
    saved = sorted(p.stem for p in out.glob("*__seed*.json"))
    assert saved == sorted(f"{n}__seed0" for n in names)
    liv = json.loads((out / "liv__seed0.json").read_text())
    untrained = json.loads((out / "untrained__seed0.json").read_text())
    assert liv["steps"] == 2 and untrained["steps"] == 0 and liv["curves"]
    assert set(liv["sets"]) == {"validation", "mt1"}  # the extra held-out sets, scored as the run finishes
    assert liv["sets"]["validation"]["voc_text"] is not None
    assert set(liv["sets"]["validation"]["success_auc_by_failure_kind"]) <= {"random", "other-expert"}
    assert liv["curves"] != untrained["curves"]  # two steps from the same initialisation moved the values
    runs = reward_out / "runs"  # finished runs keep final/ only, not their ~240 MB checkpoints
    assert (runs / "liv__seed0" / "final" / "model.safetensors").is_file()
    assert not list(runs.glob("*/checkpoints/*.pt"))
    table = (out / "study.md").read_text()
    assert "CLIP (InfoNCE only)" in table and "VIP-I only" in table and "TCN+CLIP, tcn_alpha 0.1" in table
    assert (out / "study_curves.png").stat().st_size > 1000
    capsys.readouterr()
    before = {p: p.stat().st_mtime_ns for p in out.glob("*__seed*.json")}
    assert study.main(flags) == 0  # everything finished: nothing rerun
    assert "== " not in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in out.glob("*__seed*.json")} == before
    assert "Held-out set `validation`" in table and "Held-out set `mt1`" in table
    for name in ("liv", "clip"):  # results saved before the extra sets existed
        path = out / f"{name}__seed0.json"
        path.write_text(json.dumps({k: v for k, v in json.loads(path.read_text()).items() if k != "sets"}))
    import shutil

    shutil.rmtree(runs / "clip__seed0")  # ... one of them with its model gone
    assert study.main([*flags, "--rescore"]) == 0
    printed = capsys.readouterr().out
    assert "rescored 1 results; 1 have no model left" in printed and "clip__seed0" in printed
    assert json.loads((out / "liv__seed0.json").read_text())["sets"] == liv["sets"]  # the same model, the same scores
    assert study.main([*flags, "--rescore", "--retrain"]) == 0  # clip's run trains again, from the same seed
    clip = json.loads((out / "clip__seed0.json").read_text())
    assert clip["retrained_voc_text"] == pytest.approx(clip["voc_text"], abs=1e-6)  # training is deterministic
    assert set(clip["sets"]) == {"validation", "mt1"}
    with pytest.raises(SystemExit):  # other settings in the same folder are refused
        study.main([*flags, "--arch", "tiny-vit"])


def test_rows_cover_the_papers_comparison():
    rows = {r.name: r for r in studylib.rows(3)}
    assert rows["liv"].seeds == rows["clip"].seeds == rows["best"].seeds == rows["tcn-0.1"].seeds == 3
    assert rows["clip"].overrides["objective"] == "clip" and rows["vip"].overrides["objective"] == "vip"
    assert {rows["tcn-0.1"].overrides["tcn_alpha"], rows["tcn-0.5"].overrides["tcn_alpha"]} == {0.1, 0.5}
    assert rows["liv-episode"].overrides["sampling"] == "episode" and rows["liv-mask"].overrides["mask_duplicate_texts"]
    temps = {rows[n].overrides.get("temperature", "none") for n in ("vipl-1", "best", "vipl-1-learnable")}
    assert temps == {"none", "fixed", "learnable"}
    search = [r for r in studylib.rows(3) if r.name.startswith(("s-", "l-"))]
    assert len(search) <= 8  # the budget of candidates
    assert rows["l-tcn0.3"].overrides == {"tcn_weight": 0.3}  # the LIV row's objective, not cpu-small's
    cpu_small = {k: v for k, v in studylib.CPU_SMALL.items() if k != "num_negatives"}  # s-neg7 changes that one
    assert all(r.overrides.items() >= cpu_small.items() for r in search if r.name.startswith("s-"))
    capped = {r.name: r.seeds for r in studylib.rows(1)}
    assert capped["l-t0.1"] == 1
    assert {r.name: r.seeds for r in search}["l-t0.1"] == studylib.SEARCH_SEEDS["l-t0.1"] == 3


def test_ten_task_suite_and_a_data_folder_of_another_study(tmp_path, capsys):
    args = study.parse_args(["--suite", "ten"])
    assert len(args.tasks) == 10 and args.out == Path("runs/study-ten")
    assert args.results == studylib.RESULTS / "ten"
    assert study.parse_args([]).tasks == DEFAULT_TASKS
    with pytest.raises(SystemExit):
        study.parse_args(["--suite", "ten", "--tasks", "push"])
    assert "give --tasks or --suite" in capsys.readouterr().err
    # a six-task --out must not hand its demos to a ten-task study (the data has no settings of its own)
    work = tmp_path / "work"
    work.mkdir()
    (work / "settings.json").write_text(json.dumps({"tasks": DEFAULT_TASKS}))
    with pytest.raises(SystemExit):
        study.main(["--suite", "ten", "--out", str(work), "--results", str(tmp_path / "results")])
    err = capsys.readouterr().err
    assert f"{work} holds a study with other settings" in err and "pick another --out" in err


def _runs(row, vocs, goal=1.0, other=0.0, mt1=None):
    scores = [{"voc_text": v, "goal_accuracy": goal, "voc_other_text": other} for v in vocs]
    runs = [{"row": row, "seed": k, "sets": {"validation": v}} for k, v in enumerate(scores)]
    for run, v in zip(runs, mt1 or []):
        run["sets"]["mt1"] = {"voc_text": v}
    return runs


def test_decision_rule_ties_keep_liv_and_constraints_exclude():
    rows = studylib.rows(3)
    results = {"liv": _runs("liv", [0.69, 0.70, 0.71]),
               "best": _runs("best", [0.95, 0.96, 0.97], other=0.9),  # rises under any instruction: excluded
               "l-aug": _runs("l-aug", [0.70, 0.73, 0.76])}  # ahead by 0.03, above its std 0.024: a win
    text = studylib.decide(results, rows)
    assert "| no |" in text.splitlines()[7]  # cpu-small's row fails the other-words constraint
    assert "winner: LIV + metaworld augmentation" in text
    results["liv"] = _runs("liv", [0.69, 0.70, 0.71], mt1=[0.66, 0.67, 0.68])
    results["l-aug"] = _runs("l-aug", [0.70, 0.73, 0.76], mt1=[0.66, 0.68, 0.70])  # ahead on validation only
    assert "leads on validation but not on mt1 (text VOC 0.68 vs LIV's 0.67)" in studylib.decide(results, rows)
    results["l-aug"] = _runs("l-aug", [0.70, 0.73, 0.76], mt1=[0.72, 0.74, 0.76])  # ahead on both
    assert "winner: LIV + metaworld augmentation" in studylib.decide(results, rows)
    results["l-aug"] = _runs("l-aug", [0.66, 0.72, 0.78])  # mean 0.72, std 0.049: within the tie band
    assert "ties the LIV recipe: the tie keeps LIV" in studylib.decide(results, rows)
    results["l-aug"] = _runs("l-aug", [0.9, 0.9, 0.9], goal=0.9)  # goal accuracy below 0.97: excluded
    assert "winner: LIV" in studylib.decide(results, rows)
    results["l-aug"] = _runs("l-aug", [0.9])  # seed 0 alone, within reach of LIV's mean - std
    text = studylib.decide(results, rows)
    assert "winner: LIV" in text and "within-reach threshold 0.69" in text
    assert text.splitlines()[-3].endswith("| yes | yes |") and "final all the same" not in text
    assert "get seeds 1 and 2 before the decision is final" in text
    results["l-aug"] = _runs("l-aug", [0.70, 0.51])  # within reach at seed 0, then far below: no seed 2 can win
    assert "final all the same, since no text VOC" in studylib.decide(results, rows)
    results["l-aug"] = _runs("l-aug", [0.70, 0.51, 0.60])  # its third seed: nothing is pending
    results["l-lr3e-4"] = _runs("l-lr3e-4", [0.30])  # seed 0 alone, out of reach: needs no more seeds
    assert "every candidate within it has its 3 seeds, so the decision is final" in studylib.decide(results, rows)
    assert studylib._could_win([0.69, 0.75], {"mean": 0.70, "std": 0.01})  # a seed 2 of 0.9 would win
    other_words = {"liv__seed0/validation": {"voc_other_text": 0.5}}  # filled in for runs saved without it
    results["liv"][0]["sets"]["validation"].pop("voc_other_text")
    assert "| 0.50 |" not in studylib.decide(results, rows)
    assert "| 0.17 |" in studylib.decide(results, rows, other_words)


def test_an_interrupted_training_ends_the_study_with_how_to_continue(tmp_path, monkeypatch):
    import open_liv.training as training

    args = study.parse_args(["--smoke", "--out", str(tmp_path / "work"), "--results", str(tmp_path / "out")])
    run = tmp_path / "work" / "runs" / "liv__seed0"
    monkeypatch.setattr(training, "train", lambda config: training.TrainResult(run, 1, None, stopped_by="SIGINT"))
    rows = {r.name: r for r in studylib.rows(1, smoke=True)}
    with pytest.raises(SystemExit, match=f"interrupted at step 1: {run} is checkpointed; the same command"):
        studylib.train_row(rows["liv"], 0, tmp_path / "data", tmp_path / "work", args)
