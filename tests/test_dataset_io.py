"""Datasets in and out, safely: one writer per folder, no output over an input, new datasets
independent of their source, no link followed out of a dataset, a finite last-frame reward, and no
silent random model."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from open_liv import jobs
from open_liv.cli import main
from open_liv.relabelling import relabel_dataset, reward_metadata

from .factories import CAMERA, write_lerobot_v3, write_manifest


def _dataset(root: Path, lengths=(5, 4), tasks=("open the drawer", "press the button")) -> Path:
    write_lerobot_v3(root, list(lengths), list(tasks))
    return root


# --- one writer per folder ------------------------------------------------------------------------
def test_a_held_folder_refuses_a_second_writer_with_the_holders_pid_and_command(tmp_path, holder):
    proc = holder(tmp_path / "run", "train")
    with pytest.raises(jobs.FolderBusy, match=f"being written by pid {proc.pid} \\(`liv train`"):
        jobs.lock_folder(tmp_path / "run", "train")
    proc.kill()
    proc.wait()
    with jobs.lock_folder(tmp_path / "run", "train"):  # the kernel dropped the dead holder's lock
        pass
    assert not (tmp_path / "run" / jobs.LOCK).exists()  # a clean end leaves no lock file


def test_a_lock_left_by_a_dead_process_is_taken_over_with_a_line(tmp_path, caplog):
    folder = tmp_path / "run"
    folder.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (folder / jobs.LOCK).write_text(json.dumps({"pid": dead.pid, "command": "relabel", "started": "yesterday"}))
    with caplog.at_level("INFO", logger="open_liv"), jobs.lock_folder(folder, "relabel"):
        pass
    assert f"taking over the lock left by pid {dead.pid} (`liv relabel`, started yesterday), no longer running" \
        in caplog.text


@pytest.mark.parametrize("command", [
    ["train", "--data", "{ds}", "--steps", "2", "--batch-size", "2", "--init", "none", "--arch", "tiny-rn"],
    ["reward", "--model", "tiny-rn", "--data", "{ds}", "--episode", "0"],
    ["eval-reward", "--model", "tiny-rn", "--data", "{ds}"],
    ["embed", "--model", "tiny-rn", "--data", "{ds}"],
    ["bc", "train", "--data", "{ds}", "--no-image", "--task-encoding", "onehot", "--steps", "2"],
])
def test_every_folder_writing_command_is_refused_at_once_while_another_writes_the_folder(tmp_path, holder, capsys,
                                                                                         command):
    ds = _dataset(tmp_path / "ds")
    out = tmp_path / "out"
    out.mkdir()
    (out / "metrics.jsonl").write_text('{"step": 1}\n')  # a running train's records
    (out / "config.json").write_text(json.dumps({"format": "open_liv-run"}))
    proc = holder(out, "train")
    start = time.perf_counter()
    assert main([c.replace("{ds}", str(ds)) for c in command] + ["--out", str(out)]) == 1
    assert time.perf_counter() - start < 30
    err = capsys.readouterr().err
    assert f"being written by pid {proc.pid} (`liv train`" in err or "was made by" in err or "not empty" in err
    assert (out / "metrics.jsonl").read_text() == '{"step": 1}\n'  # nothing of the holder's is touched


def test_two_trainings_into_one_folder_the_second_is_refused_and_the_first_keeps_its_records(tmp_path, holder,
                                                                                               capsys):
    ds = _dataset(tmp_path / "ds")
    proc = holder(tmp_path / "run", "train")
    assert main(["train", "--data", str(ds), "--out", str(tmp_path / "run"), "--steps", "2", "--batch-size", "2",
                 "--init", "none", "--arch", "tiny-rn"]) == 1
    assert f"--out {tmp_path / 'run'} is being written by pid {proc.pid} (`liv train`" in capsys.readouterr().err


def test_two_relabellings_of_one_output_the_second_is_refused_before_encoding(tmp_path, tiny_rn, holder):
    ds = _dataset(tmp_path / "ds")
    holder(tmp_path / "new.rewards.parquet.parts", "relabel")
    with pytest.raises(jobs.FolderBusy, match="--into .* is being written by pid"):
        relabel_dataset(tiny_rn, ds, into=tmp_path / "new", text="x", progress=False)
    assert not (tmp_path / "new").exists()


# --- never over an input ----------------------------------------------------------------------------
def test_report_never_writes_over_its_inputs_or_into_a_dataset(tmp_path, capsys, monkeypatch):
    ds = _dataset(tmp_path / "ds")
    info = (ds / "meta" / "info.json").read_text()
    video = next((ds / "videos").rglob("*.mp4"))
    video_bytes = video.read_bytes()
    episode = ["report", "--model", "tiny-rn", "--data", str(ds), "--episode", "0"]
    assert main([*episode, "--out", str(ds / "meta" / "info.json")]) == 1
    assert "give an .html file" in capsys.readouterr().err
    assert main([*episode, "--out", str(ds / "meta" / "page.html")]) == 1
    assert "lies inside" in capsys.readouterr().err
    assert main(["report", "--model", "tiny-rn", "--video", str(video), "--text", "x", "--out", str(video)]) == 1
    monkeypatch.chdir(ds)  # without --out, run inside the dataset: the default would land in it
    assert main(episode) == 1
    assert "give --out elsewhere" in capsys.readouterr().err
    assert (ds / "meta" / "info.json").read_text() == info and video.read_bytes() == video_bytes
    assert not list(ds.rglob("*.html"))
    monkeypatch.chdir(tmp_path)
    assert main(["eval-reward", "--model", "tiny-rn", "--data", str(ds), "--out", str(tmp_path / "e")]) == 0
    metrics = (tmp_path / "e" / "metrics.json").read_text()
    assert main(["report", "--eval", str(tmp_path / "e"), "--out", str(tmp_path / "e" / "metrics.json")]) == 1
    assert (tmp_path / "e" / "metrics.json").read_text() == metrics


# --- no silent model --------------------------------------------------------------------------------
def test_scoring_needs_a_model_and_random_weights_are_said_and_seeded(tmp_path, capsys):
    ds = _dataset(tmp_path / "ds")
    assert main(["reward", "--data", str(ds), "--episode", "0", "--out", str(tmp_path / "a")]) == 1
    assert "give the model: --model DIR" in capsys.readouterr().err
    values = []
    for out in ("b", "c"):
        assert main(["reward", "--model", "tiny-rn", "--data", str(ds), "--episode", "1",
                     "--out", str(tmp_path / out)]) == 0
        assert "random weights (seed 0; no --pretrained), so its values are meaningless" in capsys.readouterr().err
        values.append(json.loads((tmp_path / out / "values.json").read_text()))
    assert values[0] == values[1]  # the same random model every time
    assert "random weights" in values[0]["model"]


def test_a_model_folder_whose_config_names_another_architecture_is_refused(tmp_path, tiny_rn):
    tiny_rn.save_pretrained(tmp_path / "m")
    config = json.loads((tmp_path / "m" / "config.json").read_text())
    config["arch"] = "RN50"
    (tmp_path / "m" / "config.json").write_text(json.dumps(config))
    from open_liv import create_model

    with pytest.raises(ValueError, match="says arch 'RN50', but its open_clip block is not RN50's \\(it is tiny-rn's"):
        create_model(tmp_path / "m")


# --- relabel --into: independent, inside the root, finite ---------------------------------------------
def test_into_copies_videos_so_editing_the_new_dataset_leaves_the_source_alone(tmp_path, tiny_rn):
    ds = _dataset(tmp_path / "ds")
    result = relabel_dataset(tiny_rn, ds, into=tmp_path / "new", text="open the drawer", progress=False)
    assert sum(result["videos"].values()) == len(list((ds / "videos").rglob("*.mp4")))
    for video in (ds / "videos").rglob("*.mp4"):
        copy = tmp_path / "new" / video.relative_to(ds)
        before = video.read_bytes()
        with open(copy, "r+b") as f:  # an in-place rewrite, as ffmpeg -y or an editor does
            f.write(b"\0" * 64)
        assert video.read_bytes() == before


def test_link_videos_hard_links_and_says_edits_reach_the_source(tmp_path, tiny_rn, caplog):
    ds = _dataset(tmp_path / "ds")
    with caplog.at_level("WARNING", logger="open_liv"):
        result = relabel_dataset(tiny_rn, ds, into=tmp_path / "new", text="x", link_videos=True, progress=False)
    assert result["videos"]["hard link"] == len(list((ds / "videos").rglob("*.mp4")))
    assert "hard links" in caplog.text and "edits the source's too" in caplog.text
    video = next((ds / "videos").rglob("*.mp4"))
    assert os.stat(video).st_ino == os.stat(tmp_path / "new" / video.relative_to(ds)).st_ino
    with pytest.raises(ValueError, match="^link_videos shapes the dataset into writes; the out file"):
        relabel_dataset(tiny_rn, ds, tmp_path / "r.parquet", text="x", link_videos=True, progress=False)


def test_a_link_out_of_the_source_is_refused_and_nothing_is_copied(tmp_path, tiny_rn):
    ds = _dataset(tmp_path / "ds")
    secret = tmp_path / "id_rsa"
    secret.write_text("PRIVATE KEY")
    secret.chmod(0o600)
    (ds / "meta" / "README.md").symlink_to(secret)
    with pytest.raises(ValueError, match="README.md is a link to .*id_rsa, outside the dataset"):
        relabel_dataset(tiny_rn, ds, into=tmp_path / "new", text="x", progress=False)
    assert not (tmp_path / "new").exists() and not list(tmp_path.glob("*.parts"))


def test_a_link_loop_or_a_dangling_link_is_refused_by_name(tmp_path, tiny_rn):
    ds = _dataset(tmp_path / "ds")
    (ds / "a").symlink_to("b")
    (ds / "b").symlink_to("a")
    with pytest.raises(ValueError, match="/a is a link that loops back on itself"):
        relabel_dataset(tiny_rn, ds, into=tmp_path / "new", text="x", progress=False)
    (ds / "a").unlink()
    with pytest.raises(ValueError, match="/b is a link to a, which does not exist"):
        relabel_dataset(tiny_rn, ds, into=tmp_path / "new", text="x", progress=False)
    assert not (tmp_path / "new").exists()


def test_links_inside_the_source_stay_links_in_the_new_dataset(tmp_path, tiny_rn):
    ds = _dataset(tmp_path / "ds")
    (ds / "docs").mkdir()
    (ds / "docs" / "card.md").write_text("a dataset card")
    (ds / "README.md").symlink_to("docs/card.md")
    (ds / "cards").symlink_to("docs")  # a linked folder is kept too, not dropped
    relabel_dataset(tiny_rn, ds, into=tmp_path / "new", text="x", progress=False)
    new = tmp_path / "new"
    assert (new / "README.md").is_symlink() and os.readlink(new / "README.md") == "docs/card.md"
    assert (new / "cards").is_symlink() and (new / "cards" / "card.md").read_text() == "a dataset card"
    assert (new / "README.md").resolve() == (new / "docs" / "card.md").resolve()


def test_data_files_outside_a_data_folder_are_rewritten(tmp_path, tiny_rn):
    ds = _dataset(tmp_path / "ds")
    (ds / "data").rename(ds / "frames_data")
    info = json.loads((ds / "meta" / "info.json").read_text())
    info["data_path"] = "frames_data/" + info["data_path"].split("/", 1)[1]
    (ds / "meta" / "info.json").write_text(json.dumps(info))
    relabel_dataset(tiny_rn, ds, into=tmp_path / "new", text="x", progress=False)
    files = sorted((tmp_path / "new" / "frames_data").rglob("*.parquet"))
    assert files and all("next.reward" in pq.read_schema(f).names for f in files)


def test_last_frame_is_zero_with_next_done_by_default_and_nan_on_request(tmp_path, tiny_rn):
    from open_liv.data import open_dataset

    ds = _dataset(tmp_path / "ds", lengths=(5, 4, 3), tasks=("a", "b", "a"))
    relabel_dataset(tiny_rn, ds, into=tmp_path / "zero", text="x", progress=False)
    relabel_dataset(tiny_rn, ds, into=tmp_path / "nan", text="x", last_frame="nan", progress=False)
    zero, nan = open_dataset(tmp_path / "zero"), open_dataset(tmp_path / "nan")
    for a, b in zip(zero.episodes, nan.episodes):
        np.testing.assert_array_equal(a.fields["reward"][:-1], b.fields["reward"][:-1])
        assert a.fields["reward"][-1] == 0.0 and np.isnan(b.fields["reward"][-1])
    table = pa.concat_tables([pq.read_table(f) for f in sorted((tmp_path / "zero" / "data").rglob("*.parquet"))])
    assert np.isfinite(table.column("next.reward").to_numpy()).all()
    done = table.column("next.done").to_pylist()
    frame, episode = table.column("frame_index").to_pylist(), table.column("episode_index").to_pylist()
    assert done == [f == (5, 4, 3)[e] - 1 for f, e in zip(frame, episode)]
    info = json.loads((tmp_path / "zero" / "meta" / "info.json").read_text())
    assert info["features"]["next.done"] == {"dtype": "bool", "shape": [1], "names": None}
    meta = reward_metadata(next((tmp_path / "zero" / "data").rglob("*.parquet")))
    assert meta["last_frame"] == "zero" and meta["done_column"] == "next.done"
    stats = json.loads((tmp_path / "zero" / "meta" / "stats.json").read_text())
    rewards = table.column("next.reward").to_numpy()
    assert stats["next.reward"]["count"] == [12] and stats["next.reward"]["max"] == [pytest.approx(rewards.max())]
    assert set(stats["next.done"]) >= {"q01", "q10", "q50", "q90", "q99"}
    assert stats[CAMERA]["q50"][0][0][0] <= stats[CAMERA]["max"][0][0][0]  # the writer's stats.json has frames too


def test_frame_stats_match_numpy_and_aggregate_as_lerobot_does():
    from open_liv.data.stats import FrameStats, aggregate, vector_stats

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(4, 5, 6, 3), dtype=np.uint8)
    stats = FrameStats()
    stats.update(frames)
    got = stats.stats()
    pixels = frames.reshape(-1, 3) / 255.0
    for key, q in (("q01", 0.01), ("q50", 0.5), ("q99", 0.99)):
        np.testing.assert_allclose(got[key].ravel(), np.quantile(pixels, q, axis=0), atol=1e-12)
    np.testing.assert_allclose(got["std"].ravel(), pixels.std(axis=0))
    a, b = vector_stats(np.array([1.0, 2.0, np.nan])), vector_stats(np.array([[4.0], [6.0], [8.0]]))
    both = aggregate([a, b])
    assert both["count"].tolist() == [5] and both["mean"].tolist() == [pytest.approx(21 / 5)]
    assert both["std"].tolist() == [pytest.approx(np.std([1, 2, 4, 6, 8]))]
    assert both["q50"].tolist() == [pytest.approx((2 * 1.5 + 3 * 6.0) / 5)]  # count-weighted, as LeRobot


def test_relabel_edge_cases_have_clear_messages(tmp_path, tiny_rn, monkeypatch):
    import errno

    ds = _dataset(tmp_path / "ds")
    with pytest.raises(ValueError, match="names no new folder \\(an empty path reads as the current folder\\)"):
        monkeypatch.chdir(tmp_path)
        relabel_dataset(tiny_rn, ds, into=Path(""), text="x", progress=False)
    parts = tmp_path / "r.parquet.parts"
    parts.mkdir()
    (parts / "junk").write_text("x")
    with pytest.raises(ValueError, match="pick another out$"):
        relabel_dataset(tiny_rn, ds, tmp_path / "r.parquet", text="x", progress=False)
    parts = tmp_path / "new.rewards.parquet.parts"
    parts.mkdir()
    with pytest.raises(ValueError, match="pick another into$"):
        relabel_dataset(tiny_rn, ds, into=tmp_path / "new", text="x", progress=False)
    parts.rmdir()

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(pq, "write_table", full)
    with pytest.raises(jobs.DiskFullError, match="r2.parquet.parts/part-00000.parquet: the disk is full"):
        relabel_dataset(tiny_rn, ds, tmp_path / "r2.parquet", text="x", progress=False)
    monkeypatch.undo()
    assert not (tmp_path / "r2.parquet").exists()

    no_index = _dataset(tmp_path / "no_index")
    for f in (no_index / "data").rglob("*.parquet"):
        pq.write_table(pq.read_table(f).drop(["index"]), f)
    with pytest.raises(ValueError, match="no `index` column .* into needs it"):
        relabel_dataset(tiny_rn, no_index, into=tmp_path / "x", text="x", progress=False)


def test_a_run_stopped_after_writing_the_dataset_leaves_no_parts_behind(tmp_path, tiny_rn, monkeypatch):
    ds = _dataset(tmp_path / "ds")
    parts, saved = tmp_path / "new.rewards.parquet.parts", tmp_path / "saved"
    rmtree = shutil.rmtree

    def killed(path, *args, **kwargs):  # a kill between the dataset's rename and the clean-up
        if Path(path) == parts:
            raise KeyboardInterrupt
        rmtree(path, *args, **kwargs)

    monkeypatch.setattr(shutil, "rmtree", killed)
    with pytest.raises(KeyboardInterrupt):
        relabel_dataset(tiny_rn, ds, into=tmp_path / "new", text="x", progress=False)
    monkeypatch.undo()
    shutil.copytree(parts, saved)  # (copy2: the parts' times too)
    with pytest.raises(ValueError, match="its parts folder is now removed"):
        relabel_dataset(tiny_rn, ds, into=tmp_path / "new", text="x", progress=False)
    assert not parts.exists()
    # what an earlier version left, which wrote no written.json: told by the dataset's reward metadata, a
    # folder of those settings, whole and no newer than the dataset
    shutil.copytree(saved, parts)
    (parts / "written.json").unlink()
    with pytest.raises(ValueError, match="its parts folder is now removed"):
        relabel_dataset(tiny_rn, ds, into=tmp_path / "new", text="x", progress=False)
    assert not parts.exists()
    # a part newer than the dataset is another run's (--out new.rewards.parquet, run after it): kept
    shutil.copytree(saved, parts)
    (parts / "written.json").unlink()
    later = time.time_ns() + 10**10
    os.utime(next(parts.glob("part-*.parquet")), ns=(later, later))
    with pytest.raises(ValueError, match="already exists; give a new folder") as refused:
        relabel_dataset(tiny_rn, ds, into=tmp_path / "new", text="x", progress=False)
    assert "removed" not in str(refused.value) and parts.is_dir()
    (parts / "manifest.json").write_text("{}")  # nor a folder of other settings
    for path in parts.iterdir():
        os.utime(path, ns=(0, 0))
    with pytest.raises(ValueError, match="already exists; give a new folder for the rewarded dataset$"):
        relabel_dataset(tiny_rn, ds, into=tmp_path / "new", text="x", progress=False)
    assert parts.is_dir()


def test_transitions_count_no_transition_for_an_empty_episode(tmp_path, tiny_rn):
    write_manifest(tmp_path / "m", [4, 3], ["a", "b"])
    (tmp_path / "m" / "empty").mkdir()
    with open(tmp_path / "m" / "manifest.csv", "a") as f:
        f.write("empty,c,0\n")
    result = relabel_dataset(tiny_rn, tmp_path / "m", tmp_path / "r.parquet", text="x", progress=False)
    table = pq.read_table(tmp_path / "r.parquet")
    assert result["transitions"] == 5 == table.column("reward").drop_null().length()


def test_a_closed_pipe_ends_quietly(tmp_path):
    proc = subprocess.run(f"{sys.executable} -c 'from open_liv.cli import console; import sys; "
                          f"sys.exit(console())' models --json | true", shell=True, capture_output=True, text=True,
                          cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[1] / "src")})
    assert "Traceback" not in proc.stderr and "BrokenPipeError" not in proc.stderr


def test_a_folder_that_appeared_while_it_was_built_is_left_alone(tmp_path):
    target = tmp_path / "new"
    with pytest.raises(FileExistsError, match="appeared while this command built it"):
        with jobs.atomic_folder(target) as tmp:
            (tmp / "a").write_text("mine")
            target.mkdir()  # another command's dataset, finished first
            (target / "b").write_text("theirs")
    assert [p.name for p in target.iterdir()] == ["b"] and not (tmp_path / ".new.tmp").exists()


def test_a_lock_whose_record_cannot_be_written_is_let_go(tmp_path, monkeypatch):
    import errno

    def full(*args):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "pwrite", full)
    with pytest.raises(jobs.DiskFullError, match=r"\.open_liv\.lock: the disk is full"):
        jobs.lock_folder(tmp_path / "run", "train")
    monkeypatch.undo()
    with jobs.lock_folder(tmp_path / "run", "train"):  # not "busy": the failed attempt kept no lock
        pass


def test_a_folder_removed_and_made_anew_is_locked_anew(tmp_path):
    import shutil

    first = jobs.lock_folder(tmp_path / "run", "reward")
    shutil.rmtree(tmp_path / "run")
    second = jobs.lock_folder(tmp_path / "run", "reward")
    assert second is not first
    probe = subprocess.run([sys.executable, "-c", "import sys; from open_liv.jobs import lock_folder; "
                            "lock_folder(sys.argv[1], 'reward')", str(tmp_path / "run")],
                           capture_output=True, text=True)
    assert probe.returncode != 0 and "is being written by pid" in probe.stderr
    first.release()  # the old hold leaves the new holder's lock file alone
    assert (tmp_path / "run" / jobs.LOCK).exists()
    second.release()
    assert not (tmp_path / "run" / jobs.LOCK).exists()


def test_a_claim_for_a_library_call_ends_with_it(tmp_path):
    with jobs.claimed_folder(tmp_path / "p", "plan"):
        assert (tmp_path / "p" / jobs.LOCK).exists()
    assert not (tmp_path / "p" / jobs.LOCK).exists()
    with jobs.lock_folder(tmp_path / "p", "plan"):  # free for the next command
        pass
