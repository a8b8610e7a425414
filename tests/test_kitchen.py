"""The suite interface and FrankaKitchen: the registry (a third suite in one module), the kitchen's env
(placements, cameras, success, state save/restore), its experts, `liv demos --suite kitchen`, and the
refusals that name suites, tasks and cameras."""

import numpy as np
import pytest

from open_liv.cli import main
from open_liv.data import open_dataset
from open_liv.envs.suite import SUITES, check_same_suite, get_suite, register_suite, suite_task
from open_liv.tasks import KITCHEN_PAPER_TASKS, KITCHEN_TASKS, get_task

from .conftest import requires_sim

pytestmark = [pytest.mark.slow, requires_sim]


@pytest.fixture
def tiny_suite():
    register_suite("tiny", "tests.tiny_suite:SUITE")
    yield get_suite("tiny")
    SUITES.pop("tiny", None)
    from open_liv.envs import suite

    suite._LOADED.pop("tiny", None)


def test_a_third_suite_is_one_module_and_one_registry_line(tiny_suite, tmp_path):
    from open_liv.envs.demos import DemoConfig, generate

    assert tiny_suite.title == "Tiny" and suite_task("push-right", "tiny").instruction == "push the dot to the right"
    summary = generate(DemoConfig(out=tmp_path / "d", suite="tiny", episodes=2, failures=1, size=16), progress=False)
    assert summary.expert == {"push-right": [True, True]}
    ds = open_dataset(tmp_path / "d")
    assert ds.camera == "observation.images.front" and ds.render_info["render.suite"] == "tiny"
    assert [e.kind for e in ds.episodes] == ["expert", "expert", "random"]
    assert ds.episodes[0].fields["action"].shape[1] == 2 and ds.episodes[0].fields["state"].shape[1] == 1
    with pytest.raises(ValueError, match="unknown suite 'nope'; suites: metaworld, kitchen, tiny"):
        get_suite("nope")


def test_kitchen_tasks_map_the_papers_five():
    assert KITCHEN_PAPER_TASKS == ["microwave", "slide-cabinet", "hinge-cabinet", "bottom-burner", "light-switch"]
    paper = {t.paper: t.instruction for t in KITCHEN_TASKS.values() if t.paper}
    assert paper == {"kitchen_micro_open-v3": "open microwave", "kitchen_sdoor_open-v3": "slide cabinet",
                     "kitchen_ldoor_open-v3": "open left door", "kitchen_knob1_on-v3": "turn on stove",
                     "kitchen_light_on-v3": "switch on light"}
    assert len(KITCHEN_TASKS) == 7 and all(t.paraphrases and t.suite == "kitchen" for t in KITCHEN_TASKS.values())
    assert get_task("bottom burner", "kitchen").name == "bottom-burner"  # gymnasium-robotics' own name too


def test_a_task_of_the_other_suite_names_the_suites_tasks_and_the_right_suite():
    with pytest.raises(ValueError, match=r"unknown kitchen suite task 'drawer-open' \('drawer-open' is a task of "
                                         r"the metaworld suite: pass --suite metaworld\); known: microwave, "):
        get_task("drawer-open", "kitchen")
    with pytest.raises(ValueError, match=r"unknown MetaWorld task 'microwave' .*--suite kitchen\); known: drawer"):
        get_task("microwave")


def test_kitchen_placements_are_seeded_and_differ_and_the_views_render():
    suite = get_suite("kitchen")
    assert suite.cameras == ("default", "left", "right")
    frames = {}
    for camera in suite.cameras:
        env = suite.env("microwave", size=32, camera=camera)
        env.reset(seed=3)
        frames[camera] = env.render()
        assert frames[camera].shape == (32, 32, 3) and frames[camera].std() > 10
        env.close()
    assert not np.array_equal(frames["default"], frames["left"]) and not np.array_equal(frames["left"], frames["right"])
    env = suite.env("microwave", size=32)
    a = env.reset(seed=3)[0], env.shift.copy(), env.render()
    b = env.reset(seed=3)[0], env.shift.copy(), env.render()
    c = env.reset(seed=4)[0], env.shift.copy(), env.render()
    env.close()
    assert np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])
    assert not np.array_equal(a[1], c[1]) and not np.allclose(a[0][:7], c[0][:7], atol=1e-3)  # kitchen and arm move


def test_kitchen_success_is_gymnasium_robotics_rule_and_the_reward_is_shaped():
    env = get_suite("kitchen").env("light-switch", size=16)
    obs, info = env.reset(seed=0)
    assert info["success"] is False and env.task_distance() == pytest.approx(0.692, abs=0.01)
    data = env.env.data
    data.qpos[17:19] = [-0.69, -0.05]  # the switch's joints at gymnasium-robotics' goal for the task
    _, reward, _, _, info = env.step(np.zeros(9))
    assert info["success"] is True and -0.3 < reward <= 0.0
    env.close()


def test_random_actions_move_the_arm_but_the_reward_stays_until_the_task_joint_moves():
    """Why a kitchen RL run's early episodes all return the same (issue 52): the shaped reward has no
    reaching term, and random actions, which do move the arm, leave the slide cabinet's door in place."""
    env = get_suite("kitchen").env("slide-cabinet", size=16)
    returns = []
    for seed in range(2):
        env.reset(seed=seed)
        arm = env.env.data.qpos[:7].copy()
        rng = np.random.default_rng(seed)
        rewards = [env.step(rng.uniform(-1, 1, 9))[1] for _ in range(40)]
        assert np.abs(env.env.data.qpos[:7] - arm).max() > 0.2  # the actions are applied
        assert max(rewards) - min(rewards) < 1e-3  # the door only settles (0.2 mm): about one reward per step
        returns.append(sum(rewards))
    assert returns[0] == pytest.approx(returns[1], abs=1e-9)
    env.close()


def test_kitchen_state_restore_repeats_steps_bit_for_bit():
    env = get_suite("kitchen").env("microwave", size=16)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(3):
        env.step(rng.uniform(-1, 1, 9))
    state = env.get_state()
    actions = rng.uniform(-1, 1, (4, 9))
    first = [env.step(a)[0] for a in actions]
    env.set_state(state)
    second = [env.step(a)[0] for a in actions]
    assert all(np.array_equal(x, y) for x, y in zip(first, second))
    env.reset(seed=2)
    with pytest.raises(ValueError, match="another episode"):
        env.set_state(state)
    env.close()


@pytest.mark.parametrize("task", ["light-switch", "kettle"])
def test_the_kitchen_expert_succeeds_where_random_actions_do_not(task):
    from open_liv.envs.placements import expert_check_seeds

    suite = get_suite("kitchen")
    env = suite.env(task, size=16)
    for seed in expert_check_seeds(task, 2):
        env.reset(seed=seed)
        policy = suite.expert(env)
        for _ in range(env.max_path_length):
            obs, _, _, truncated, info = env.step(policy.get_action(None))
            if info["success"]:
                break
        assert info["success"], f"the {task} expert failed from placement {seed}"
    env.close()


def test_liv_demos_suite_kitchen_writes_a_lerobot_dataset(tmp_path, capsys):
    out = tmp_path / "k"
    assert main(["demos", "--suite", "kitchen", "--tasks", "light-switch", "--episodes", "1", "--failures", "1",
                 "--size", "32", "--workers", "1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "light-switch" in printed and "100%" in printed
    ds = open_dataset(out)
    assert ds.format == "lerobot-v3.0" and ds.camera == "observation.images.default" and ds.problems == []
    assert ds.render_info["render.suite"] == "kitchen" and "render.goal_marker" not in ds.render_info
    assert [e.text for e in ds.episodes] == ["switch on light"] * 2 and [e.success for e in ds.episodes] == [True,
                                                                                                            False]
    expert = ds.episodes[0]
    assert expert.fields["state"].shape == (expert.length, 18) and expert.fields["action"].shape == (expert.length, 9)
    import json

    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["fps"] == 12 and info["robot_type"] == "franka"
    # `liv demos kitchen` is the same command
    assert main(["demos", "kitchen", "--tasks", "light-switch", "--episodes", "1", "--size", "32", "--workers", "1",
                 "--out", str(tmp_path / "k2")]) == 0


@pytest.mark.parametrize("flags, message", [
    (["--suite", "kitchen", "--hide-goal-marker"],
     "--suite: --hide-goal-marker does not apply to the kitchen suite (it is a metaworld option)"),
    (["--suite", "kitchen", "--placements", "mt1"], "--placements mt1 does not apply to the kitchen suite"),
    (["--suite", "kitchen", "--camera", "corner"],
     "unknown camera 'corner'; FrankaKitchen cameras: default, left, right"),
    (["--suite", "kitchen", "--tasks", "drawer-open"], "'drawer-open' is a task of the metaworld suite"),
    (["--suite", "nope"], "--suite unknown suite 'nope'; suites: metaworld, kitchen"),
])
def test_demos_refuse_what_the_suite_lacks_in_one_line(tmp_path, capsys, flags, message):
    assert main(["demos", "--out", str(tmp_path / "d"), *flags]) == 1
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "d").exists()


def test_plan_and_rl_refuse_what_the_suite_lacks(tmp_path, capsys):
    assert main(["plan", "--suite", "kitchen", "--task", "microwave", "--out", str(tmp_path / "p"), "--reward",
                 "oracle", "--hide-goal-marker"]) == 1
    assert "--hide-goal-marker does not apply to the kitchen suite" in capsys.readouterr().err
    assert main(["plan", "--suite", "kitchen", "--task", "drawer-open", "--out", str(tmp_path / "p"), "--reward",
                 "oracle"]) == 1
    assert "is a task of the metaworld suite" in capsys.readouterr().err
    assert main(["rl", "train", "--suite", "kitchen", "--task", "microwave", "--reward", "sparse", "--camera",
                 "corner", "--out", str(tmp_path / "r")]) == 1
    assert "unknown camera 'corner'; FrankaKitchen cameras" in capsys.readouterr().err


def test_something_made_in_one_suite_is_refused_in_the_other_with_both_names():
    with pytest.raises(ValueError, match="was made in the kitchen suite, not the metaworld suite: evaluate it with "
                                         "--suite kitchen"):
        check_same_suite("metaworld", "kitchen", "the policy")
    check_same_suite("kitchen", "kitchen", "the policy")
    check_same_suite("kitchen", None, "an old policy")  # not recorded: nothing to compare


def test_bc_eval_refuses_a_kitchen_policy_in_metaworld(tmp_path, capsys):
    import json

    run = tmp_path / "run"
    run.mkdir()
    (run / "policy.json").write_text(json.dumps({"suite": "kitchen", "action_dim": 9, "layout": {"tasks": []},
                                                 "config": {}}))
    from open_liv.policy import evaluate_run

    with pytest.raises(ValueError, match="made in the kitchen suite, not the metaworld suite"):
        evaluate_run(run, suite="metaworld", progress=False)
