"""benchmarks/study_rl.py: the pilot's rule on made-up results, and the study end to end at its --smoke
size (real MuJoCo, real SAC)."""

import json

import pytest
import study_rl as study  # benchmarks/ is on sys.path (conftest.py)

from tests.conftest import requires_sim


def _fake_runs(monkeypatch, first: dict, second: dict) -> list:
    calls = []

    def run_one(args, row, task, seed, budget):
        calls.append((task, budget))
        return {"final_success": (first if budget == args.budget else second)[task]}

    monkeypatch.setattr(study, "run_one", run_one)
    return calls


def test_the_candidates_are_tasks_of_the_table_and_each_control_goal_is_one_every_model_knows():
    from open_liv.tasks import DEFAULT_TASKS, get_task

    assert len(set(study.CANDIDATES)) == len(study.CANDIDATES) == 13 and study.CANDIDATES[0] == "drawer-close"
    known = {get_task(t).instruction for t in DEFAULT_TASKS}
    for task in study.CANDIDATES:
        assert get_task(task).name == task and study.OTHER_GOAL[task] in known
        assert study.OTHER_GOAL[task] != get_task(task).instruction
    assert study.reward_tasks(["drawer-close", "window-close"]) == [*DEFAULT_TASKS, "window-close"]


def test_the_pilot_takes_the_first_two_at_the_bar_else_twice_the_budget_closest_first(tmp_path, monkeypatch):
    monkeypatch.setattr(study, "CANDIDATES", ("drawer-close", "button-press", "faucet-close", "faucet-open",
                                              "door-open", "drawer-open"))  # the rule, on the first pilot's list
    first = {"drawer-close": 0.8, "button-press": 0.3, "faucet-close": 0.0, "faucet-open": 0.6, "door-open": 0.9,
             "drawer-open": 0.5}
    calls = _fake_runs(monkeypatch, first, {})
    fixed = study.pilot(study.parse_args(["--results", str(tmp_path / "a")]))
    assert fixed["tasks"] == ["drawer-close", "door-open"] and fixed["budget"] == 20_000
    assert [t for t, _ in calls] == ["drawer-close", "button-press", "faucet-close", "faucet-open", "door-open"]
    assert json.loads((tmp_path / "a" / "pilot.json").read_text())["tasks"] == fixed["tasks"]

    first["door-open"] = 0.2
    second = {"drawer-close": 0.7, "faucet-open": 0.9, "drawer-open": 0.8, "button-press": 1.0, "door-open": 1.0,
              "faucet-close": 1.0}
    calls = _fake_runs(monkeypatch, first, second)
    fixed = study.pilot(study.parse_args(["--results", str(tmp_path / "b")]))
    assert fixed["tasks"] == ["faucet-open", "drawer-open"] and fixed["budget"] == 40_000
    assert calls[6:] == [("drawer-close", 40_000), ("faucet-open", 40_000), ("drawer-open", 40_000)]  # closest first
    name = study.run_name(study.parse_args([]), "sparse", "faucet-open", 2, 40_000)
    assert name == "sparse__faucet-open__seed2__40000steps"

    _fake_runs(monkeypatch, first, dict.fromkeys(second, 0.1))
    with pytest.raises(SystemExit, match="fewer than two candidates reached 80% with oracle-dense in 40000 steps"):
        study.pilot(study.parse_args(["--results", str(tmp_path / "c")]))
    assert not (tmp_path / "c" / "pilot.json").exists()


@requires_sim
@pytest.mark.slow
def test_results_from_before_the_update_schedule_are_refused_naming_the_setting(tmp_path):
    """Runs before issue 52's fix ran 1 update per env step under updates_per_step 0.5: their folder's
    settings lack what SAC runs, so the study refuses to mix them with runs that do what it says."""
    args = study.parse_args(["--results", str(tmp_path)])
    old = {k: v for k, v in study.settings(args).items() if k != "updates_run_per_env_step"}
    (tmp_path / "settings.json").write_text(json.dumps(old))
    with pytest.raises(SystemExit, match=r"holds other settings: updates_run_per_env_step \(not recorded\) there, "
                                         r"0.5 now; give another --results"):
        study.main(["--results", str(tmp_path)])
    assert study.settings(study.parse_args(["--envs", "2"]))["updates_run_per_env_step"] == 0.5


def test_smoke_study_runs_the_main_rows_writes_the_table_from_its_files_and_resumes(tmp_path, reward_out, capsys):
    """--smoke --stages main: the pilot and the four main rows (one task, one seed, 40 env steps; the LIV reward
    model from the reward study's smoke row), study.md by the verdict rule; --table rewrites it from the saved
    results alone, and a rerun trains nothing. The extra rows' settings (image goal, another task's words)."""
    results = tmp_path / "results"
    flags = ["--smoke", "--out", str(tmp_path / "out"), "--reward-out", str(reward_out), "--results", str(results),
             "--image-size", "32", "--stages", "main"]
    assert study.main(flags) == 0
    names = sorted(p.stem for p in results.glob("*__seed*.json"))
    assert names == sorted(f"{row}__drawer-close__seed0" for row in study.MAIN_ROWS)
    liv = json.loads((results / "liv+sparse__drawer-close__seed0.json").read_text())
    assert liv["budget"] == 40 and liv["records"][-1]["step"] == 40
    assert liv["exploit"] is not None and len(liv["final_episodes"]) == 2  # a model row's episodes, kept
    table = (results / "study.md").read_text()
    for row in study.MAIN_ROWS:
        assert f"| {study.LABELS[row]} | " in table
    assert "Claims, by the verdict rule" in table and "(n 1)" in table
    assert "LIV + sparse beats the sparse success alone (FuRL's finding) (drawer-close)" in table
    assert (results / "success_drawer-close.png").stat().st_size > 1000
    (results / "study.md").unlink()
    assert study.main(["--table", "--smoke", "--results", str(results)]) == 0
    assert (results / "study.md").read_text() == table
    capsys.readouterr()
    before = {p: p.stat().st_mtime_ns for p in results.glob("*.json")}
    assert study.main(flags) == 0
    assert "== " not in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in results.glob("*.json")} == before
    args = study.parse_args(flags)
    image = study.run_config(args, "liv-image", "drawer-close", 0, 40)
    assert image.goal_image.is_file() and image.text is None and image.reward == "model"
    other = study.run_config(args, "liv-other-goal", "drawer-close", 0, 40)
    assert other.text == "open the drawer" and other.reward_model == image.reward_model
