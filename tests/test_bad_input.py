"""Bad input to `liv bc`, `plan`, `report`, `relabel`, `reward` and `data check`, as a hurried or hostile
user gives it: each case refuses with one line naming the input and the fix, or does the right thing
and says so. Every test here failed on the code before it (issue: every bad input gets a clear answer)."""

import json
import os
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from open_liv.cli import main

from .conftest import requires_sim
from .factories import interrupted_at_chunk, video_frames, write_lerobot_v3, write_manifest

BC = ["--no-image", "--task-encoding", "onehot", "--hidden", "8"]


def _err(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


@pytest.fixture(scope="module")
def actions2d(tmp_path_factory):
    """A LeRobot dataset with 4-d states and 2-d actions (not MetaWorld's 4)."""
    root = tmp_path_factory.mktemp("bad") / "ds"
    write_lerobot_v3(root, [12, 10, 11], ["open the drawer", "press the button", "open the drawer"])
    return root


def _bc(args):
    from open_liv.cli import main as liv

    return liv(["bc", "train", *args])


# --- data loss ---------------------------------------------------------------------------------------

def test_bc_train_refuses_the_folder_of_another_command(tmp_path, actions2d, capsys):
    run = tmp_path / "train_run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "step_00000004.pt").write_bytes(b"a liv train checkpoint")
    (run / "metrics.jsonl").write_text('{"step": 2}\n{"step": 4}\n')
    for extra, message in (([], "is not empty"), (["--resume"], "holds no `liv bc train` run (no policy.json)")):
        flags = ["--out", str(run)] + (["--data", str(actions2d), *BC, "--steps", "4"] if not extra else extra)
        assert main(["bc", "train", *flags]) == 1
        assert message in _err(capsys)
    assert (run / "checkpoints" / "step_00000004.pt").read_bytes() == b"a liv train checkpoint"
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 2
    assert main(["reward", "--model", "tiny-rn",
                 "--video", str(tmp_path / "x.mp4"), "--text", "a", "--out", str(run)]) == 1
    assert "is not empty" in _err(capsys)


def test_an_output_folder_made_by_one_command_is_refused_by_another(tmp_path, actions2d, capsys):
    run = tmp_path / "bc"
    assert main(["bc", "train", "--out", str(run), "--data", str(actions2d), *BC, "--steps", "2",
                 "--checkpoint-every", "2"]) == 0
    capsys.readouterr()
    assert main(["eval-reward", "--model", "tiny-rn", "--data", str(actions2d), "--out", str(run)]) == 1
    assert "was made by `liv bc train`" in _err(capsys)


def test_relabel_never_writes_into_the_dataset_it_reads(tmp_path, actions2d, capsys):
    data_file = next((actions2d / "data").rglob("*.parquet"))
    before = data_file.read_bytes()
    assert main(["relabel", "--model", "tiny-rn",
                 "--data", str(actions2d), "--text-from-task", "--out", str(data_file)]) == 1
    assert "lies inside the dataset it relabels" in _err(capsys)
    assert data_file.read_bytes() == before


# --- silent wrong results ----------------------------------------------------------------------------

def test_bc_steps_zero_is_refused(tmp_path, actions2d, capsys):
    assert _bc(["--out", str(tmp_path / "r"), "--data", str(actions2d), *BC, "--steps", "0"]) == 1
    assert "--steps must be >= 1; got 0" in _err(capsys)


def test_bc_resume_after_a_kill_logs_what_an_uninterrupted_run_logs(tmp_path, actions2d):
    """A checkpoint between two log lines: the resumed run's mean loss covers the steps before the kill too."""
    from open_liv.policy import BCConfig, resume_bc, train_bc

    def config(out, steps):
        return BCConfig(data=actions2d, out=out, no_image=True, task_encoding="onehot", hidden=[8], steps=steps,
                        log_every=4, checkpoint_every=6, progress=False)

    train_bc(config(tmp_path / "whole", 12))
    train_bc(config(tmp_path / "cut", 12))
    (tmp_path / "cut" / "checkpoints" / "step_00000012.pt").unlink()  # killed after step 6's checkpoint
    resume_bc(tmp_path / "cut", steps=12, progress=False)
    whole = (tmp_path / "whole" / "metrics.jsonl").read_text().splitlines()
    cut = (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in cut] == [json.loads(x)["step"] for x in whole] == [4, 8, 12]
    assert cut == whole


def test_bc_resume_of_a_finished_run_and_a_shorter_steps(tmp_path, actions2d, capsys):
    run = tmp_path / "r"
    assert _bc(["--out", str(run), "--data", str(actions2d), *BC, "--steps", "4", "--checkpoint-every", "2"]) == 0
    capsys.readouterr()
    assert _bc(["--out", str(run), "--resume"]) == 0
    out = capsys.readouterr().out
    assert "is at step 4 already" in out and "nan" not in out
    assert _bc(["--out", str(run), "--resume", "--steps", "2"]) == 1
    assert "has trained 4 steps already" in _err(capsys)
    assert json.loads((run / "policy.json").read_text())["config"]["steps"] == 4


def test_bc_resume_refuses_a_replaced_dataset_without_an_encoder(tmp_path, capsys):
    data = tmp_path / "ds"
    write_lerobot_v3(data, [12, 10], ["open the drawer", "press the button"])
    run = tmp_path / "r"
    assert _bc(["--out", str(run), "--data", str(data), *BC, "--steps", "2", "--checkpoint-every", "2"]) == 0
    shutil.rmtree(data)
    write_lerobot_v3(data, [12, 10, 9], ["open the drawer", "press the button", "open the drawer"])
    assert _bc(["--out", str(run), "--resume", "--steps", "4"]) == 1
    assert "the training inputs differ" in _err(capsys)


def test_relabel_resume_refuses_a_dataset_of_the_same_shape_swapped_in(tiny_rn, tmp_path, monkeypatch):
    from open_liv import relabelling
    from open_liv.relabelling import relabel_dataset

    monkeypatch.setattr(relabelling, "PART_FRAMES", 4)
    write_manifest(tmp_path / "d", [5, 6], ["a", "b"], seed=0)
    with interrupted_at_chunk(2), pytest.raises(KeyboardInterrupt):
        relabel_dataset(tiny_rn, tmp_path / "d", tmp_path / "r.parquet", text="a", progress=False)
    shutil.rmtree(tmp_path / "d")
    write_manifest(tmp_path / "d", [5, 6], ["a", "b"], seed=7)  # same lengths and texts, other frames
    with pytest.raises(ValueError, match="source_files"):
        relabel_dataset(tiny_rn, tmp_path / "d", tmp_path / "r.parquet", text="a", progress=False)


def test_relabel_refuses_interleaved_episode_ids_and_object_tasks(tiny_rn, tmp_path):
    from open_liv.relabelling import relabel_dataset

    frames = video_frames(6, 32, 32)
    np.savez(tmp_path / "mixed.npz", obs=frames, episode=np.array([0, 1, 0, 1, 0, 1]))
    with pytest.raises(ValueError, match="episode id 0 comes back at row 2"):
        relabel_dataset(tiny_rn, tmp_path / "mixed.npz", tmp_path / "r.parquet", text="a", progress=False)
    np.savez(tmp_path / "obj.npz", obs=frames, episode=np.zeros(6, int), task=np.array(["a", 1] * 3, dtype=object))
    with pytest.raises(ValueError, match="task must be a string array"):
        relabel_dataset(tiny_rn, tmp_path / "obj.npz", tmp_path / "r.parquet", text_from_task=True, progress=False)
    for bad in (0, -1):
        with pytest.raises(ValueError, match="batch_size must be >= 1"):
            relabel_dataset(tiny_rn, tmp_path / "obj.npz", tmp_path / "r.parquet", text="a", batch_size=bad)


def test_a_resumed_relabel_counts_only_its_own_frames(tiny_rn, tmp_path, monkeypatch, capsys):
    from open_liv import relabelling

    monkeypatch.setattr(relabelling, "PART_FRAMES", 4)
    write_manifest(tmp_path / "d", [5, 6], ["a", "b"])
    tiny_rn.save_pretrained(tmp_path / "m")
    flags = ["relabel", "--data", str(tmp_path / "d"), "--text", "a", "--out", str(tmp_path / "r.parquet"),
             "--model", str(tmp_path / "m"), "--precision", "fp32"]
    with interrupted_at_chunk(2):
        assert main(flags) == 130
    capsys.readouterr()
    assert main(flags) == 0
    out = capsys.readouterr().out
    done = pq.read_table(tmp_path / "r.parquet").num_rows
    assert f"({done} frames; " in out and "relabelled this run" in out


def test_a_corrupt_parts_manifest_names_the_file_and_the_fix(tiny_rn, tmp_path):
    from open_liv.relabelling import relabel_dataset

    write_manifest(tmp_path / "d", [5], ["a"])
    (tmp_path / "r.parquet.parts").mkdir()
    (tmp_path / "r.parquet.parts" / "manifest.json").write_text('{"source": "x", ')
    with pytest.raises(ValueError, match=r"manifest.json: unreadable .* remove .*r.parquet.parts to start over"):
        relabel_dataset(tiny_rn, tmp_path / "d", tmp_path / "r.parquet", text="a", progress=False)


def test_forced_bf16_that_openvino_runs_in_fp32_is_said(monkeypatch, caplog):
    pytest.importorskip("openvino")
    import logging

    from open_liv import backends
    from open_liv import model as model_module

    monkeypatch.setattr(backends, "native_bf16_cpu", lambda: False)
    monkeypatch.setattr(model_module, "_said", set())
    model = model_module.create_model("tiny-rn", precision="bf16", backend="openvino")
    import torch

    with caplog.at_level(logging.WARNING, logger="open_liv"), torch.inference_mode():
        assert model.eval().inference_engine().dtype is None
    assert any("the openvino backend runs fp32 on this CPU" in r.message for r in caplog.records)


def test_reward_fps_must_be_positive(tmp_path, capsys):
    for fps in ("-5", "0"):
        assert main(["reward", "--model", "tiny-rn", "--video", str(tmp_path), "--text", "a", "--fps", fps,
                     "--out", str(tmp_path / "o")]) == 1
        assert "--fps must be > 0" in _err(capsys)


def test_reward_fps_below_one_still_animates(tmp_path):
    from PIL import Image

    (tmp_path / "clip").mkdir()
    for i, frame in enumerate(video_frames(4, 32, 32)):
        Image.fromarray(frame).save(tmp_path / "clip" / f"{i}.png")
    assert main(["reward", "--model", "tiny-rn",
                 "--video", str(tmp_path / "clip"), "--text", "a", "--fps", "0.5", "--animate",
                 "--out", str(tmp_path / "o")]) == 0
    rows = (tmp_path / "o" / "values.csv").read_text().splitlines()
    assert rows[2].split(",")[1] == "2.0"  # frame 1 at 2 s


def test_data_check_samples_must_not_be_negative(actions2d, capsys):
    assert main(["data", "check", str(actions2d), "--samples", "-5"]) == 1
    assert "--samples must be >= 0" in _err(capsys)


def test_report_text_cannot_break_the_pages_script(tmp_path):
    from open_liv.report import EpisodeView, Series, write_report

    nasty = "<!--<script>"
    episode = EpisodeView(name=nasty, task=nasty, length=3, frames=[np.zeros((8, 8, 3), np.uint8)] * 3,
                          kept=[0, 1, 2], series=[Series(f"text goal: {nasty}", [0.1, 0.2, 0.3])])
    page = write_report(tmp_path / "r.html", [episode], title=nasty).read_text()
    block = page.split("<script id='report-data' type='application/json'>")[1].split("</script>")[0]
    assert "<" not in block and json.loads(block)["episodes"][0]["task"] == nasty


def test_report_edges_in_a_real_browser(tmp_path, capsys, browser):
    """A 1-frame clip and a hostile text: no console error, and the player runs."""
    from PIL import Image

    (tmp_path / "one").mkdir()
    Image.fromarray(video_frames(1, 32, 32)[0]).save(tmp_path / "one" / "0.png")
    assert main(["report", "--model", "tiny-rn", "--video", str(tmp_path / "one"), "--text", "<!--<script>", "--out",
                 str(tmp_path / "r.html")]) == 0
    browser.get_log("browser")  # the shared browser's earlier pages: not this one's
    browser.get((tmp_path / "r.html").as_uri())
    assert browser.execute_script("return window.report.data.episodes[0].task") == "<!--<script>"
    assert browser.find_element("id", "frame-label").text == "frame 0 of 0–0 (1 frames)"
    assert not [e for e in browser.get_log("browser") if e["level"] in ("SEVERE", "ERROR", "WARNING")]


def test_report_to_a_folder_and_of_the_current_folder(tmp_path, capsys, monkeypatch):
    from PIL import Image

    (tmp_path / "folder").mkdir()
    assert main(["report", "--model", "tiny-rn",
                 "--video", str(tmp_path), "--text", "x", "--out", str(tmp_path / "folder")]) == 1
    assert "is a folder; give the .html file" in _err(capsys)
    assert not list((tmp_path / "folder").iterdir()) and not list(tmp_path.glob(".*.tmp"))
    clip = tmp_path / "clip"
    clip.mkdir()
    for i, frame in enumerate(video_frames(3, 32, 32)):
        Image.fromarray(frame).save(clip / f"{i}.png")
    monkeypatch.chdir(clip)
    assert main(["report", "--model", "tiny-rn", "--video", ".", "--text", "x"]) == 0
    assert (tmp_path / "clip_report.html").is_file()


# --- tracebacks and unclear errors in bc ------------------------------------------------------------

def test_bc_lr_that_overflows_is_one_line(tmp_path, actions2d, capsys):
    assert _bc(["--out", str(tmp_path / "r"), "--data", str(actions2d), *BC, "--steps", "4", "--lr", "1e30"]) == 1
    assert "lower --lr" in _err(capsys)


def test_bc_checkpoints_that_are_pickles_or_cut_short(tmp_path, actions2d, capsys):
    import torch

    run = tmp_path / "r"
    assert _bc(["--out", str(run), "--data", str(actions2d), *BC, "--steps", "4", "--checkpoint-every", "2"]) == 0
    last = run / "checkpoints" / "step_00000004.pt"
    last.write_bytes(last.read_bytes()[:200])  # cut short
    capsys.readouterr()
    assert _bc(["--out", str(run), "--resume", "--steps", "6"]) == 0  # from step 2, and says so
    captured = capsys.readouterr()
    assert "step_00000004.pt: unreadable checkpoint" in captured.err and "falling back" in captured.err
    assert "to step 6" in captured.out
    import datetime

    torch.save({"format": "open_liv-bc", "step": 6, "x": datetime.date(2026, 1, 1)},
               run / "checkpoints" / "step_00000008.pt")
    from open_liv.policy.cloning import load_policy

    with pytest.raises(ValueError, match="step_00000008.pt: not a `liv bc train` checkpoint: it holds pickled"):
        load_policy(run, run / "checkpoints" / "step_00000008.pt")


def test_bc_cut_short_metrics_and_policy_json(tmp_path, actions2d, capsys):
    run = tmp_path / "r"
    assert _bc(["--out", str(run), "--data", str(actions2d), *BC, "--steps", "4", "--checkpoint-every", "2"]) == 0
    metrics = run / "metrics.jsonl"
    metrics.write_text(metrics.read_text() + '{"step": 5, "lo')
    assert _bc(["--out", str(run), "--resume", "--steps", "6"]) == 0
    assert [json.loads(x)["step"] for x in metrics.read_text().splitlines()] == [4, 6]
    meta = run / "policy.json"
    meta.write_text(meta.read_text()[:50])
    capsys.readouterr()
    assert _bc(["--out", str(run), "--resume", "--steps", "8"]) == 1
    assert f"{meta}: unreadable" in _err(capsys)


def test_a_cut_short_embedding_cache_is_computed_again(tiny_rn, tmp_path, actions2d, caplog):
    import logging

    from open_liv.data import open_dataset
    from open_liv.policy.embeddings import dataset_embeddings

    dataset = open_dataset(actions2d)
    z, key = dataset_embeddings(tiny_rn, dataset, cache=tmp_path, progress=False)
    (cached,) = tmp_path.glob("*.npy")
    cached.write_bytes(cached.read_bytes()[:300])
    with caplog.at_level(logging.WARNING, logger="open_liv"):
        again, _ = dataset_embeddings(tiny_rn, dataset, cache=tmp_path, progress=False)
    np.testing.assert_array_equal(again, z)
    assert any("unreadable embedding cache" in r.message and str(cached) in r.message for r in caplog.records)


def test_bc_records_the_encoder_folder_it_was_given_as_an_absolute_path(tiny_rn, tmp_path, actions2d, monkeypatch):
    from open_liv.policy import BCConfig, train_bc

    tiny_rn.save_pretrained(tmp_path / "models" / "tiny")
    monkeypatch.chdir(tmp_path)
    train_bc(BCConfig(data=actions2d, out=tmp_path / "r", encoder={"model": "models/tiny", "precision": "fp32"},
                      no_image=True, hidden=[8], steps=2, checkpoint_every=2, progress=False))
    recorded = json.loads((tmp_path / "r" / "policy.json").read_text())["config"]["encoder"]["model"]
    assert recorded == str((tmp_path / "models" / "tiny").resolve())


@requires_sim
def test_bc_eval_refuses_a_policy_of_another_action_size_and_bad_checkpoints(tmp_path, actions2d, capsys):
    run = tmp_path / "r"
    assert _bc(["--out", str(run), "--data", str(actions2d), *BC, "--steps", "2", "--checkpoint-every", "2"]) == 0
    capsys.readouterr()
    for extra in ([], ["--tasks", "drawer-open"]):
        assert main(["bc", "eval", "--run", str(run), "--episodes-per-task", "1", *extra]) == 1
        assert "acts in 2 dimensions, MetaWorld's arm in 4" in _err(capsys)


def test_bc_eval_bad_flags(tmp_path, actions2d, capsys):
    from open_liv.policy.rollouts import evaluate_run

    with pytest.raises(ValueError, match="^checkpoints 'abc': give all, last, or comma-separated steps"):
        evaluate_run(tmp_path, checkpoints="abc")
    with pytest.raises(ValueError, match="^videos must be >= 0"):
        evaluate_run(tmp_path, videos=-1)
    with pytest.raises(ValueError, match="^workers must be >= 1"):
        evaluate_run(tmp_path, workers=0)


# --- plan ----------------------------------------------------------------------------------------------

@requires_sim
@pytest.mark.parametrize("extra, message", [
    (["--horizon", "0"], "--horizon must be >= 1; got 0"),
    (["--size", "0"], "--size must be >= 1; got 0"),
    (["--size", "33"], "the render size must be even"),
    (["--steps", "0"], "--steps must be >= 1; got 0"),
    (["--steps", "-2"], "--steps must be >= 1; got -2"),
    (["--planner", "mppi", "--population", "5"], "--population does not apply to --planner mppi"),
    (["--planner", "random", "--horizon", "7", "--elite-fraction", "0.5"],
     "--elite-fraction, --horizon do not apply to --planner random"),
    (["--paths", "0"], "--paths does not apply to --planner cem"),
    (["--workers", "0"], "--workers must be >= 1; got 0"),
    (["--episodes", "0"], "--episodes must be >= 1; got 0"),
    (["--videos", "-1"], "--videos must be >= 0"),
])
def test_plan_refuses_flags_that_cannot_apply_and_numbers_out_of_range(tmp_path, capsys, extra, message):
    assert main(["plan", "--task", "button-press", "--reward", "oracle", "--out", str(tmp_path / "p"), *extra]) == 1
    assert message in _err(capsys)


@requires_sim
def test_demos_refuse_an_odd_size_before_writing(tmp_path, capsys):
    assert main(["demos", "metaworld", "--out", str(tmp_path / "d"), "--tasks", "button-press", "--episodes", "1",
                 "--size", "63"]) == 1
    assert "--size must be even" in _err(capsys)
    assert not (tmp_path / "d").exists()


def test_similarity_refuses_a_pickle_in_a_model_folder(tiny_rn, tmp_path, capsys):
    import pickle

    from PIL import Image

    tiny_rn.save_pretrained(tmp_path / "m")
    (tmp_path / "m" / "model.safetensors").write_bytes(pickle.dumps({"a": 1}))
    Image.fromarray(video_frames(1, 32, 32)[0]).save(tmp_path / "x.png")
    assert main(["similarity", str(tmp_path / "x.png"), "--text", "a", "--model", str(tmp_path / "m")]) == 1
    assert "model.safetensors: a pickle or torch.save archive, not a safetensors file" in _err(capsys)


def test_embed_batch_size_must_be_positive(tmp_path, actions2d, capsys):
    for bad in ("0", "-1"):
        assert main(["embed", "--model", "tiny-rn",
                     "--data", str(actions2d), "--out", str(tmp_path / "e"), "--batch-size", bad]) == 1
        assert "--batch-size must be >= 1" in _err(capsys)
    assert os.path.isdir(tmp_path / "e") is False or not any(p.name != ".open_liv_job"
                                                            for p in (tmp_path / "e").iterdir())


def test_no_output_inside_the_input_it_reads(tmp_path, actions2d, capsys):
    from PIL import Image

    (tmp_path / "clip").mkdir()
    for i, frame in enumerate(video_frames(3, 32, 32)):
        Image.fromarray(frame).save(tmp_path / "clip" / f"{i}.png")
    # reward_curve.png inside the frame folder would be read as a frame next time
    assert main(["reward", "--model", "tiny-rn", "--video", str(tmp_path / "clip"), "--text", "a",
                 "--out", str(tmp_path / "clip" / "o")]) == 1
    assert "lies inside" in _err(capsys) and not (tmp_path / "clip" / "o").exists()
    for command in (["eval-reward"], ["embed"]):
        assert main([*command, "--model", "tiny-rn", "--data", str(actions2d),
                     "--out", str(actions2d / "meta" / "x")]) == 1
        assert "lies inside" in _err(capsys)
    assert _bc(["--out", str(actions2d / "bc"), "--data", str(actions2d), *BC, "--steps", "2"]) == 1
    assert "lies inside" in _err(capsys) and not (actions2d / "bc").exists()


def test_a_cut_short_evaluation_is_named_by_the_report(tmp_path, actions2d, capsys):
    assert main(["eval-reward", "--model", "tiny-rn",
                 "--data", str(actions2d), "--out", str(tmp_path / "e"), "--precision", "fp32"]) == 0
    curves = tmp_path / "e" / "curves.json"
    curves.write_text(curves.read_text()[:40])
    capsys.readouterr()
    assert main(["report", "--eval", str(tmp_path / "e")]) == 1
    assert f"{curves}: unreadable" in _err(capsys)


def test_an_output_beside_an_input_file_is_fine(tmp_path):
    from open_liv.data.video import write_video

    write_video(tmp_path / "clip.mp4", video_frames(4, 32, 32), 10)
    assert main(["reward", "--model", "tiny-rn",
                 "--video", str(tmp_path / "clip.mp4"), "--text", "a", "--out", str(tmp_path / "o")]) == 0


def test_a_claimed_folder_left_empty_is_anyones_and_dotfiles_do_not_count(tmp_path, actions2d, capsys):
    (tmp_path / "res").mkdir()
    (tmp_path / "res" / ".gitkeep").write_text("")
    assert main(["reward", "--model", "tiny-rn",
                 "--data", str(actions2d), "--episode", "99", "--out", str(tmp_path / "res")]) == 1
    assert "has 3 episodes" in _err(capsys)
    assert (tmp_path / "res" / ".open_liv_job").read_text() == "reward\n"  # claimed, nothing written
    assert main(["eval-reward", "--model", "tiny-rn",
                 "--data", str(actions2d), "--out", str(tmp_path / "res"), "--precision", "fp32"]) == 0
    assert (tmp_path / "res" / ".open_liv_job").read_text() == "eval-reward\n"
    assert main(["bc", "train", "--out", str(tmp_path / "typo"), "--resume"]) == 1
    assert not (tmp_path / "typo").exists()


def test_relabel_into_refuses_up_front_what_it_would_refuse_at_the_end(tiny_rn, tmp_path, monkeypatch):
    import json as json_module

    from open_liv import relabelling
    from open_liv.relabelling import relabel_dataset

    write_lerobot_v3(tmp_path / "ds", [5, 6], ["a", "b"])
    monkeypatch.setattr(relabelling, "_values", lambda *a, **k: pytest.fail("encoded before refusing"))
    with pytest.raises(ValueError, match="^out .* lies inside into "):
        relabel_dataset(tiny_rn, tmp_path / "ds", tmp_path / "new" / "r.parquet", into=tmp_path / "new", text="a")
    info_path = tmp_path / "ds" / "meta" / "info.json"
    info = json_module.loads(info_path.read_text())
    info["features"]["next.reward"] = {"dtype": "float32", "shape": [1], "names": None}
    info_path.write_text(json_module.dumps(info))
    with pytest.raises(ValueError, match="has a next.reward feature already"):
        relabel_dataset(tiny_rn, tmp_path / "ds", into=tmp_path / "new2", text="a")


@requires_sim
def test_a_plan_folder_of_the_old_default_warm_start_says_how_to_continue(tmp_path, capsys):
    flags = ["plan", "--task", "drawer-close", "--planner", "random", "--episodes", "1", "--steps", "2",
             "--size", "32", "--videos", "0", "--out", str(tmp_path / "p")]
    assert main([*flags, "--steps-before-success", "10"]) == 0
    capsys.readouterr()
    assert main(flags) == 1  # the default is now drawer-close's 20
    assert "pass --steps-before-success 10 to continue this folder" in _err(capsys)


def test_a_seed_past_a_placement_range_is_refused_before_anything_is_written(tmp_path, capsys):
    """Planning seed 200 would start from `liv bc eval`'s placements; demo seeds past the split likewise."""
    from open_liv.cli import main

    out = tmp_path / "p"
    assert main(["plan", "--task", "drawer-open", "--out", str(out), "--reward", "oracle", "--episodes", "1",
                 "--seed", "200"]) == 1
    err = capsys.readouterr().err
    assert "--seed 200 with --episodes 1: placement seed 5000017 of planning falls outside its range" in err
    assert not out.exists()
    assert main(["demos", "metaworld", "--out", str(tmp_path / "d"), "--tasks", "drawer-open", "--seed",
                 "2000000"]) == 1
    assert "--seed 2000000: placement seed" in capsys.readouterr().err and not (tmp_path / "d").exists()


def test_bc_sigterm_checkpoints_says_how_to_resume_and_exits_143(tmp_path, actions2d):
    """SIGTERM (a scheduler's notice before it kills a job) mid-run: the step is checkpointed, the resume
    command printed, the status 143; the resumed run goes on from that step."""
    import signal
    import subprocess
    import sys
    import time

    import torch

    from open_liv.runs import checkpoint_paths, read_metrics

    run = tmp_path / "r"
    child = subprocess.Popen([sys.executable, "-m", "open_liv", "bc", "train", "--out", str(run), "--data",
                              str(actions2d), *BC, "--steps", "1000000", "--log-every", "1", "--checkpoint-every",
                              "1000000", "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not read_metrics(run / "metrics.jsonl") and time.time() < deadline:
        time.sleep(0.1)
    child.send_signal(signal.SIGTERM)
    _, err = child.communicate(timeout=120)
    assert child.returncode == 143, err
    (checkpoint,) = checkpoint_paths(run)
    step = torch.load(checkpoint, weights_only=True)["step"]
    assert f"liv bc train: stopped by SIGTERM at step {step}, checkpointed; continue with: liv bc train --out {run} " \
           f"--resume" in err
    assert _bc(["--out", str(run), "--resume", "--steps", str(step + 2), "--no-progress"]) == 0
    assert [r["step"] for r in read_metrics(run / "metrics.jsonl")][-3:] == [step, step + 1, step + 2]
