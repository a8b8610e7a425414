"""benchmarks/study_compute.py at the reward study's --smoke size: step times, staged training (a later
stage continues the earlier run), results per stage, a rerun that skips them, the screen's decision
rule, the tables and the figure."""

import json

import pytest
import study_compute as study  # benchmarks/ is on sys.path (conftest.py)

from tests.conftest import requires_sim

# The smoke run's model input size (the study's --image-size; its default is tiny-rn's 112 px): a frame costs
# about a sixth to encode, and nothing this test checks depends on the size.
IMAGE_SIZE = ["--image-size", "32"]


@pytest.mark.slow
@requires_sim
def test_smoke_study_times_trains_in_stages_and_resumes(tmp_path, reward_out, capsys):
    """(The reward study's smoke demos: the session's copy, conftest.py.)"""
    flags = ["--smoke", "--reward-out", str(reward_out), "--out", str(tmp_path / "runs"),
             "--results", str(tmp_path / "results"), *IMAGE_SIZE]
    assert study.main([*flags, "--time", "--time-steps", "1", "--recipes", "liv"]) == 0
    timing = json.loads((tmp_path / "results" / "step_seconds.json").read_text())
    (times,) = timing.values()
    assert set(times) == {"liv"} and times["liv"] > 0
    assert study.main([*flags, "--recipes", "liv", "--steps", "1", "2"]) == 0
    saved = sorted(p.name for p in (tmp_path / "results").glob("*__seed0__*.json"))
    assert saved == ["liv__seed0__1.json", "liv__seed0__2.json"]
    two = json.loads((tmp_path / "results" / "liv__seed0__2.json").read_text())
    assert set(two["sets"]) == {"test", "validation", "mt1"} and two["steps"] == 2
    assert two["sets"]["validation"]["voc_image_per_task"]
    # the 2-step stage continued the 1-step run: its metrics log has one record per step, no restart
    log = (tmp_path / "runs" / "liv__seed0" / "metrics.jsonl").read_text().splitlines()
    steps = [json.loads(x)["step"] for x in log]
    assert steps == [1, 2]
    capsys.readouterr()
    before = {p: p.stat().st_mtime_ns for p in (tmp_path / "results").glob("*__seed*.json")}
    assert study.main([*flags, "--recipes", "liv", "--steps", "1", "2"]) == 0  # all saved: nothing trains
    out = capsys.readouterr().out
    assert "== " not in out and "| LIV (InfoNCE + VIP-I) | 2 | 1 |" in out
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "results").glob("*__seed*.json")} == before
    assert (tmp_path / "results" / "compute.png").stat().st_size > 1000
    # a wall-clock budget, as the quickstart trains: stopped by the minutes, not the step cap
    assert study.main([*flags, "--recipes", "liv", "--minutes", "0.05"]) == 0
    (budget,) = (tmp_path / "results").glob("liv__seed0__0.05min-*.json")
    run = json.loads(budget.read_text())
    assert 0 < run["steps"] < 600 and run["train_seconds"] >= 3 and set(run["sets"]) == {"test", "validation", "mt1"}
    assert "Budget runs (test split)" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        study.main([*flags, "--recipes", "liv", "--steps", "2", "1"])  # stages must increase
    with pytest.raises(SystemExit):
        study.main([*flags, "--recipes", "liv-80", "--screen"])  # no step time for it on this machine


def test_the_decision_rule_on_made_up_scores():
    timing = {"liv": 1.0, "liv-progress": 1.0, "liv-64": 0.5}

    def run(recipe, seed, steps, voc, other=-0.1, goal=1.0, auc=0.99):
        v = {"voc_text": voc, "voc_per_task": {"a": voc}, "goal_accuracy": goal, "voc_other_text": other,
             "success_auc": auc}
        return {"recipe": recipe, "seed": seed, "steps": steps, "sets": {"validation": v}, "screen": 600.0}

    liv = [run("liv", k, 600, v) for k, v in enumerate((0.66, 0.70, 0.74))]
    blind = [run("liv-64", 0, 1200, 0.95, other=0.5), run("liv-progress", 0, 600, 0.80)]
    leader, preset, lines = study.decide(blind, timing, liv)
    assert leader == "liv-progress" and preset == "liv"  # the blind one is not eligible; one seed decides nothing
    assert any("1 of 3 seeds" in x for x in lines)
    three = blind + [run("liv-progress", 1, 600, 0.82), run("liv-progress", 2, 600, 0.84)]
    leader, preset, lines = study.decide(three, timing, liv)
    assert preset == "liv-progress"  # 0.82 +- 0.02 against LIV's 0.70 +- 0.04: ahead by the verdict rule
    close = blind + [run("liv-progress", 1, 600, 0.60), run("liv-progress", 2, 600, 0.70)]
    assert study.decide(close, timing, liv)[1] == "liv"  # 0.70 +- 0.10: a tie keeps LIV
    # ... unless its step is at most 2/3 of LIV's on the AVX2 path (the amendment)
    assert study.decide(close, timing, liv, avx2={"liv": 2.0, "liv-progress": 1.0})[1] == "liv-progress"
    assert study.decide(close, timing, liv, avx2={"liv": 2.0, "liv-progress": 1.5})[1] == "liv"
    failing = blind + [run("liv-progress", 1, 600, 0.82, goal=0.9), run("liv-progress", 2, 600, 0.84, goal=0.9)]
    assert study.decide(failing, timing, liv)[1] == "liv"  # its mean goal accuracy 0.93 < 0.97
