"""Bad inputs to relabelling and the data readers (issue #49): mixed or cut-short part files, another run's
parts, hard links, long texts, Ray settings that cannot run, fifos and devices, metadata that is no JSON
text, NaN episode ids, null bytes. Each is one line naming the file or the flag, never a hang or a
silent wrong result."""

import contextlib
import json
import os
import shutil
import stat
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from open_liv.cli import main
from open_liv.data import DatasetError, open_dataset, read_clip
from open_liv.data.check import check_dataset
from open_liv.modelspec import ModelSpec
from open_liv.relabelling import RayOptions, ReplayBuffer, relabel_dataset, shard_folder

from .factories import interrupted_at_chunk, video_frames, write_lerobot_v3, write_lerobot_v21, write_manifest

VIDEO = "videos/observation.images.corner/chunk-000/file-000.mp4"


@contextlib.contextmanager
def no_hang(*fifos, seconds: float = 10):
    """A reader that opens one of `fifos` and blocks there (in C, where no signal reaches it) is let go
    after `seconds`: a writer opens the fifo and closes it, so the read ends (empty) and the test fails
    on its message instead of hanging the suite."""
    done = threading.Event()

    def release():
        if done.wait(seconds):
            return
        while not done.is_set():
            for fifo in fifos:
                try:  # non-blocking: succeeds only while a reader has it open
                    os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
                except OSError:
                    pass
            time.sleep(0.05)

    watchdog = threading.Thread(target=release, daemon=True)
    watchdog.start()
    try:
        yield
    finally:
        done.set()
        watchdog.join()


def _flags(**kw):
    return dict(text_from_task=True, progress=False, part_frames=4, **kw)


def test_a_merge_refuses_a_part_copied_over_another_or_cut_short(tiny_rn, tmp_path):
    write_manifest(tmp_path / "d", [5, 6, 7, 4], ["a", "b", "a", "b"])
    out = tmp_path / "r.parquet"
    for i in range(2):
        relabel_dataset(tiny_rn, tmp_path / "d", out, shard=(i, 2), **_flags())
    first, second = (sorted(shard_folder(out, i, 2).glob("part-*.parquet")) for i in range(2))
    saved = first[0].read_bytes()
    shutil.copyfile(second[0], first[0])  # shard 1's first part over shard 0's
    with pytest.raises(ValueError, match=rf"{first[0].name}: holds \d+ rows of episodes 2 where its part holds the "
                                         rf"5 rows of episodes 0 .*score shard 0/2 again: run this command with "
                                         rf"shard 0/2 in place of merge"):
        relabel_dataset(tiny_rn, tmp_path / "d", out, merge=True, **_flags())
    first[0].write_bytes(saved)
    second[-1].write_bytes(second[-1].read_bytes()[:100])  # a finished shard's part cut short
    with pytest.raises(ValueError, match=rf"{second[-1].name}: unreadable part file, cut short .*score shard 1/2 "
                                         rf"again"):
        relabel_dataset(tiny_rn, tmp_path / "d", out, merge=True, **_flags())
    assert not out.exists()
    second[-1].unlink()  # the remedy: the shard scores only its missing part again, then the merge goes through
    assert relabel_dataset(tiny_rn, tmp_path / "d", out, shard=(1, 2), **_flags())["frames_this_run"] == 4
    relabel_dataset(tiny_rn, tmp_path / "d", out, merge=True, **_flags())
    index = pq.read_table(out).select(["episode", "frame"]).to_pylist()
    assert len(index) == 22 and len({(r["episode"], r["frame"]) for r in index}) == 22


def test_a_resume_refuses_a_part_copied_over_another(tiny_rn, tmp_path):
    write_manifest(tmp_path / "d", [5, 6, 7, 4], ["a", "b", "a", "b"])
    out = tmp_path / "r.parquet"
    with interrupted_at_chunk(4), pytest.raises(KeyboardInterrupt):
        relabel_dataset(tiny_rn, tmp_path / "d", out, **_flags())
    parts = sorted((tmp_path / "r.parquet.parts").glob("part-*.parquet"))
    assert len(parts) >= 2
    shutil.copyfile(parts[1], parts[0])
    with pytest.raises(ValueError, match=f"{parts[0].name}: holds .* remove it and run the command again"):
        relabel_dataset(tiny_rn, tmp_path / "d", out, **_flags())
    assert not out.exists()


def test_into_keeps_another_runs_resumable_parts(tiny_rn, tmp_path):
    write_lerobot_v3(tmp_path / "ds", [5, 6], ["a", "b"])
    flags = dict(text="x", progress=False, part_frames=4)
    relabel_dataset(tiny_rn, tmp_path / "ds", into=tmp_path / "x", **flags)
    out = tmp_path / "x.rewards.parquet"
    with interrupted_at_chunk(2), pytest.raises(KeyboardInterrupt):  # an --out run of that name, stopped
        relabel_dataset(tiny_rn, tmp_path / "ds", out, **flags)
    parts = tmp_path / "x.rewards.parquet.parts"
    kept = sorted(p.name for p in parts.iterdir())
    with pytest.raises(ValueError) as refused:
        relabel_dataset(tiny_rn, tmp_path / "ds", into=tmp_path / "x", **flags)
    assert "already exists" in str(refused.value) and "removed" not in str(refused.value)
    assert sorted(p.name for p in parts.iterdir()) == kept
    assert relabel_dataset(tiny_rn, tmp_path / "ds", out, **flags)["frames_this_run"] < 11  # it resumes


def test_into_refuses_a_hard_link_among_the_files_it_copies(tiny_rn, tmp_path):
    write_lerobot_v3(tmp_path / "ds", [5, 6], ["a", "b"])
    secret = tmp_path / "secret.txt"
    secret.write_text("not the dataset's")
    os.link(secret, tmp_path / "ds" / "meta" / "notes.txt")
    with pytest.raises(ValueError, match=r"meta/notes.txt is a hard link \(one of 2 names of one file\).*into copies "
                                         r"it byte for byte"):
        relabel_dataset(tiny_rn, tmp_path / "ds", into=tmp_path / "new", text="x", progress=False)
    assert not (tmp_path / "new").exists() and not list(tmp_path.glob("new.*"))
    (tmp_path / "ds" / "meta" / "notes.txt").unlink()
    os.link(secret, tmp_path / "ds" / "meta" / "notes.mp4")  # a video's suffix makes no file a video
    with pytest.raises(ValueError, match=r"meta/notes.mp4 is a hard link"):
        relabel_dataset(tiny_rn, tmp_path / "ds", into=tmp_path / "new", text="x", progress=False)
    (tmp_path / "ds" / "meta" / "notes.mp4").unlink()
    os.link(tmp_path / "ds" / VIDEO, tmp_path / "video_elsewhere.mp4")  # a video may be a hard link
    relabel_dataset(tiny_rn, tmp_path / "ds", into=tmp_path / "new", text="x", progress=False)
    assert (tmp_path / "new" / VIDEO).is_file()


def test_into_lets_every_cameras_videos_be_hard_links_and_only_those(tiny_rn, tmp_path):
    write_lerobot_v21(tmp_path / "ds", [5, 6], ["a", "b"])
    info_path = tmp_path / "ds" / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    first, = (k for k, f in info["features"].items() if f["dtype"] == "video")
    info["features"]["observation.images.wrist"] = dict(info["features"][first])
    info_path.write_text(json.dumps(info))
    for video in sorted((tmp_path / "ds" / "videos").rglob("*.mp4")):  # the camera the reader does not decode
        wrist = Path(str(video).replace(first, "observation.images.wrist"))
        wrist.parent.mkdir(parents=True, exist_ok=True)
        os.link(video, wrist)
    result = relabel_dataset(tiny_rn, tmp_path / "ds", into=tmp_path / "new", text="x", link_videos=True,
                             progress=False)
    assert result["videos"]["hard link"] == 4
    (tmp_path / "secret").write_text("not the dataset's")
    os.link(tmp_path / "secret", tmp_path / "ds" / "videos" / "stray.mp4")  # in videos/, but named by no episode
    with pytest.raises(ValueError, match=r"videos/stray.mp4 is a hard link"):
        relabel_dataset(tiny_rn, tmp_path / "ds", into=tmp_path / "new2", text="x", progress=False)


def test_a_long_text_goal_is_said_once_on_its_own_line(tmp_path, capsys):
    write_manifest(tmp_path / "d", [3, 4], ["a", "b"])
    long = "open the drawer " * 700
    assert main(["relabel", "--data", str(tmp_path / "d"), "--model", "tiny-rn", "--text", long, "--out",
                 str(tmp_path / "r.parquet")]) == 0
    lines = capsys.readouterr().err.replace("\r", "\n").splitlines()
    said = [line for line in lines if "tokens; the model reads only the first 77" in line]
    assert len(said) == 1 and said[0].startswith("liv: text 'open the drawer open the drawer"), said  # not after a bar
    assert "2102 tokens" in said[0]


def _spec():
    return ModelSpec(model="tiny-rn", precision="fp32")


def test_a_long_text_goal_is_said_by_the_ray_driver_before_the_actors_start(tmp_path, monkeypatch, caplog):
    pytest.importorskip("ray.data")
    from open_liv.relabel_ray import RayEngine

    class ActorsStarted(Exception):
        pass

    def actors(*args, **kwargs):  # where Ray would start: the actors' own warnings never reach the driver
        raise ActorsStarted

    monkeypatch.setattr(RayEngine, "map_parts", actors)
    write_manifest(tmp_path / "d", [3], ["a"])
    with caplog.at_level("WARNING", "open_liv"), pytest.raises(ActorsStarted):
        relabel_dataset(_spec(), tmp_path / "d", tmp_path / "r.parquet", text="open the drawer " * 700,
                        engine="ray", progress=False)
    assert [r.getMessage()[:60] for r in caplog.records if "the model reads only the first 77" in r.getMessage()] \
        == ["text 'open the drawer open the drawer open the drawer open t"]


def test_ray_shares_no_machine_offers_are_refused_before_anything_starts(tmp_path, monkeypatch, capsys):
    pytest.importorskip("ray.data")
    import ray
    import torch

    write_manifest(tmp_path / "d", [3], ["a"])
    out = tmp_path / "r.parquet"
    started = []
    monkeypatch.setattr(ray, "init", lambda *a, **k: started.append(1))
    with pytest.raises(ValueError, match=rf"actor_cpus 100: each actor needs 100 CPUs, but this machine has "
                                         rf"{os.cpu_count()} \(Ray would wait for them forever\)"):
        relabel_dataset(_spec(), tmp_path / "d", out, text="a", engine="ray", ray=RayOptions(actor_cpus=100))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert main(["relabel", "--data", str(tmp_path / "d"), "--model", "tiny-rn", "--text", "a", "--out", str(out),
                 "--engine", "ray", "--actor-gpus", "1"]) == 1
    assert ("--actor-gpus 1: each actor needs 1 GPU, but this machine has 0 (Ray would wait for them forever); give "
            "--actor-gpus 0 to score on CPUs") in capsys.readouterr().err
    assert not started and not list(tmp_path.glob("r.parquet*"))


def test_ray_shares_a_clusters_live_nodes_do_not_offer_are_said_at_once_not_refused(monkeypatch, caplog):
    pytest.importorskip("ray.data")
    import ray

    from open_liv.relabel_ray import RayEngine

    # an autoscaling cluster as Ray's docs lay it out: a head of no CPUs, workers started on demand
    monkeypatch.setattr(ray, "is_initialized", lambda: True)  # a cluster joined: its nodes, not this machine
    monkeypatch.setattr(ray, "nodes", lambda: [{"Alive": True, "Resources": {"CPU": 0.0}},
                                               {"Alive": True, "Resources": {"CPU": 8.0, "GPU": 1.0}},
                                               {"Alive": False, "Resources": {"CPU": 64.0, "GPU": 8.0}}])
    with caplog.at_level("WARNING", "open_liv"):
        RayEngine(RayOptions(ray_address="auto", actor_cpus=16))._start()  # waits for a node, not refused
        RayEngine(RayOptions(ray_address="auto", actor_cpus=8, actor_gpus=2))._start()
        RayEngine(RayOptions(ray_address="auto", actor_cpus=8, actor_gpus=1))._start()  # fits: nothing said
    assert [r.getMessage() for r in caplog.records] == [
        "--actor-cpus / actor_cpus 16: each actor needs 16 CPUs, but the largest live node of the Ray cluster has 8; "
        "waiting for the cluster to add a node that has it; Ctrl-C to stop",
        "--actor-gpus / actor_gpus 2: each actor needs 2 GPUs, but the largest live node of the Ray cluster has 1; "
        "waiting for the cluster to add a node that has it; Ctrl-C to stop"]


def test_a_ray_address_that_cannot_be_joined_is_one_line(tmp_path, monkeypatch, capsys):
    pytest.importorskip("ray.data")
    import ray

    def refused(*args, **kwargs):
        raise ConnectionError("ray client connection timeout")

    monkeypatch.setattr(ray, "init", refused)
    write_manifest(tmp_path / "d", [3], ["a"])
    assert main(["relabel", "--data", str(tmp_path / "d"), "--model", "tiny-rn", "--text", "a", "--out",
                 str(tmp_path / "r.parquet"), "--engine", "ray", "--ray-address", "ray://127.0.0.1:1"]) == 1
    err = capsys.readouterr().err
    assert ("liv: error: --ray-address ray://127.0.0.1:1: could not join the Ray cluster there (ConnectionError: "
            "ray client connection timeout)") in err and "Traceback" not in err
    assert not list(tmp_path.glob("r.parquet*"))


def _fifo(path):
    path.unlink(missing_ok=True)
    os.mkfifo(path)


def _device(path):
    path.unlink(missing_ok=True)
    try:
        os.mknod(path, stat.S_IFCHR | 0o644, os.makedev(1, 3))  # /dev/null's (/dev/zero's would never end)
    except PermissionError:
        pytest.skip("making a device node needs CAP_MKNOD")


@pytest.mark.parametrize("make, kind", [(_fifo, "a fifo"), (_device, "a character device")])
@pytest.mark.parametrize("where", ["data/chunk-000/file-000.parquet", VIDEO, "meta/info.json", "meta/tasks.parquet"])
def test_lerobot_files_that_are_no_regular_files_are_named_not_read(tmp_path, make, kind, where):
    write_lerobot_v3(tmp_path / "ds", [5, 6], ["a", "b"])
    make(tmp_path / "ds" / where)
    with no_hang(tmp_path / "ds" / where):
        report = check_dataset(tmp_path / "ds", samples=0)
    assert any(where in str(p) and f"{kind}" in str(p) and "not a regular" in str(p) for p in report.problems), \
        report.problems


@pytest.mark.parametrize("where", ["manifest.csv", "video_1/2.png"])
def test_manifest_files_that_are_no_regular_files_are_named_not_read(tmp_path, where):
    write_manifest(tmp_path / "m", [3, 4], ["a", "b"])
    _fifo(tmp_path / "m" / where)
    with no_hang(tmp_path / "m" / where):
        report = check_dataset(tmp_path / "m", samples=0)
        with pytest.raises(DatasetError, match=f"{where}: a fifo .*not a regular file"):
            open_dataset(tmp_path / "m").read_frames(1, range(4))
    assert any(where in str(p) and "a fifo" in str(p) for p in report.problems), report.problems


def test_relabel_and_reward_name_a_fifo_not_wait_on_it(tiny_rn, tmp_path):
    write_lerobot_v3(tmp_path / "ds", [5, 6], ["a", "b"])
    _fifo(tmp_path / "ds" / "data/chunk-000/file-000.parquet")
    buffer = tmp_path / "buffer.npz"
    _fifo(buffer)
    _fifo(tmp_path / "clip.mp4")
    with no_hang(tmp_path / "ds" / "data/chunk-000/file-000.parquet", buffer, tmp_path / "clip.mp4"):
        with pytest.raises(DatasetError, match="file-000.parquet: a fifo"):
            relabel_dataset(tiny_rn, tmp_path / "ds", tmp_path / "r.parquet", text="x", progress=False)
        with pytest.raises(DatasetError, match="buffer.npz: a fifo"):
            relabel_dataset(tiny_rn, buffer, tmp_path / "r.parquet", text="x", progress=False)
        with pytest.raises(DatasetError, match="clip.mp4: a fifo"):
            read_clip(tmp_path / "clip.mp4")


@pytest.mark.parametrize("where", ["meta/stats.json", "meta/info.json"])
def test_json_metadata_that_is_a_video_is_named(tiny_rn, tmp_path, where):
    write_lerobot_v3(tmp_path / "ds", [5, 6], ["a", "b"])
    (tmp_path / "ds" / where).unlink()
    os.symlink(os.path.relpath(tmp_path / "ds" / VIDEO, (tmp_path / "ds" / where).parent), tmp_path / "ds" / where)
    with pytest.raises(DatasetError, match=f"{where}: not UTF-8 text, so not JSON .*linked or copied in its place"):
        relabel_dataset(tiny_rn, tmp_path / "ds", into=tmp_path / "new", text="x", progress=False)
    assert not list(tmp_path.glob("new*"))  # refused before any frame is encoded


def test_json_lines_metadata_that_is_binary_is_named(tmp_path):
    write_lerobot_v21(tmp_path / "ds", [5, 6], ["a", "b"])
    (tmp_path / "ds" / "meta" / "tasks.jsonl").write_bytes(b"\x00\x85\xff" * 10)
    with pytest.raises(DatasetError, match=r"tasks.jsonl: not UTF-8 text, so not JSON lines \(byte 1 is 0x85\)"):
        open_dataset(tmp_path / "ds")


def test_a_replay_buffer_with_nan_episode_ids_is_named(tmp_path):
    ids = np.array([0, 0, np.nan, 1.0])
    np.savez(tmp_path / "b.npz", obs=video_frames(4, 8, 8), episode=ids)
    with pytest.raises(ValueError, match=r"b.npz: array episode holds nan at row 2 \(1 such rows\); episode ids must "
                                         r"be whole numbers"):
        ReplayBuffer(tmp_path / "b.npz")
    np.savez(tmp_path / "w.npz", obs=video_frames(4, 8, 8), episode=np.array([0, 0, 1, 1.0]))
    assert ReplayBuffer(tmp_path / "w.npz").ids.tolist() == [0, 1]  # whole floats are ids
    np.savez(tmp_path / "s.npz", obs=video_frames(4, 8, 8), episode=np.array(["a", "a", "b", "b"]))
    with pytest.raises(ValueError, match="s.npz: array episode is of type <U1; episode ids must be integers"):
        ReplayBuffer(tmp_path / "s.npz")


def test_a_null_byte_in_data_path_names_the_key(tmp_path):
    write_lerobot_v3(tmp_path / "ds", [5, 6], ["a", "b"])
    info = tmp_path / "ds" / "meta" / "info.json"
    meta = json.loads(info.read_text())
    meta["data_path"] = "data/chunk-{chunk_index:03d}/file\x00-{file_index:03d}.parquet"
    info.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"\(episode 0, data_path in meta/info.json\) holds a null byte"):
        open_dataset(tmp_path / "ds")


def test_checking_many_goal_texts_builds_the_tokenizer_once(monkeypatch):
    from open_liv import model

    built = []

    class Counted(model.SimpleTokenizer):
        def __init__(self, *args, **kwargs):
            built.append(1)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(model, "SimpleTokenizer", Counted)
    model.clip_tokenizer.cache_clear()
    try:
        for i in range(20):  # --text-from-task: one check per distinct instruction, thousands of them
            model.check_text_length(f"pick up block {i}", 77)
    finally:
        model.clip_tokenizer.cache_clear()  # (not the counting one, for the tests after)
    assert len(built) == 1
