"""Unclear messages (issue 39): each bad input is refused before any work with one line that names the
input and the fix, or is done and said. Every test here failed on the code before the fix."""

import dataclasses
import errno
import json
import logging
import math
import re
import typing

import numpy as np
import pytest
import torch

from open_liv.cli import main
from open_liv.jobs import SettingError
from open_liv.training import TrainConfig

from .conftest import requires_sim
from .factories import video_frames, write_lerobot_v3

TASKS = ["open drawer", "close drawer", "push button"]


def _err(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def _flat(text: str) -> str:
    """--help text without tyro's box drawing, one space between words."""
    return " ".join(re.sub(r"[│╭╮╰╯─]", " ", text).split())


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("messages") / "data"
    write_lerobot_v3(root, [12, 14, 10], TASKS)
    return root


def train_config(dataset, out, **kw):
    base = dict(data=dataset, out=out, arch="tiny-rn", batch_size=2, steps=2, precision="fp32", sampling="subclip",
                progress=False)
    return TrainConfig(**{**base, **kw})


def train_flags(dataset, out):
    return ["train", "--data", str(dataset), "--out", str(out), "--steps", "2", "--batch-size", "2",
            "--precision", "fp32", "--no-progress"]


# --- 1. --vip-pairs longer than the episodes ----------------------------------------------------------

def test_vip_pairs_longer_than_the_episodes_names_the_shortest_and_the_fix(dataset, tmp_path, capsys, monkeypatch):
    from open_liv.training import loop

    def no_model(*args, **kwargs):
        raise AssertionError("the model was built before the episodes were checked")

    monkeypatch.setattr(loop, "build_model", no_model)
    with pytest.raises(SettingError) as info:
        loop.train(train_config(dataset, tmp_path / "run", vip_pairs=500))
    message = str(info.value)
    assert "vip_pairs 500 needs sub-clips of at least 502 frames" in message
    assert "the shortest, episode 2" in message and "has 10 frames" in message
    assert "lower vip_pairs to at most 8" in message and "broken" not in message and "skip" not in message
    assert not (tmp_path / "run" / "checkpoints").exists()
    assert main([*train_flags(dataset, tmp_path / "cli"), "--vip-pairs", "500", "--sampling", "episode"]) == 1
    err = _err(capsys)
    assert "--vip-pairs 500 needs episodes of at least 501 frames" in err and str(dataset) in err
    assert "lower --vip-pairs to at most 9" in err and "--skip-bad" not in err and "broken" not in err


def test_vip_pairs_that_fit_some_episodes_says_so_and_skip_bad_skips_the_short_ones(dataset, tmp_path, caplog):
    from open_liv.training import train

    with pytest.raises(SettingError, match=r"1 of 3 episodes are shorter.*lower vip_pairs to at most 8 .*or skip "
                                           r"the shorter ones with skip_bad"):
        train(train_config(dataset, tmp_path / "a", vip_pairs=10))
    with caplog.at_level(logging.WARNING, logger="open_liv"):
        result = train(train_config(dataset, tmp_path / "b", vip_pairs=10, skip_bad=True, steps=1))
    assert result.step == 1
    assert any("too short for 10 transitions per sample" in r.getMessage() for r in caplog.records)


# --- 2, 3, 4. training numbers out of range -----------------------------------------------------------

def _float_settings() -> list[str]:
    hints = typing.get_type_hints(TrainConfig)
    return [f.name for f in dataclasses.fields(TrainConfig) if hints[f.name] in (float, typing.Optional[float])]


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_every_float_setting_must_be_finite(dataset, tmp_path, value):
    names = _float_settings()
    assert {"progress_weight", "lr", "gamma", "minutes", "clip_weight", "progress_temperature"} <= set(names)
    for name in names:
        with pytest.raises(SettingError, match=f"^{name} must be a finite number; got {value}$"):
            train_config(dataset, tmp_path, **{name: value}).validate()


def test_progress_weight_nan_is_refused_by_its_flag_not_blamed_on_lr(dataset, tmp_path, capsys):
    for value in ("nan", "inf"):
        assert main([*train_flags(dataset, tmp_path / "r"), "--progress-weight", value]) == 1
        err = _err(capsys)
        assert f"--progress-weight must be a finite number; got {value}" in err and "--lr" not in err
    assert not (tmp_path / "r" / "checkpoints").exists()


@pytest.mark.parametrize("change, message", [
    (dict(lr=0.0), "^lr must be > 0; got 0.0$"),
    (dict(lr=-1e-4), "^lr must be > 0; got -0.0001$"),
    (dict(weight_decay=-1.0), "^weight_decay must be >= 0; got -1.0$"),
    (dict(clip_weight=-1.0), "^clip_weight must be >= 0; got -1.0$"),
    (dict(text_alpha=1.5), r"^text_alpha must lie in \[0, 1\]; got 1.5$"),
    (dict(tcn_alpha=-0.5, objective="tcn+clip"), r"^tcn_alpha must lie in \[0, 1\]; got -0.5$"),
    (dict(progress_weight=1.0, progress_temperature=0.0), "^progress_temperature must be > 0; got 0.0$"),
    (dict(temperature="fixed", temperature_value=0.0), "^temperature_value must be > 0; got 0.0$"),
    (dict(image_size=10000), r"^image_size must be at most 1024 \(got 10000\)"),
    (dict(image_size=16), "^image_size must be a multiple of 16 and at least 32; got 16$"),
    (dict(image_size=70), "^image_size must be a multiple of 16 and at least 32; got 70$"),
])
def test_training_numbers_out_of_range_are_refused_under_their_own_name(dataset, tmp_path, change, message):
    with pytest.raises(SettingError, match=message):
        train_config(dataset, tmp_path, **change).validate()


def test_progress_temperature_zero_and_a_huge_image_size_are_refused_before_any_step(dataset, tmp_path, capsys):
    assert main([*train_flags(dataset, tmp_path / "r"), "--progress-weight", "1", "--progress-temperature", "0"]) == 1
    assert "--progress-temperature must be > 0; got 0.0" in _err(capsys)
    assert main([*train_flags(dataset, tmp_path / "r"), "--image-size", "10000"]) == 1
    err = _err(capsys)
    assert "--image-size must be at most 1024 (got 10000)" in err
    assert not (tmp_path / "r" / "checkpoints").exists() and not (tmp_path / "r" / "config.json").exists()


def test_valid_settings_still_validate(dataset, tmp_path):
    from open_liv.training.config import PRESETS

    for preset in PRESETS.values():
        dataclasses.replace(preset, data=dataset).validate()
    train_config(dataset, tmp_path, image_size=64, progress_weight=0.5, minutes=1.0, clip_weight=0.0).validate()


# --- 5. non-finite demo values ------------------------------------------------------------------------

def _demos(root, *, action=None, state=None):
    """Three episodes of MetaWorld-sized actions (4) and states (4); `action`/`state`: (episode, frame,
    column, value) to plant."""
    from open_liv.data.writer import LeRobotWriter

    writer = LeRobotWriter(root, fps=10, camera="observation.images.corner", state_dim=4, action_dim=4)
    for k, n in enumerate([8, 9, 7]):
        actions = np.full((n, 4), 0.1 * k, np.float32)
        states = np.arange(n * 4, dtype=np.float32).reshape(n, 4) / 10
        for planted, values in ((action, actions), (state, states)):
            if planted is not None and planted[0] == k:
                values[planted[1], planted[2]] = planted[3]
        writer.add_episode(video_frames(n, seed=k), ["press the button", "open the drawer"][k % 2], state=states,
                           action=actions)
    writer.close()
    return root


@pytest.mark.parametrize("planted, column", [(dict(action=(1, 3, 2, math.nan)), "action"),
                                             (dict(state=(2, 5, 0, math.inf)), "state")])
def test_a_non_finite_demo_value_names_the_dataset_episode_column_and_frame(tmp_path, capsys, planted, column):
    data = _demos(tmp_path / "ds", **planted)
    episode, frame, component, value = planted[column]
    run = tmp_path / "run"
    assert main(["bc", "train", "--model", "tiny-rn", "--out", str(run), "--data", str(data), "--task-encoding",
                 "onehot", "--hidden", "8", "--steps", "4", "--checkpoint-every", "2"]) == 1
    err = _err(capsys)
    assert f"{data}: episode {episode} " in err and f"{column}[{component}] is {value} at frame {frame}" in err
    assert "--lr" not in err and "finite" in err
    assert not (run / "policy.json").exists() and not (run / "checkpoints").exists()
    assert not (run / "encoder").exists()  # refused before the encoder was even built


def test_non_finite_state_columns_the_policy_never_reads_are_fine(tmp_path):
    from open_liv.policy import BCConfig, train_bc

    data = _demos(tmp_path / "ds", state=(0, 1, 3, math.nan))  # state[3]: the gripper, read with --proprio hand
    config = BCConfig(data=data, out=tmp_path / "a", no_image=True, task_encoding="onehot", hidden=[8], steps=2,
                      checkpoint_every=2, progress=False, proprio="none")
    assert train_bc(config)["step"] == 2
    with pytest.raises(ValueError, match=r"episode 0 .*state\[3\] is nan at frame 1"):
        train_bc(dataclasses.replace(config, out=tmp_path / "b", proprio="hand"))


def test_bc_lr_must_be_finite():
    from open_liv.policy import BCConfig

    for value in (math.inf, math.nan):
        with pytest.raises(SettingError, match=f"^lr must be a finite number; got {value}$"):
            BCConfig(lr=value).validate()


# --- 6. plan flags that cannot apply, given at their defaults -----------------------------------------

@pytest.mark.parametrize("planner, change, message", [
    ("mppi", dict(cem_select="best"), "cem_select does not apply to planner mppi"),
    ("mppi", dict(population=200), "population does not apply to planner mppi"),
    ("mppi", dict(elite_fraction=0.1), "elite_fraction does not apply to planner mppi"),
    ("cem", dict(paths=32), "paths does not apply to planner cem"),
    ("cem", dict(mppi_shift_fill="repeat"), "mppi_shift_fill does not apply to planner cem"),
    ("random", dict(population=200), "population does not apply to planner random"),
    ("cem", dict(cem_select="best"), "cem_select acts from the second CEM iteration on; give iterations 2"),
])
def test_a_plan_flag_that_cannot_apply_is_refused_even_at_its_default(tmp_path, planner, change, message):
    from open_liv.planning import PlanArgs

    reward = "oracle" if planner == "random" else "model"
    with pytest.raises(SettingError, match=message):
        PlanArgs(task="button-press", out=tmp_path, planner=planner, reward=reward, **change).validate()


def test_the_plan_defaults_are_the_planners_own_numbers(tmp_path):
    from open_liv.planning import CEMConfig, MPPIConfig, PlanArgs

    settings = PlanArgs(task="button-press", out=tmp_path, reward="oracle").settings()
    assert settings.cem == CEMConfig(horizon=20, population=200, elite_fraction=0.1, iterations=1, select="best",
                                     clip_samples=True)
    assert settings.mppi == MPPIConfig(horizon=12, paths=32, iterations=1, shift_fill="repeat")
    given = PlanArgs(task="button-press", out=tmp_path, reward="oracle", population=40, elite_fraction=0.2,
                       iterations=3, cem_select="last").settings()
    assert (given.cem.population, given.cem.elite_fraction, given.cem.select) == (40, 0.2, "last")
    mppi = PlanArgs(task="button-press", out=tmp_path, reward="oracle", planner="mppi", paths=8,
                      mppi_shift_fill="mean").settings()
    assert (mppi.mppi.paths, mppi.mppi.shift_fill) == (8, "mean")


@requires_sim
def test_plan_cem_select_best_with_mppi_is_refused_and_the_help_keeps_its_flags(tmp_path, capsys):
    assert main(["plan", "--task", "button-press", "--out", str(tmp_path / "p"), "--planner", "mppi",
                 "--cem-select", "best"]) == 1
    assert "--cem-select does not apply to --planner mppi" in _err(capsys)
    assert not (tmp_path / "p").exists()
    with pytest.raises(SystemExit):
        main(["plan", "--help"])
    out = _flat(capsys.readouterr().out)
    for flag in ("--population INT CEM sequences per iteration (default: 200)", "--elite-fraction FLOAT",
                 "--paths INT MPPI sequences per step (K) (default: 32)", "--cem-select {best,last}",
                 "--cem-clip-samples, --no-cem-clip-samples", "--mppi-shift-fill {repeat,mean}",
                 "--receding, --no-receding"):
        assert flag in out, flag


# --- 7. --hide-goal-marker with a model trained on marker renders -------------------------------------

def _run_with_model(root, tiny_rn, goal_marker: bool):
    from open_liv.data.writer import LeRobotWriter

    data = root / "demos"
    writer = LeRobotWriter(data, fps=10, camera="observation.images.corner",
                           video_info={"render.goal_marker": goal_marker})
    writer.add_episode(video_frames(4), "press the button")
    writer.close()
    run = root / "run"
    tiny_rn.save_pretrained(run / "final")
    (run / "config.json").write_text(json.dumps({"format": "open_liv-run", "data": str(data), "camera": None}))
    return run, data


@pytest.mark.parametrize("hide, marker, warned", [(True, True, True), (False, False, True), (True, False, False),
                                                  (False, True, False)])
def test_a_goal_marker_unlike_the_models_training_renders_is_said(tmp_path, tiny_rn, caplog, hide, marker, warned):
    from open_liv.modelspec import ModelSpec
    from open_liv.planning import PlanArgs
    from open_liv.planning.config import goal_marker_warning

    run, data = _run_with_model(tmp_path, tiny_rn, marker)
    config = PlanArgs(task="button-press", out=tmp_path / "p", model=ModelSpec(model=str(run / "final")),
                        hide_goal_marker=hide)
    with caplog.at_level(logging.WARNING, logger="open_liv"):
        goal_marker_warning(config)
    said = [r.getMessage() for r in caplog.records if "goal marker" in r.getMessage()]
    if not warned:
        assert said == []
        return
    (line,) = said
    assert str(data) in line and f"render.goal_marker: {str(marker).lower()}" in line
    assert ("--hide-goal-marker" in line) and str(run / "final") in line
    # a training checkpoint given as --pretrained names the same run
    caplog.clear()
    ckpt = run / "checkpoints" / "step_00000002.pt"
    ckpt.parent.mkdir()
    ckpt.write_bytes(b"")
    with caplog.at_level(logging.WARNING, logger="open_liv"):
        goal_marker_warning(dataclasses.replace(config, model=ModelSpec(model="tiny-rn", pretrained=str(ckpt))))
    assert [r.getMessage() for r in caplog.records if "goal marker" in r.getMessage()]


@requires_sim
def test_liv_plan_says_the_goal_marker_mismatch_before_planning(tmp_path, tiny_rn, caplog, monkeypatch):
    from open_liv.modelspec import ModelSpec
    from open_liv.planning import PlanArgs, job

    class Stop(Exception):
        pass

    def stop(*args, **kwargs):
        raise Stop

    run, _ = _run_with_model(tmp_path, tiny_rn, True)
    monkeypatch.setattr(job, "claimed_folder", stop)
    with caplog.at_level(logging.WARNING, logger="open_liv"), pytest.raises(Stop):
        job.run_plan(PlanArgs(task="button-press", out=tmp_path / "p", model=ModelSpec(model=str(run / "final")),
                                hide_goal_marker=True))
    assert any("goal marker" in r.getMessage() for r in caplog.records)


# --- 8, 9. bc eval: a re-evaluation replaces its records; the bar shows the checkpoint's mean ----------

@pytest.fixture
def bc_run(tmp_path):
    """A 2-checkpoint no-image policy on two MetaWorld tasks' instructions (4-d actions)."""
    from open_liv.data.writer import LeRobotWriter
    from open_liv.policy import BCConfig, train_bc
    from open_liv.tasks import get_task

    data = tmp_path / "ds"
    writer = LeRobotWriter(data, fps=10, camera="observation.images.corner", state_dim=4, action_dim=4)
    for k, task in enumerate(["button-press", "drawer-open"]):
        writer.add_episode(video_frames(6, h=32, w=32, seed=k), get_task(task).instruction,
                           state=np.zeros((6, 4), np.float32), action=np.full((6, 4), 0.1, np.float32))
    writer.close()
    run = tmp_path / "run"
    train_bc(BCConfig(data=data, out=run, no_image=True, task_encoding="onehot", hidden=[8], steps=2,
                      checkpoint_every=1, progress=False))
    return run


@pytest.fixture
def fake_rollouts(monkeypatch):
    """Rollouts without the simulator: button-press succeeds in 1 of 2 episodes, drawer-open in 2 of 2."""
    import open_liv.envs.metaworld as mw
    from open_liv.policy import rollouts

    class Env:
        def __init__(self, task, **kwargs):
            self.task = task

        def close(self):
            pass

    def rollout_task(envs, seeds, act, *, max_steps=150, record=0):
        success = [True, False] if envs[0].task == "button-press" else [True, True]
        frames = [np.full((3, 32, 32, 3), 40 * i, np.uint8) for i in range(min(record, len(envs)))]
        return rollouts.TaskRollouts(envs[0].task, success, [1 if s else None for s in success], frames,
                                     [np.zeros((2, 4), np.float32)] * len(envs))

    monkeypatch.setattr(mw, "MetaWorldEnv", Env)
    monkeypatch.setattr(rollouts, "rollout_task", rollout_task)


@requires_sim
def test_a_re_evaluation_replaces_its_records_and_videos_0_removes_the_old_videos(bc_run, fake_rollouts, caplog):
    from open_liv.policy import evaluate_run

    def records(key):
        lines = (bc_run / "metrics.jsonl").read_text().splitlines()
        return sorted(r["step"] for r in map(json.loads, lines) if key in r)

    trained = records("loss")
    evaluate_run(bc_run, episodes_per_task=2, workers=1, progress=False)
    assert sorted(p.name for p in (bc_run / "videos").glob("*.mp4")) == [
        "button-press_ep00_success.mp4", "button-press_ep01_failure.mp4", "drawer-open_ep00_success.mp4"]
    evaluate_run(bc_run, episodes_per_task=2, workers=1, checkpoints="1", videos=1, progress=False)
    assert records("success/mean") == [1, 2]  # step 1's record replaced, not repeated
    assert sorted(p.name for p in (bc_run / "videos").iterdir()) == [  # no video of the evaluation before
        "button-press_ep00_success.gif", "button-press_ep00_success.mp4", "drawer-open_ep00_success.gif",
        "drawer-open_ep00_success.mp4"]
    with caplog.at_level(logging.INFO, logger="open_liv"):
        summary = evaluate_run(bc_run, episodes_per_task=2, workers=1, videos=0, progress=False)
    assert not (bc_run / "videos").exists() and "videos" not in summary
    (line,) = [r.getMessage() for r in caplog.records if "previous evaluation" in r.getMessage()]
    assert f"--videos 0: removed the 4 video files of the previous evaluation from {bc_run / 'videos'}" in line
    assert records("success/mean") == [1, 2]
    assert records("loss") == trained == [2]  # the training records are kept


@requires_sim
def test_the_eval_progress_bar_ends_with_the_checkpoints_mean_success(bc_run, fake_rollouts, monkeypatch):
    import tqdm.auto

    postfixes, descriptions = [], []

    class Bar:  # tqdm's methods the evaluation calls
        def __init__(self, *args, **kwargs):
            pass

        def update(self, n=1):
            pass

        def set_description(self, desc=None, refresh=True):
            descriptions.append(desc)

        def set_postfix_str(self, s="", refresh=True):
            postfixes.append(s)

        def close(self):
            pass

    monkeypatch.setattr(tqdm.auto, "tqdm", Bar)
    from open_liv.policy import evaluate_run

    evaluate_run(bc_run, episodes_per_task=2, workers=1, checkpoints="last", videos=0,
                 tasks=["button-press", "drawer-open"])
    # (1/2 + 2/2) / 2 at the end, not drawer-open's 100%; the running mean over the tasks done before it
    assert postfixes == ["done: button-press at step 2, 1/2; step 2: 50% over 1/2 tasks",
                         "done: drawer-open at step 2, 2/2; step 2: 75% over 2/2 tasks"], postfixes
    assert descriptions == ["bc eval button-press at step 2 (checkpoint 1/1)",
                            "bc eval drawer-open at step 2 (checkpoint 1/1)"], descriptions


# --- 10. bc train --help: no --no-no-image ------------------------------------------------------------

def test_bc_train_help_has_no_double_negative_and_no_image_still_works(tmp_path, capsys):
    from open_liv.policy import BCConfig
    from open_liv.policy.cloning import read_policy_meta

    with pytest.raises(SystemExit):
        main(["bc", "train", "--help"])
    out = capsys.readouterr().out
    assert "--no-no-image" not in out and "--no-image" in out
    assert "Leave the image embedding out" in _flat(out)
    data = _demos(tmp_path / "ds")
    run = tmp_path / "run"
    assert main(["bc", "train", "--out", str(run), "--data", str(data), "--no-image", "--task-encoding", "onehot",
                 "--hidden", "8", "--steps", "2", "--checkpoint-every", "2"]) == 0
    meta = read_policy_meta(run)
    assert meta["config"]["no_image"] is True and meta["layout"]["image_dim"] == 0
    assert BCConfig.from_dict(meta["config"]).no_image is True  # old and new run folders read back alike
    assert main(["bc", "train", "--out", str(run), "--resume", "--steps", "3"]) == 0


# --- 11. a full disk during a checkpoint write --------------------------------------------------------

def _disk_full_after(monkeypatch, module, calls: int):
    """torch.save in `module` fills the disk from the call after `calls` on: it writes part of the file,
    then raises ENOSPC."""
    real = torch.save
    count = [0]

    def save(obj, f, *args, **kwargs):
        count[0] += 1
        if count[0] <= calls:
            return real(obj, f, *args, **kwargs)
        with open(f, "wb") as out:
            out.write(b"half a checkpoint")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(module.torch, "save", save)


def test_a_full_disk_during_a_training_checkpoint_says_the_previous_one_is_intact(dataset, tmp_path, monkeypatch):
    from open_liv import runs
    from open_liv.training import load_checkpoint, train

    _disk_full_after(monkeypatch, runs, 1)
    config = train_config(dataset, tmp_path / "run", steps=4, checkpoint_every=2)
    with pytest.raises(RuntimeError) as info:
        train(config)
    message = str(info.value)
    folder = tmp_path / "run" / "checkpoints"
    assert f"{folder / 'step_00000004.pt'}: the disk is full" in message
    assert f"the previous checkpoint, {folder / 'step_00000002.pt'}, is intact" in message
    assert "free some space" in message and f"--resume {tmp_path / 'run'}" in message
    assert sorted(p.name for p in folder.iterdir()) == ["step_00000002.pt"]  # the partial file was removed
    assert load_checkpoint(tmp_path / "run")["step"] == 2


def test_a_full_disk_during_the_first_checkpoint_says_there_is_none_to_resume(tmp_path, monkeypatch, tiny_rn):
    from open_liv import runs
    from open_liv.training import checkpoints

    _disk_full_after(monkeypatch, runs, 0)
    optimizer = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))])
    with pytest.raises(RuntimeError, match=r"step_00000001.pt: the disk is full .*no earlier checkpoint"):
        checkpoints.save_checkpoint(tmp_path, tiny_rn, optimizer, TrainConfig(), 1, {})
    assert list((tmp_path / "checkpoints").iterdir()) == []


def test_a_quota_exceeded_during_a_bc_checkpoint_names_the_file_and_how_to_resume(tmp_path, monkeypatch, capsys):
    from open_liv.policy import cloning as training

    data = _demos(tmp_path / "ds")
    run = tmp_path / "run"
    real = torch.save
    count = [0]

    def save(obj, f, *args, **kwargs):
        count[0] += 1
        if count[0] == 1:
            return real(obj, f, *args, **kwargs)
        raise OSError(errno.EDQUOT, "Disk quota exceeded")

    monkeypatch.setattr(training.torch, "save", save)
    assert main(["bc", "train", "--out", str(run), "--data", str(data), "--no-image", "--task-encoding", "onehot",
                 "--hidden", "8", "--steps", "4", "--checkpoint-every", "2"]) == 1
    err = _err(capsys)
    folder = run / "checkpoints"
    assert f"{folder / 'step_00000004.pt'}: the disk quota is exceeded" in err
    assert f"the previous checkpoint, {folder / 'step_00000002.pt'}, is intact" in err
    assert f"liv bc train --out {run} --resume" in err
    assert sorted(p.name for p in folder.iterdir()) == ["step_00000002.pt"]
