"""`liv rl` and the learners' run scaffold (runs.py) given bad input (issue #49): another run's checkpoint,
a damaged settings record, a goal image that is no image, settings the placement table has no room for,
a full disk under torch.save, a run's model deleted, an output inside the model read, a bad placement set.
Each is a one-line refusal before anything is written; the runs trained here are a few steps each."""

import json
import shutil
from pathlib import Path

import pytest
import torch

from open_liv import runs
from open_liv.cli import main

from .conftest import requires_sim

pytest.importorskip("gymnasium", reason="liv rl needs the [sim] extra")

pytestmark = requires_sim
TASK = "drawer-close"


def _flags(out: Path, *extra: str) -> list[str]:
    return ["rl", "train", "--task", TASK, "--out", str(out), "--episode-steps", "10", "--learning-starts", "5",
            "--batch-size", "4", "--hidden", "4", "--eval-episodes", "0", "--checkpoint-every", "10",
            "--no-progress", "--reward", "sparse", "--steps", "10", *extra]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Two finished runs of 10 env steps (one checkpoint each), seeds 0 and 1: copy one before changing it."""
    root = tmp_path_factory.mktemp("rl-inputs")
    for name, seed in (("r1", "0"), ("r3", "1")):
        assert main(_flags(root / name, "--seed", seed)) == 0
    return root


@pytest.fixture
def run(trained, tmp_path) -> Path:
    """A copy of the run r1 to change."""
    shutil.copytree(trained / "r1", tmp_path / "r1")
    return tmp_path / "r1"


def _one_line_error(capsys, *words: str) -> str:
    err = capsys.readouterr().err
    assert err.startswith("liv: error: ") and len(err.strip().splitlines()) == 1, err
    for word in words:
        assert word in err, err
    return err


# --- 1. another run's checkpoint ----------------------------------------------------------------------

def test_rl_eval_refuses_another_runs_checkpoint_naming_both(trained, run, capsys):
    foreign = runs.checkpoint_paths(trained / "r3")[-1]
    assert main(["rl", "eval", "--run", str(run), "--checkpoint", str(foreign), "--episodes", "1",
                 "--no-videos"]) == 1
    _one_line_error(capsys, f"--checkpoint {foreign} is not a checkpoint of --run {run}",
                    f"this one is {trained / 'r3'}'s")
    assert not (run / "eval.json").exists()


def test_a_checkpoint_copied_in_from_another_run_is_refused_by_eval_and_resume(trained, run, capsys):
    """The copy lies in the run's own checkpoints folder, under a later step: the stamp of its run tells it."""
    shutil.copy(runs.checkpoint_paths(trained / "r3")[-1], runs.checkpoint_path(run, 20))
    assert main(["rl", "eval", "--run", str(run), "--episodes", "1", "--no-videos"]) == 1
    _one_line_error(capsys, "step_00000020.pt was written by another run than --run", "move it out of")
    assert main(["rl", "train", "--resume", str(run), "--steps", "30", "--no-progress"]) == 1
    _one_line_error(capsys, "was written by another run than --resume")
    assert not (run / "eval.json").exists() and runs.checkpoint_step(runs.checkpoint_paths(run)[-1]) == 20


def test_rl_eval_of_the_runs_own_checkpoint_still_works(run, capsys):
    assert main(["rl", "eval", "--run", str(run), "--checkpoint", str(runs.checkpoint_paths(run)[-1]),
                 "--episodes", "1", "--no-videos"]) == 0
    assert json.loads((run / "eval.json").read_text())["step"] == 10


def test_a_checkpoint_linked_to_another_disk_is_still_the_runs_own(run, tmp_path, capsys):
    """RUN/checkpoints/step_....pt a symlink (the file moved to a bigger disk): its folder is the run's."""
    own = runs.checkpoint_paths(run)[-1]
    (tmp_path / "big").mkdir()
    moved = Path(shutil.move(own, tmp_path / "big" / own.name))
    own.symlink_to(moved)
    assert main(["rl", "eval", "--run", str(run), "--checkpoint", str(own), "--episodes", "1", "--no-videos"]) == 0
    assert json.loads((run / "eval.json").read_text())["step"] == 10
    with pytest.raises(runs.SettingError, match="is not a checkpoint of"):  # the file where it lies is not
        runs.check_own_checkpoint(run, moved, {}, None, setting="run")


# --- 2. a settings record that does not parse ---------------------------------------------------------

@pytest.mark.parametrize("change, words", [
    (lambda r: {"model": None}, "rl.json: config: missing"),
    (lambda r: [1, 2], "rl.json: [1, 2] is not a run's settings record"),
    (lambda r: {**r, "config": {**r["config"], "steps": "many"}}, 'rl.json: config.steps: "many", not an integer'),
    (lambda r: {**r, "config": {**r["config"], "hidden": [4, "x"]}}, 'config.hidden[1]: "x", not an integer'),
    (lambda r: {**r, "config": {**r["config"], "reward": "best"}}, 'config.reward: "best", not one of "model"'),
    (lambda r: {**r, "config": {**r["config"], "reward_model": {"model": 5}}},
     "config.reward_model.model: 5, not a string or null"),
    (lambda r: {**r, "render_size": "big"}, 'rl.json: render_size: "big", not an integer'),
    (lambda r: {**r, "config": {**r["config"], "reward_model": {"modle": "m"}}},  # ModelSpec.from_dict refuses it
     "config.reward_model.modle: not a setting of ModelSpec"),
])
def test_a_damaged_rl_json_is_one_line_naming_the_file_and_the_key(run, capsys, change, words):
    record = json.loads((run / "rl.json").read_text())
    (run / "rl.json").write_text(json.dumps(change(record)))
    for argv in (["rl", "train", "--resume", str(run), "--no-progress"], ["rl", "eval", "--run", str(run)]):
        assert main(argv) == 1
        _one_line_error(capsys, str(run / "rl.json"), words, "the run's settings record is damaged")
    assert not (run / "eval.json").exists()


def test_a_damaged_bc_policy_json_is_one_line_naming_the_file_and_the_key(tmp_path, capsys):
    (tmp_path / "bc").mkdir()
    (tmp_path / "bc" / "policy.json").write_text(json.dumps({"config": {"steps": "many"}, "layout": {},
                                                             "action_dim": 4}))
    assert main(["bc", "train", "--out", str(tmp_path / "bc"), "--resume", "--no-progress"]) == 1
    _one_line_error(capsys, "policy.json: config.steps: \"many\", not an integer")


def _policy_record(**changes) -> dict:
    """A policy.json as `liv bc train` writes it (a no-image one-hot policy), with `changes`."""
    from open_liv.policy import BCConfig

    layout = {"image_dim": 0, "task_encoding": "onehot", "tasks": ["open the drawer"], "task_dim": 1,
              "proprio": "hand", "dim": 5}
    record = {"config": BCConfig(data=Path("d"), no_image=True, task_encoding="onehot", camera="corner").to_dict(),
              "layout": layout, "action_dim": 4, "frames": 6, "skipped": {}, "embedding_key": None,
              "inputs_key": "k", "encoder_weights": None, "image_size": 32, "camera": "corner", "goal_marker": True,
              "suite": "metaworld"}
    return {**record, **changes}


def test_the_record_check_accepts_what_the_learners_write(tmp_path):
    """Through the readers a resume and an evaluation use (`read_settings`, `read_policy_meta`): settings of
    other versions (a key that is no setting of the run's config) are left out, as `from_dict` does."""
    from open_liv.modelspec import ModelSpec
    from open_liv.policy import BCConfig
    from open_liv.policy.cloning import read_policy_meta
    from open_liv.rl.config import RLConfig, read_settings

    config = RLConfig(task=TASK, reward="model", reward_model=ModelSpec("tiny-rn", precision="fp32"),
                      goal_image=Path("g.png"), camera="corner", threads=2, hidden=[4, 4])
    rl = {"config": config.to_dict(), "render_size": 64, "model": None, "run_id": runs.new_run_id()}
    for record in (rl, {**rl, "config": {**rl["config"], "a_later_setting": 1}}):
        (tmp_path / "rl.json").write_text(json.dumps(record))
        assert RLConfig.from_dict(read_settings(tmp_path)["config"]) == config
    bc = _policy_record()
    for record in (bc, {**bc, "config": {**bc["config"], "a_later_setting": 1}},
                   {key: value for key, value in bc.items() if key not in ("goal_marker", "suite", "encoder_weights")}):
        (tmp_path / "policy.json").write_text(json.dumps(record))
        assert BCConfig.from_dict(read_policy_meta(tmp_path)["config"]) == BCConfig.from_dict(bc["config"])


@pytest.mark.parametrize("change, words", [
    ({"camera": None}, "policy.json: camera: missing"),
    ({"image_size": "32"}, 'policy.json: image_size: "32", not an integer'),
    ({"encoder_weights": 5}, "policy.json: encoder_weights: 5, not a string or null"),
    ({"layout": {"image_dim": 0}}, "policy.json: layout.task_encoding: missing"),
    ({"config": {"encoder": {"modle": "m"}}}, "policy.json: config.encoder.modle: not a setting of ModelSpec"),
])
def test_bc_eval_of_a_damaged_policy_json_is_one_line_naming_the_key(tmp_path, capsys, change, words):
    record = {k: v for k, v in _policy_record(**change).items() if v is not None}
    (tmp_path / "policy.json").write_text(json.dumps(record))
    assert main(["bc", "eval", "--run", str(tmp_path)]) == 1
    _one_line_error(capsys, str(tmp_path / "policy.json"), words, "the run's settings record is damaged")


# --- 3. a goal image that is no image -----------------------------------------------------------------

@pytest.mark.parametrize("name, content", [("clip.mp4", b"\x00\x00\x00\x18ftypmp42" + bytes(64)),
                                           ("goal.png", b"this is text, not a PNG\n")])
def test_a_goal_image_that_is_no_image_is_refused_before_the_claim(tmp_path, capsys, name, content):
    (tmp_path / name).write_bytes(content)
    out = tmp_path / "run"
    argv = _flags(out, "--reward", "model", "--model", "tiny-rn", "--goal-image", str(tmp_path / name))
    assert main(argv) == 1
    _one_line_error(capsys, f"--goal-image {tmp_path / name}: corrupt image", "give a PNG or JPEG image")
    assert not out.exists()


# --- 4. every setting checked before anything is written ----------------------------------------------

@pytest.mark.parametrize("extra, words", [
    (["--seed", "1000000000"], "--seed must be in 0..99 (the placement table's rl/train range"),
    (["--seed", "-1"], "--seed must be in 0..99"),
    (["--eval-episodes", "1001"], "--eval-episodes must be <= 1000"),
    (["--steps", "100000000"], "--steps 100000000 takes 10000001 training episodes of --episode-steps 10"),
    (["--threads", "0"], "--threads must be >= 1; got 0"),
])
def test_settings_the_run_cannot_use_are_refused_before_anything_is_written(tmp_path, capsys, extra, words):
    out = tmp_path / "run"
    assert main(_flags(out, *extra)) == 1
    _one_line_error(capsys, words)
    assert not out.exists()


def test_a_resumed_run_whose_record_cannot_run_names_the_record(run, capsys):
    """A run written before the checks (its rl.json records seed 10^9) is refused before the claim, and
    the message says that the record holds it and that a new run is the way on."""
    record = json.loads((run / "rl.json").read_text())
    record["config"]["seed"] = 1_000_000_000
    (run / "rl.json").write_text(json.dumps(record))
    before = sorted(p.name for p in run.rglob("*"))
    assert main(["rl", "train", "--resume", str(run), "--steps", "20", "--no-progress"]) == 1
    _one_line_error(capsys, f"--resume {run}: its rl.json records settings that cannot run (--seed must be in 0..99",
                    "start a new run")
    assert sorted(p.name for p in run.rglob("*")) == before


# --- 5. a full disk under torch.save ------------------------------------------------------------------

def _short_write(message: str):
    def save(state, path, *args, **kwargs):
        Path(path).write_bytes(b"PK\x03\x04 cut short")
        raise RuntimeError(message)
    return save


TORCH_FULL = "[enforce fail at inline_container.cc:672] . unexpected pos 44480 vs 44400"


def test_torchs_short_write_is_a_full_disk_naming_the_intact_checkpoint(tmp_path, monkeypatch):
    from open_liv.jobs import DiskFullError

    run = tmp_path / "run"
    first = runs.save_checkpoint(run, 10, {"step": 10}, resume="liv x --resume run")
    monkeypatch.setattr(torch, "save", _short_write(TORCH_FULL))
    with pytest.raises(DiskFullError, match="the disk is full") as caught:
        runs.save_checkpoint(run, 20, {"step": 20}, resume="liv x --resume run")
    assert f"the previous checkpoint, {first}, is intact: free some space and continue with `liv x --resume run`" \
        in str(caught.value)
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step_00000010.pt"]  # no partial file
    monkeypatch.setattr(torch, "save", _short_write("PytorchStreamWriter failed writing file data/0: file write "
                                                    "failed"))
    with pytest.raises(DiskFullError):
        runs.save_checkpoint(run, 20, {"step": 20}, resume="liv x --resume run")


def test_a_quota_exceeded_under_torch_save_says_the_quota(tmp_path, monkeypatch):
    """An error with its errno keeps its words: a quota is not called a full disk."""
    import errno

    from open_liv.jobs import DiskFullError

    def save(state, path, *args, **kwargs):
        raise OSError(errno.EDQUOT, "Disk quota exceeded")

    monkeypatch.setattr(torch, "save", save)
    with pytest.raises(DiskFullError, match="step_00000010.pt: the disk quota is exceeded"):
        runs.save_checkpoint(tmp_path, 10, {}, resume="r")


def test_a_torch_save_error_is_a_full_disk_only_when_the_disk_is_full(tmp_path, monkeypatch):
    """Another writer error is a full disk when the disk has no space left, and left as it is otherwise."""
    from collections import namedtuple

    from open_liv.jobs import DiskFullError

    monkeypatch.setattr(torch, "save", _short_write("some other writer failure"))
    with pytest.raises(RuntimeError, match="some other writer failure") as caught:
        runs.save_checkpoint(tmp_path, 10, {}, resume="r")
    assert not isinstance(caught.value, DiskFullError)
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda path: usage(100, 100, 0))
    with pytest.raises(DiskFullError, match="there is no earlier checkpoint: free some space and run the same"):
        runs.save_checkpoint(tmp_path, 10, {}, resume="r")


def test_rl_train_on_a_full_disk_says_so_and_that_the_last_checkpoint_is_intact(run, capsys, monkeypatch):
    """The replay buffer is part of the checkpoint (one torch.save): the same words cover it."""
    first = runs.checkpoint_paths(run)[-1]
    monkeypatch.setattr(torch, "save", _short_write(TORCH_FULL))
    assert main(["rl", "train", "--resume", str(run), "--steps", "20", "--no-progress"]) == 1
    _one_line_error(capsys, "step_00000020.pt: the disk is full", f"the previous checkpoint, {first}, is intact",
                    f"continue with `liv rl train --resume {run}`")
    assert runs.checkpoint_paths(run) == [first]


# --- 6. the run's model deleted -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def model_folder(tmp_path_factory):
    from open_liv import create_model

    torch.manual_seed(7)
    folder = tmp_path_factory.mktemp("rl-model") / "m"
    create_model("tiny-rn", image_size=32, precision="fp32", backend="torch").save_pretrained(folder)
    return folder


def test_a_runs_deleted_model_is_named_where_it_was(run, tmp_path, capsys):
    """A run of a model reward records its model folder resolved (`ModelSpec.resolved`); the folder is gone."""
    model = tmp_path / "m"
    record = json.loads((run / "rl.json").read_text())
    record["config"] |= {"reward": "model", "reward_model": {"model": str(model.resolve())}}
    (run / "rl.json").write_text(json.dumps(record))
    assert main(["rl", "train", "--resume", str(run), "--steps", "20", "--no-progress"]) == 1
    _one_line_error(capsys, f"--resume {run}: the run's model is missing: it was {model.resolve()}",
                    "restore it there to continue")
    assert main(["rl", "eval", "--run", str(run), "--episodes", "1", "--no-videos"]) == 1
    _one_line_error(capsys, f"--run {run}: the run's model is missing")


# --- 7. no learner writes inside what it reads ------------------------------------------------------------

def test_rl_train_refuses_an_out_inside_its_model_folder(model_folder, capsys):
    out = model_folder / "rl_inside"
    assert main(_flags(out, "--reward", "model", "--model", str(model_folder), "--size", "32")) == 1
    _one_line_error(capsys, f"--out {out} lies inside {model_folder}, which `liv rl train` reads")
    assert not out.exists()


def test_bc_train_refuses_an_out_inside_its_model_folder(model_folder, tmp_path, capsys):
    out = model_folder / "bc_inside"
    assert main(["bc", "train", "--data", str(tmp_path / "demos"), "--model", str(model_folder), "--out", str(out),
                 "--no-progress"]) == 1
    _one_line_error(capsys, f"--out {out} lies inside {model_folder}, which `liv bc train` reads")
    assert not out.exists()


def test_train_refuses_an_out_inside_its_init_model_or_dataset(model_folder, tmp_path, capsys):
    (tmp_path / "data").mkdir()
    for argv, inside in ((["--data", str(tmp_path / "data"), "--init", str(model_folder)], model_folder),
                         (["--data", str(tmp_path / "data")], tmp_path / "data")):
        out = inside / "run"
        assert main(["train", *argv, "--out", str(out), "--no-progress"]) == 1
        _one_line_error(capsys, f"--out {out} lies inside {inside}, which `liv train` reads")
        assert not out.exists()


def test_input_paths_names_a_model_folder_and_weights_file_not_an_architecture(tmp_path):
    from open_liv.modelspec import ModelSpec

    (tmp_path / "w.pt").write_bytes(b"")
    assert runs.input_paths([None, tmp_path / "d", ModelSpec("tiny-rn"), ModelSpec("tiny-rn", str(tmp_path / "w.pt")),
                             ModelSpec(str(tmp_path))]) == (tmp_path / "d", tmp_path / "w.pt", tmp_path)


# --- 8. the placement set ------------------------------------------------------------------------------

@pytest.mark.parametrize("extra, words", [
    (["--placement-set", "-1"], "--placement-set must be in 0..99 (the placement table's rl/eval range has 100 sets"),
    (["--placement-set", "100"], "--placement-set must be in 0..99"),
    (["--episodes", "1001"], "--episodes must be <= 1000"),
])
def test_rl_eval_names_the_placement_flag_and_its_range(trained, capsys, extra, words):
    assert main(["rl", "eval", "--run", str(trained / "r1"), "--no-videos", *extra]) == 1
    _one_line_error(capsys, words)
    assert not (trained / "r1" / "eval.json").exists()
