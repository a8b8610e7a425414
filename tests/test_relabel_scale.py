"""`liv relabel` beyond one process: shards of whole episodes and their merge, and the Ray Data engine.
One process, three shards merged, and two Ray actors give the same files byte for byte."""

import filecmp
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

import open_liv
from open_liv.cli import main
from open_liv.modelspec import ModelSpec
from open_liv.relabelling import (
    RayOptions,
    chunk_episodes,
    output_parts,
    parse_shard,
    relabel_dataset,
    reward_metadata,
    shard_episodes,
    shard_folder,
    shard_runs,
)

from .factories import interrupted_at_chunk, write_lerobot_v3, write_manifest

LENGTHS = [30, 12, 25, 40, 9, 33, 14]
TASKS = ["open the drawer", "press the button"] * 3 + ["open the drawer"]


@pytest.fixture
def one_thread():
    """Torch's threads here as in a one-CPU Ray actor: a reduction's order, so its last bits, follow them."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def ray_here():
    """A local Ray for this module's tests, started here in the main thread (a process forked from a
    thread of this one, with torch's threads running, can hang before it runs), stopped at the end."""
    if os.environ.get("CI"):  # `make test` installs the ray extra: in CI these tests run, never skip
        import ray
        import ray.data  # noqa: F401
    else:
        ray = pytest.importorskip("ray")
        pytest.importorskip("ray.data")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="WARNING")
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    torch.manual_seed(77)
    path = tmp_path_factory.mktemp("m") / "tiny"
    open_liv.create_model("tiny-rn", precision="fp32").save_pretrained(path)
    return path


def _spec(model_dir, **kw):
    return ModelSpec(model=str(model_dir), precision="fp32", **kw)


def _data_files(root: Path) -> list[Path]:
    return sorted(p.relative_to(root) for p in (root / "data").rglob("*.parquet"))


@pytest.mark.parametrize("count", [1, 2, 3, 7, 10])
def test_shards_are_disjoint_runs_of_whole_parts_about_equal_in_frames(count):
    lengths = [30, 12, 25, 40, 9, 33, 14, 0, 51]
    shards = [shard_episodes(lengths, i, count, part_frames=20) for i in range(count)]
    assert [e for s in shards for e in s] == [e for e, n in enumerate(lengths) if n]  # each once, runs in order
    frames = [sum(lengths[e] for e in s) for s in shards]
    assert max(frames) - min(frames) <= 2 * max(lengths)
    assert shards == [shard_episodes(list(lengths), i, count, part_frames=20) for i in range(count)]
    if count > 7:
        assert [] in shards  # more shards than parts: some hold none
    # the parts are cut from the whole dataset, whatever the count: a shard is a run of them
    parts = output_parts(chunk_episodes(lengths), 20)
    firsts = {part[0].episode for part in parts}
    assert all(not s or s[0] in firsts for s in shards)
    assert shard_runs([5, 5, 5, 5], 1, 2) == [2, 3] and shard_runs([1, 100, 1], 1, 2) == [1, 2]


def test_shard_flags_are_checked():
    assert parse_shard("2/3") == (2, 3)
    for bad, words in (("3/3", "runs from 0 to 2; got 3"), ("-1/2", "got -1"), ("0/0", "N must be >= 1"),
                       ("a/b", "give I/N"), ("1", "give I/N")):
        with pytest.raises(ValueError, match=words):
            parse_shard(bad)


def test_one_process_three_shards_and_two_ray_actors_write_the_same_bytes(model_dir, tmp_path, one_thread, ray_here):
    write_lerobot_v3(tmp_path / "ds", LENGTHS, TASKS)
    flags = dict(text_from_task=True, units="value", progress=False, part_frames=20)
    whole = relabel_dataset(_spec(model_dir), tmp_path / "ds", tmp_path / "one.parquet", into=tmp_path / "one",
                            **flags)
    for i in range(3):
        shard = relabel_dataset(_spec(model_dir), tmp_path / "ds", tmp_path / "sh.parquet", into=tmp_path / "sh",
                                shard=(i, 3), **flags)
        assert shard["file"] is None and shard["dataset"] is None and shard["shard"] == (i, 3)
        assert not (tmp_path / "sh.parquet").exists()  # a shard writes only its parts
    shard_sizes = [sum(LENGTHS[e] for e in shard_episodes(LENGTHS, i, 3, part_frames=20)) for i in range(3)]
    assert sum(shard_sizes) == sum(LENGTHS) and min(shard_sizes) > 0
    merged = relabel_dataset(_spec(model_dir), tmp_path / "ds", tmp_path / "sh.parquet", into=tmp_path / "sh",
                             merge=True, **flags)
    assert merged["frames_this_run"] == 0 and merged["transitions"] == whole["transitions"]
    assert not list(tmp_path.glob("sh.parquet.shard-*"))  # the shards' folders, removed once merged
    ray = relabel_dataset(_spec(model_dir), tmp_path / "ds", tmp_path / "ray.parquet", into=tmp_path / "ray",
                          engine="ray", ray=RayOptions(actors=2, actor_cpus=1), **flags)
    assert ray["frames_this_run"] == sum(LENGTHS)
    one = pq.read_table(tmp_path / "one.parquet")
    assert one.num_rows == sum(LENGTHS) and one.column("next.reward").null_count == len(LENGTHS)
    for name in ("sh", "ray"):
        assert filecmp.cmp(tmp_path / "one.parquet", tmp_path / f"{name}.parquet", shallow=False), name
        assert reward_metadata(tmp_path / f"{name}.parquet") == reward_metadata(tmp_path / "one.parquet")
        model = reward_metadata(tmp_path / f"{name}.parquet")["model"]
        assert model["threads"] == 1 and model["device"] == "cpu" and model["numerics"].endswith("fp32")
        files = _data_files(tmp_path / "one")
        assert files and files == _data_files(tmp_path / name)
        for rel in files:  # the rewarded datasets' data, row by row
            assert pq.read_table(tmp_path / "one" / rel).equals(pq.read_table(tmp_path / name / rel)), rel
        for meta in ("info.json", "stats.json"):
            assert (tmp_path / "one" / "meta" / meta).read_text() == (tmp_path / name / "meta" / meta).read_text()


def test_merge_refuses_missing_unfinished_foreign_and_stale_shards(tiny_rn, model_dir, tmp_path, holder):
    write_manifest(tmp_path / "d", [5, 6, 7, 4], ["a", "b", "a", "b"])
    out = tmp_path / "r.parquet"

    def run(**kw):
        return relabel_dataset(kw.pop("model", _spec(model_dir)), tmp_path / "d", out, text_from_task=True,
                               progress=False, part_frames=4, **kw)

    with pytest.raises(ValueError, match="no shards of .*r.parquet to merge"):
        run(merge=True)
    run(shard=(0, 3))
    with pytest.raises(ValueError, match=r"shards 1/3, 2/3 of .* missing: score them with shard 1/3"):
        run(merge=True)
    with interrupted_at_chunk(2), pytest.raises(KeyboardInterrupt):
        run(shard=(1, 3))
    run(shard=(2, 3))
    with pytest.raises(ValueError, match=r"shard 1/3 of .* is unfinished \(1 parts written\): run it again with "
                                         r"shard 1/3"):
        run(merge=True)
    with pytest.raises(ValueError, match="shard 0/3 of a relabelling with other settings .*weights"):
        run(merge=True, model=_spec(tiny_rn_dir(tiny_rn, tmp_path)))
    threads = torch.get_num_threads()
    torch.set_num_threads(threads + 1)
    try:  # another thread count: the last bits of a reduction differ, so its parts do not mix
        with pytest.raises(ValueError, match="shard 1/3 of a relabelling with other settings .*threads"):
            run(shard=(1, 3))
    finally:
        torch.set_num_threads(threads)
    with pytest.raises(ValueError, match="shard 1/3 of a relabelling with other settings .*batch_size"):
        run(shard=(1, 3), batch_size=3)  # other batches: other last bits
    with pytest.raises(ValueError, match="shard 1/3 of a relabelling with other settings .*text"):
        relabel_dataset(_spec(model_dir), tmp_path / "d", out, text="a", progress=False, part_frames=4, shard=(1, 3))
    run(shard=(1, 3))  # finished now
    busy = holder(shard_folder(out, 2, 3), "relabel")  # a second merge, or a shard still running
    with pytest.raises(ValueError, match=f"shard 2/3 of --out .* being scored or merged.*{busy.pid}"):
        run(merge=True)
    busy.kill()
    busy.wait()
    run(shard=(0, 2))
    with pytest.raises(ValueError, match=r"shards of 2 \(1 found\) and 3 \(3 found\) shards each"):
        run(merge=True)
    import shutil

    shutil.rmtree(shard_folder(out, 0, 2))
    os.utime(tmp_path / "d" / "video_2" / "3.png", (1, 1))  # the dataset changed since
    with pytest.raises(ValueError, match="with other settings .*source_files"):
        run(merge=True)
    with pytest.raises(ValueError, match="merge joins the finished shards, shard scores one"):
        run(merge=True, shard=(0, 3))
    assert not out.exists()


def tiny_rn_dir(model, tmp_path):
    path = tmp_path / "other_model"
    if not path.exists():
        model.save_pretrained(path)
    return path


def test_ray_settings_are_checked_before_anything_runs(tiny_rn, model_dir, tmp_path, monkeypatch):
    write_manifest(tmp_path / "d", [3], ["a"])
    out = tmp_path / "r.parquet"
    with pytest.raises(ValueError, match="engine ray loads a model in every actor"):
        relabel_dataset(tiny_rn, tmp_path / "d", out, text="a", engine="ray")
    with pytest.raises(ValueError, match=r"Ray's settings .* apply to engine ray"):
        relabel_dataset(tiny_rn, tmp_path / "d", out, text="a", ray=RayOptions(actors=2))
    with pytest.raises(ValueError, match="actors must be >= 1"):
        relabel_dataset(_spec(model_dir), tmp_path / "d", out, text="a", engine="ray", ray=RayOptions(actors=0))
    with pytest.raises(ValueError, match="merge only joins finished parts"):
        relabel_dataset(_spec(model_dir), tmp_path / "d", out, text="a", engine="ray", merge=True)
    monkeypatch.setitem(sys.modules, "ray", None)  # Ray not installed
    with pytest.raises(ValueError, match=r"pip install 'open-liv\[ray\]'"):
        relabel_dataset(_spec(model_dir), tmp_path / "d", out, text="a", engine="ray")
    assert not out.exists() and not list(tmp_path.glob("r.parquet*"))


def test_cli_shards_and_merge(model_dir, tmp_path, capsys):
    write_manifest(tmp_path / "d", [5, 6, 7], ["a", "b", "a"])
    flags = ["relabel", "--model", str(model_dir), "--precision", "fp32", "--data", str(tmp_path / "d"),
             "--text-from-task", "--out", str(tmp_path / "r.parquet"), "--part-frames", "6"]
    assert main(flags + ["--shard", "0/2"]) == 0
    said = capsys.readouterr().out
    assert "shard 0/2: 2 episodes (11 frames; 11 scored this run" in said and "with --merge instead of --shard" in said
    assert main(flags + ["--shard", "2/2"]) == 1
    assert "--shard 2/2: the shard index runs from 0 to 1; got 2" in capsys.readouterr().err
    assert main(flags + ["--merge"]) == 1
    assert "shard 1/2 of" in capsys.readouterr().err
    assert main(flags + ["--shard", "1/2"]) == 0 and main(flags + ["--merge"]) == 0
    assert "transitions of 3 episodes (18 frames; merged from the shards)" in capsys.readouterr().out
    assert main(flags + ["--actors", "2"]) == 1
    assert "apply to --engine ray" in capsys.readouterr().err


def _liv(*flags) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "open_liv", *map(str, flags)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})


def _wait_for(predicate, seconds: float, what: str):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        found = predicate()
        if found:
            return found
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.slow
def test_a_shard_killed_with_sigkill_resumes_and_merges_to_the_one_process_file(model_dir, tmp_path, one_thread):
    write_lerobot_v3(tmp_path / "ds", [12] * 24, ["open the drawer"] * 24)
    out = tmp_path / "r.parquet"
    folder = shard_folder(out, 1, 2)
    run = _liv("relabel", "--model", model_dir, "--precision", "fp32", "--data", tmp_path / "ds", "--text-from-task",
               "--out", out, "--part-frames", "12", "--batch-size", "4", "--shard", "1/2")
    _wait_for(lambda: list(folder.glob("part-*.parquet")), 60, "the shard's first part")
    run.send_signal(signal.SIGKILL)
    run.wait()
    assert not (folder / "complete.json").exists(), "the shard finished before it was killed"
    kept = len(list(folder.glob("part-*.parquet")))
    assert 1 <= kept < 12
    flags = dict(text_from_task=True, progress=False, part_frames=12, batch_size=4)
    again = relabel_dataset(_spec(model_dir), tmp_path / "ds", out, shard="1/2", **flags)  # the same flags resume
    assert again["frames_this_run"] == (12 - kept) * 12
    relabel_dataset(_spec(model_dir), tmp_path / "ds", out, shard="0/2", **flags)
    relabel_dataset(_spec(model_dir), tmp_path / "ds", out, merge=True, **flags)
    relabel_dataset(_spec(model_dir), tmp_path / "ds", tmp_path / "one.parquet", **flags)
    assert filecmp.cmp(tmp_path / "one.parquet", out, shallow=False)


@pytest.mark.slow
def test_a_ray_actor_killed_mid_part_has_its_part_scored_again_once(model_dir, tmp_path, one_thread, ray_here):
    import threading

    write_lerobot_v3(tmp_path / "ds", [30] * 8, ["open the drawer", "press the button"] * 4)
    out, parts = tmp_path / "r.parquet", tmp_path / "r.parquet.parts"
    flags = dict(text_from_task=True, progress=False, part_frames=30, batch_size=2)
    result: dict = {}

    def relabel():
        try:
            result["run"] = relabel_dataset(_spec(model_dir), tmp_path / "ds", out, engine="ray",
                                            ray=RayOptions(actors=2), **flags)
        except BaseException as e:  # noqa: B036 (shown by the assertion below)
            result["error"] = e

    driver = threading.Thread(target=relabel)
    driver.start()

    def busy_actor():  # an actor that has started scoring: a part is written, more are under way
        if not list(parts.glob("part-*.parquet")):
            return None
        found = subprocess.run(["pgrep", "-f", r"MapWorker\(MapBatches\(PartActor\)\)"], capture_output=True,
                               text=True).stdout.split()
        return found and int(found[0])

    victim = _wait_for(busy_actor, 120, "an actor at work")
    os.kill(victim, signal.SIGKILL)
    written = len(list(parts.glob("part-*.parquet")))
    driver.join(180)
    assert "error" not in result, result.get("error")
    assert written < 8, "every part was written before the kill"
    index = pq.read_table(out).column("index").to_numpy()
    assert len(index) == 240 and len(np.unique(index)) == 240  # nothing lost, nothing twice
    relabel_dataset(_spec(model_dir), tmp_path / "ds", tmp_path / "one.parquet", **flags)
    assert filecmp.cmp(tmp_path / "one.parquet", out, shallow=False)
