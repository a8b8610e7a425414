"""Bad inputs to the commands that reach a suite (issue #49): the suite word beside --suite, the camera flag
named, bounded counts, the kitchen's import notice, bc eval's bar and ties, the quickstart's budgeted bar."""

import sys
import types

import pytest

from open_liv.cli import main

from .conftest import requires_sim
from .test_messages import bc_run, fake_rollouts  # noqa: F401  (the fixtures: a 2-checkpoint policy, fake rollouts)


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    return err


@pytest.mark.parametrize("flags", [["--suite", "kitchen"], ["--suite=kitchen"]])
def test_a_suite_word_and_another_suite_flag_are_refused_naming_both(tmp_path, capsys, flags):
    out = tmp_path / "d"
    # (--episodes 0 --failures 0: a run that got past the refusal would write nothing either)
    assert main(["demos", "metaworld", *flags, "--tasks", "microwave", "--episodes", "0", "--failures", "0",
                 "--out", str(out)]) == 1
    err = _one_line(capsys)
    assert "`liv demos metaworld` names the metaworld suite and --suite kitchen another" in err, err
    assert not out.exists()


def test_a_suite_word_and_the_same_suite_flag_agree():
    from open_liv.cli import _suite_word

    assert _suite_word(["demos", "kitchen", "--suite", "kitchen"]) == ["demos", "--suite", "kitchen", "--suite",
                                                                        "kitchen"]
    assert _suite_word(["demos", "kitchen", "--tasks", "microwave"])[:3] == ["demos", "--suite", "kitchen"]


@requires_sim
@pytest.mark.parametrize("command", [
    ["demos", "--suite", "kitchen"],
    ["plan", "--suite", "kitchen", "--task", "microwave", "--reward", "oracle"],
    ["rl", "train", "--suite", "kitchen", "--task", "microwave", "--reward", "sparse"],
])
def test_an_unknown_camera_names_the_camera_flag_the_suite_and_its_cameras(tmp_path, capsys, command):
    out = tmp_path / "o"
    assert main([*command, "--camera", "corner", "--out", str(out)]) == 1
    err = _one_line(capsys)
    assert "liv: error: --camera: unknown camera 'corner'; FrankaKitchen cameras: default, left, right" in err, err
    assert "--suite" not in err and not out.exists()


@requires_sim
def test_bc_eval_names_the_runs_camera_when_the_suite_lacks_it(tmp_path, monkeypatch):
    from open_liv.policy import evaluate_run, rollouts

    run = tmp_path / "run"
    run.mkdir()
    meta = {"suite": "metaworld", "action_dim": 4, "camera": "top", "layout": {"tasks": []}}
    monkeypatch.setattr(rollouts, "load_policy", lambda run, checkpoint=None: (None, meta, 10))
    with pytest.raises(ValueError, match=r"trained on frames of the camera 'top', which MetaWorld does not have "
                                         r"\(its cameras: .*corner"):
        evaluate_run(run, progress=False)


@requires_sim
@pytest.mark.parametrize("flags, message", [
    (["--episodes", "0", "--failures", "1000000000000"], "--failures must be <= 1000 (per task in one run); "
                                                         "got 1000000000000"),
    (["--episodes", "1001"], "--episodes must be <= 1000"),
    (["--max-steps", "81"], "--max-steps must be <= 80 (the kitchen suite's episode limit); got 81"),
    (["--failures", "1", "--failure-steps", "500"], "--failure-steps must be <= 80"),
    (["--size", "100000"], "--size must be <= 1024 (pixels)"),
])
def test_demo_counts_are_bounded_before_anything_is_written(tmp_path, capsys, flags, message):
    out = tmp_path / "d"
    assert main(["demos", "--suite", "kitchen", "--tasks", "microwave", *flags, "--out", str(out)]) == 1
    assert message in _one_line(capsys)
    assert not out.exists()


@requires_sim
def test_plan_episodes_are_bounded_naming_the_flag(tmp_path, capsys):
    out = tmp_path / "p"
    assert main(["plan", "--task", "drawer-close", "--reward", "oracle", "--episodes", "1000000000000", "--out",
                 str(out)]) == 1
    assert "--episodes must be <= 1000 (per run); got 1000000000000" in _one_line(capsys)
    assert not out.exists()


@requires_sim
@pytest.mark.parametrize("changes, message", [
    ({"heldout_failures": 1_000_000_000_000}, "heldout_failures must be <= 1000"),
    ({"heldout_failures": -1}, "heldout_failures must be >= 0"),
    ({"episodes": 5000}, "episodes must be <= 1000"),
    ({"size": 33}, "size must be even"),
    ({"seed": 10**9}, "seed 1000000000: placement seed"),
])
def test_the_quickstarts_demo_settings_are_checked_before_its_folder_is_claimed(tmp_path, changes, message):
    from open_liv.jobs import SettingError
    from open_liv.quickstart import QuickstartConfig

    config = QuickstartConfig(out=tmp_path / "q", suite="kitchen", tasks=["microwave"], **changes)
    with pytest.raises(SettingError, match=message):
        config.validate()  # (run_quickstart validates before the claim)
    assert not (tmp_path / "q").exists()


def test_the_kitchen_import_drops_gymnasium_robotics_adroit_notice_and_nothing_else(monkeypatch, capsys):
    pytest.importorskip("farama_notifications")
    from farama_notifications import notifications

    from open_liv.envs import kitchen

    notices = list(notifications.get("gymnasium_robotics", {}).values())
    if not notices:
        pytest.skip("this farama_notifications has no gymnasium_robotics notice")
    module = types.SimpleNamespace()

    def noisy_import(name):
        print(notices[0], file=sys.stderr)
        print("something else the import said", file=sys.stderr)
        return module

    monkeypatch.delitem(sys.modules, "gymnasium_robotics.envs.franka_kitchen.kitchen_env", raising=False)
    monkeypatch.setattr(kitchen.importlib, "import_module", noisy_import)
    assert kitchen._kitchen_module() is module
    err = capsys.readouterr().err
    assert "AdroitHand" not in err and err == "something else the import said\n", err


def test_bc_eval_ties_pick_the_latest_checkpoint_and_say_so():
    from open_liv.cli.learners import best_line
    from open_liv.policy.rollouts import best_checkpoint

    assert best_checkpoint({10: 0.5, 20: 0.5, 30: 0.25}) == (20, [10])
    assert best_checkpoint({10: 0.1 + 0.2, 20: 0.3}) == (20, [10])  # equal counts, rounded means
    assert best_checkpoint({10: 0.75, 20: 0.5}) == (10, [])
    summary = {"best": 20, "best_tied_with": [10], "best_mean_success": 0.5, "checkpoints": {"10": {}, "20": {}},
               "last": 20, "last_mean_success": 0.5, "h264_cosine": None}
    line = best_line(summary)
    assert "best step 20 (50%; the best of 2 evaluated checkpoints, an optimistic pick; tied with step 10, and " \
           "of tied checkpoints the latest is picked), last step 20 (50%)" == line, line
    assert "tied" not in best_line({**summary, "best_tied_with": []})


@requires_sim
@pytest.mark.usefixtures("fake_rollouts")
def test_bc_eval_bar_names_the_task_and_checkpoint_rolling_out(request, monkeypatch):
    import tqdm.auto

    from open_liv.policy import evaluate_run
    from open_liv.policy.rollouts import rollout_label

    assert rollout_label("button-press", 2000, 0, 2) == "bc eval button-press at step 2000 (checkpoint 1/2)"
    run = request.getfixturevalue("bc_run")  # (trained before tqdm is replaced)
    shown = []  # (description, text beside it) at each update

    class Bar:  # tqdm's methods the evaluation calls
        def __init__(self, *args, desc=None, **kwargs):
            self.desc, self.postfix = desc, ""

        def set_description(self, desc=None, refresh=True):
            self.desc = desc

        def set_postfix_str(self, s="", refresh=True):
            self.postfix = s

        def update(self, n=1):
            shown.append((self.desc, self.postfix))

        def close(self):
            pass

    monkeypatch.setattr(tqdm.auto, "tqdm", Bar)
    evaluate_run(run, episodes_per_task=2, workers=1, videos=0,
                 tasks=["button-press", "drawer-open"])
    # the run's 2 checkpoints (steps 1 and 2) on each task: the bar never shows one checkpoint's numbers
    # under the other's name
    assert shown == [(rollout_label(task, step, k, 2), f"done: {task} at step {step}, {wins}/2; step {step}: "
                      f"{mean} over {n}/2 tasks")
                     for task, wins, n, mean in [("button-press", 1, 1, "50%"), ("drawer-open", 2, 2, "75%")]
                     for k, step in enumerate([1, 2])], shown


def test_the_training_bar_ends_where_the_time_budget_does():
    from open_liv.training.loop import budgeted_total

    assert budgeted_total(600, 10, 0, 10.0, None) == 600  # no budget: the steps
    assert budgeted_total(600, 10, 0, 10.0, 120.0) == 120  # 1 step/s, 110 s left: 110 more
    assert budgeted_total(600, 10, 0, 10.0, 6000.0) == 600  # the steps end first
    assert budgeted_total(600, 110, 100, 20.0, 50.0) == 125  # resumed at 100: 0.5 step/s, 30 s left
    assert budgeted_total(600, 50, 0, 70.0, 60.0) == 50  # the budget is spent: the bar ends here
    assert budgeted_total(600, 0, 0, 0.0, 60.0) == 600  # no rate yet
