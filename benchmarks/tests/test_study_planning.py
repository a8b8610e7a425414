"""benchmarks/study_planning.py end to end at its --smoke size (real MuJoCo)."""

import json
import shutil

import pytest
import study_planning as study  # benchmarks/ is on sys.path (conftest.py)

from tests.conftest import requires_sim

pytestmark = requires_sim

# The smoke run's model input size (the study's --image-size; its default is tiny-rn's 112 px): a frame costs
# about a sixth to encode, and nothing this test checks depends on the size.
IMAGE_SIZE = ["--image-size", "32"]


@pytest.mark.slow
def test_planning_study_smoke_runs_every_stage_and_resumes(tmp_path, reward_out, capsys):
    """benchmarks/study_planning.py at its --smoke size: k chosen by the rule, every stage's cells saved,
    the tables written, and a rerun plans nothing again. (The reward study's smoke demos: the session's copy,
    conftest.py.)"""
    results = tmp_path / "results"
    flags = ["--smoke", "--out", str(tmp_path / "out"), "--reward-out", str(reward_out),
             "--results", str(results), *IMAGE_SIZE]
    assert study.main(flags) == 0
    k = json.loads((results / "k" / "button-press.json").read_text())
    assert k["k"] == 5 and {"random", "oracle"} <= set(k["tried"][0])
    cells = sorted(p.stem for p in (results / "cells").glob("*.json"))
    assert cells == sorted(f"button-press__{r}__{s}" for r, s in [
        ("oracle", "cem1"), ("cpu-small-vipl", "cem1"), ("untrained", "cem1"), ("cpu-small-vipl", "cem1-othergoal"),
        ("untrained", "cem1-othergoal"), ("oracle", "cem3"), ("cpu-small-vipl", "cem3"), ("untrained", "cem3"),
        ("oracle", "mppi"), ("cpu-small-vipl", "mppi")])
    other = json.loads((results / "cells" / "button-press__cpu-small-vipl__cem1-othergoal.json").read_text())
    assert other["text"] == "turn the faucet on"  # the next task's instruction, not the task's own
    table = (results / "study.md").read_text()
    assert "Random-goal control" in table and "| oracle (MetaWorld's shaped reward of the final state) |" in table
    # the search's ceiling (every candidate's success) in the oracle's cells, and k chosen on unevaluated placements
    oracle = json.loads((results / "cells" / "button-press__oracle__cem1.json").read_text())
    assert 0.0 <= oracle["candidate_success_rate"] <= 1.0 and oracle["candidate_success_rate"] >= oracle["success_rate"]
    heldout = json.loads((results / "k-seed1" / "button-press.json").read_text())
    assert heldout["study"]["seed"] == 1 and heldout["tried"]
    assert "search ceiling: some candidate reaches success" in table and "k chosen again by the same rule" in table
    assert "Claims by the verdict rule" in table
    gain = json.loads((results / "cells" / "button-press__untrained__cem3.json").read_text())["value_gain"]
    assert gain["solved"]["episodes"] + gain["failed"]["episodes"] == 1  # saved with the cell, not read from --out
    shutil.rmtree(tmp_path / "out" / "cells")
    assert study.main(["--table", "--smoke", "--results", str(results)]) == 0
    assert "| untrained | " in (results / "study.md").read_text().split("Value gain")[1]
    capsys.readouterr()
    before = {p: p.stat().st_mtime_ns for p in results.rglob("*.json")}
    assert study.main(flags) == 0
    assert "== " not in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in results.rglob("*.json")} == before
    # a cell saved before candidates were recorded: the ceiling stage plans it again and checks it reproduces
    path = results / "cells" / "button-press__oracle__cem1.json"
    old = json.loads(path.read_text())
    rate = old.pop("candidate_success_rate")
    path.write_text(json.dumps(old))
    assert study.main([*flags, "--stages", "ceiling"]) == 0
    again = json.loads(path.read_text())
    assert again["candidate_success_rate"] == rate and again["ceiling_replan"]["reproduces"] is True
    assert "1 of 1 re-planned cells reproduce the saved successes exactly" in (results / "study.md").read_text()
