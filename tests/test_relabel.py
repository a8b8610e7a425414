"""`liv relabel`: per-transition rewards of a dataset or replay buffer, chunked, resumable, exact."""

import numpy as np
import pyarrow.parquet as pq
import pytest

from open_liv import relabelling as relabel_module
from open_liv.cli import main
from open_liv.relabelling import ReplayBuffer, relabel_dataset
from open_liv.reward import RewardModel

from .factories import video_frames, write_manifest

LENGTHS, TEXTS = [7, 1, 12], ["push the button", "open the drawer", "push the button"]


@pytest.fixture
def small_chunks(monkeypatch):
    """Chunks of 4 frames and parts of 6 rows: every boundary case on a tiny dataset."""
    monkeypatch.setattr(relabel_module, "CHUNK_FRAMES", 4)
    monkeypatch.setattr(relabel_module, "PART_FRAMES", 6)


def _expected(model, videos, texts, units="similarity"):
    rows = []
    for k, (frames, text) in enumerate(zip(videos, texts)):
        rewards = RewardModel(model, text=text, units=units).rewards(frames)
        rows += [(k, i, float(r)) for i, r in enumerate(rewards)] + [(k, len(frames) - 1, None)]
    return rows


def _read(path):
    table = pq.read_table(path).to_pydict()
    return list(zip(table["episode"], table["frame"], table["reward"])), table


def _assert_rows(got, expected):
    assert [(e, f) for e, f, _ in got] == [(e, f) for e, f, _ in expected]
    assert [r is None for *_, r in got] == [r is None for *_, r in expected]
    np.testing.assert_allclose([r for *_, r in got if r is not None], [r for *_, r in expected if r is not None],
                               atol=1e-5)


def test_dataset_rewards_match_the_reward_model_across_chunks(tiny_rn, tmp_path, small_chunks):
    videos = write_manifest(tmp_path / "data", LENGTHS, TEXTS)
    result = relabel_dataset(tiny_rn, tmp_path / "data", tmp_path / "r.parquet", text_from_task=True,
                             units="value", progress=False)
    got, table = _read(tmp_path / "r.parquet")
    _assert_rows(got, _expected(tiny_rn, videos, TEXTS, units="value"))
    assert table["text"] == [t for n, t in zip(LENGTHS, TEXTS) for _ in range(n)]
    assert result["transitions"] == sum(LENGTHS) - len(LENGTHS) and result["frames"] == sum(LENGTHS)
    assert not (tmp_path / "r.parquet.parts").exists()


def test_replay_buffer_npz_is_memory_mapped_and_keeps_row_indices(tiny_rn, tmp_path, small_chunks):
    videos = [video_frames(n, 48, 64, seed=k) for k, n in enumerate(LENGTHS)]
    obs = np.concatenate(videos)
    ids = np.concatenate([np.full(n, k * 10 + 3) for k, n in enumerate(LENGTHS)])
    task = np.concatenate([[t] * n for n, t in zip(LENGTHS, TEXTS)])
    np.savez(tmp_path / "buffer.npz", obs=obs, episode=ids, task=task)
    np.savez_compressed(tmp_path / "packed.npz", obs=obs.transpose(0, 3, 1, 2), episode=ids, task=task)  # (N,3,H,W)
    assert isinstance(ReplayBuffer(tmp_path / "buffer.npz").obs, np.memmap)
    expected = [(k * 10 + 3, f, r) for k, f, r in _expected(tiny_rn, videos, TEXTS)]
    for name in ("buffer", "packed"):
        relabel_dataset(tiny_rn, tmp_path / f"{name}.npz", tmp_path / f"{name}.parquet", text_from_task=True,
                        progress=False)
        got, table = _read(tmp_path / f"{name}.parquet")
        _assert_rows(got, expected)
        assert table["row"] == list(range(len(obs)))


def test_a_killed_run_resumes_to_the_same_file(tiny_rn, tmp_path, small_chunks, monkeypatch):
    write_manifest(tmp_path / "data", LENGTHS, TEXTS)
    relabel_dataset(tiny_rn, tmp_path / "data", tmp_path / "whole.parquet", text="push", progress=False)
    calls = {"n": 0}
    real = relabel_module.encode_frames

    def dies_on_the_third_group_of_chunks(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(relabel_module, "encode_frames", dies_on_the_third_group_of_chunks)
    with pytest.raises(KeyboardInterrupt):
        relabel_dataset(tiny_rn, tmp_path / "data", tmp_path / "r.parquet", text="push", progress=False)
    parts = tmp_path / "r.parquet.parts"
    # claimed (the marker), the settings record and the finished part: no partial file
    assert sorted(p.name for p in parts.iterdir()) == [".open_liv_job", "manifest.json", "part-00000.parquet"]
    with pytest.raises(ValueError, match="unfinished relabelling with other settings"):
        relabel_dataset(tiny_rn, tmp_path / "data", tmp_path / "r.parquet", text="open", progress=False)
    precision = tiny_rn.precision
    tiny_rn.precision = "bf16" if precision == "fp32" else "fp32"
    try:  # another numeric path would mix rewards of two precisions in one file
        with pytest.raises(ValueError, match="unfinished relabelling with other settings"):
            relabel_dataset(tiny_rn, tmp_path / "data", tmp_path / "r.parquet", text="push", progress=False)
    finally:
        tiny_rn.precision = precision
    calls["n"] = -100
    relabel_dataset(tiny_rn, tmp_path / "data", tmp_path / "r.parquet", text="push", progress=False)
    # the finished part was not computed again: of the 5 groups of chunks (part 0, episode 0: 2; part 1,
    # whole episodes too: 3, the one-frame episode sharing a group with the next chunk) 3 remained
    assert calls["n"] == -100 + 3
    assert pq.read_table(tmp_path / "r.parquet").equals(pq.read_table(tmp_path / "whole.parquet"))


def test_bad_input_gets_clear_errors(tiny_rn, tmp_path):
    write_manifest(tmp_path / "data", [3], ["push"])
    out = tmp_path / "r.parquet"
    with pytest.raises(ValueError, match="give one goal: text_from_task"):
        relabel_dataset(tiny_rn, tmp_path / "data", out)
    with pytest.raises(ValueError, match="give one goal: text_from_task"):
        relabel_dataset(tiny_rn, tmp_path / "data", out, text="push", text_from_task=True)
    with pytest.raises(ValueError, match="empty"):
        relabel_dataset(tiny_rn, tmp_path / "data", out, text=" ")
    with pytest.raises(ValueError, match=r"give a \.parquet file"):
        relabel_dataset(tiny_rn, tmp_path / "data", tmp_path / "r.csv", text="push")
    frames = video_frames(4, 32, 32)
    np.savez(tmp_path / "no_task.npz", obs=frames, episode=np.zeros(4, int))
    with pytest.raises(ValueError, match="no task array"):
        relabel_dataset(tiny_rn, tmp_path / "no_task.npz", out, text_from_task=True)
    np.savez(tmp_path / "no_obs.npz", frames=frames, episode=np.zeros(4, int))
    with pytest.raises(ValueError, match=r"no_obs.npz: a replay buffer needs arrays obs and episode.*"
                                         r"missing \['obs'\]"):
        relabel_dataset(tiny_rn, tmp_path / "no_obs.npz", out, text="push")
    np.savez(tmp_path / "mixed.npz", obs=frames, episode=np.zeros(4, int), task=["a", "a", "b", "b"])
    with pytest.raises(ValueError, match=r"episode 0 \(rows 0..3\) has 2 different tasks"):
        relabel_dataset(tiny_rn, tmp_path / "mixed.npz", out, text_from_task=True)
    np.savez(tmp_path / "float.npz", obs=frames.astype(np.float32), episode=np.zeros(4, int))
    with pytest.raises(ValueError, match="obs must be uint8"):
        relabel_dataset(tiny_rn, tmp_path / "float.npz", out, text="push")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(ValueError, match="junk.npz: not a readable .npz"):
        relabel_dataset(tiny_rn, tmp_path / "junk.npz", out, text="push")
    assert not out.exists()


def test_cli_relabel(tmp_path, capsys):
    write_manifest(tmp_path / "data", LENGTHS, TEXTS)
    out = tmp_path / "labels" / "r.parquet"
    assert main(["relabel", "--model", "tiny-rn",
                 "--data", str(tmp_path / "data"), "--text-from-task", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out}: {sum(LENGTHS) - 3} transitions of 3 episodes ({sum(LENGTHS)} frames" in printed
    assert pq.read_table(out).num_rows == sum(LENGTHS)
    frames = video_frames(4, 32, 32)
    np.savez(tmp_path / "b.npz", obs=frames, episode=np.zeros(4, int))
    assert main(["relabel", "--model", "tiny-rn",
                 "--data", str(tmp_path / "b.npz"), "--text", "push", "--frame-offset", "1",
                 "--out", str(out)]) == 1
    assert "--camera and --frame-offset apply to datasets" in capsys.readouterr().err


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_liv_reward_and_liv_relabel_give_the_same_rows_on_a_lerobot_episode(tiny_rn, tmp_path, capsys, version):
    """One reward convention: values.csv's next.reward at row t and the relabelled dataset's next.reward
    at frame_index t are both S(t+1) - S(t), the last frame has none in both, and the relabelled file
    joins on the dataset's own `index` with pyarrow alone."""
    import csv
    import json

    import pyarrow as pa

    from open_liv.relabelling import reward_metadata

    from .factories import write_lerobot_v3, write_lerobot_v21

    lengths, tasks = [6, 9, 7], ["open the drawer", "press the button", "open the drawer"]
    (write_lerobot_v3 if version == "v3.0" else write_lerobot_v21)(tmp_path / "ds", lengths, tasks)
    tiny_rn.save_pretrained(tmp_path / "model")
    model = ["--model", str(tmp_path / "model"), "--precision", "fp32"]
    assert main(["relabel", "--model", "tiny-rn",
                 "--data", str(tmp_path / "ds"), "--text-from-task", "--units", "value",
                 "--out", str(tmp_path / "r.parquet"), *model]) == 0
    assert main(["reward", "--model", "tiny-rn", "--data", str(tmp_path / "ds"), "--episode", "1", "--units", "value",
                 "--out", str(tmp_path / "one"), *model]) == 0
    assert 'goal: the episode\'s own instruction "press the button"' in capsys.readouterr().out
    with open(tmp_path / "one" / "values.csv") as f:
        rows = list(csv.DictReader(f))
    relabelled = pq.read_table(tmp_path / "r.parquet")
    assert relabelled.column_names == ["index", "episode_index", "frame_index", "next.reward", "text"]
    mine = relabelled.filter(pa.compute.equal(relabelled["episode_index"], 1)).to_pydict()
    assert mine["frame_index"] == list(range(9)) == [int(r["frame"]) for r in rows]
    assert mine["next.reward"][-1] is None and rows[-1]["next.reward_text"] == ""
    np.testing.assert_allclose([float(r["next.reward_text"]) for r in rows[:-1]], mine["next.reward"][:-1],
                               atol=2e-5)
    # dataset-native: joins the dataset's data files on `index`, with pyarrow alone
    data = pa.concat_tables([pq.read_table(p) for p in sorted((tmp_path / "ds" / "data").rglob("*.parquet"))])
    keys = ["index", "episode_index", "frame_index"]
    joined = data.select([*keys, "timestamp"]).join(relabelled.select(["index", "next.reward"]), "index")
    assert joined.num_rows == sum(lengths)
    joined = joined.sort_by("index").to_pydict()
    expected = relabelled.sort_by("index").to_pydict()
    assert [joined[k] for k in keys] == [expected[k] for k in keys]
    assert joined["next.reward"] == expected["next.reward"]
    meta = reward_metadata(tmp_path / "r.parquet")
    assert meta["reward_convention"] == json.loads((tmp_path / "one" / "values.json").read_text())["reward_convention"]
    assert meta["units"] == "value" and meta["gamma"] == pytest.approx(0.98) and meta["reward_column"] == "next.reward"
    assert meta["goal"]["kind"] == "episode instruction" and meta["model"]["arch"] == "tiny-rn"
    assert len(meta["model"]["weights_sha256"]) == 24 and meta["source"]["format"] == f"lerobot-{version}"


@pytest.mark.parametrize("version", ["v3.0", "v2.1"])
def test_relabel_into_a_new_lerobot_dataset(tiny_rn, tmp_path, version):
    """--into: a dataset of the same version with next.reward as a feature, videos linked, read back by
    open-liv's reader, the rewards equal to the side file's, nothing written into the source."""
    import json
    import os

    from open_liv.data import open_dataset
    from open_liv.relabelling import reward_metadata

    from .factories import write_lerobot_v3, write_lerobot_v21

    lengths, tasks = [6, 9, 7], ["open the drawer", "press the button", "open the drawer"]
    (write_lerobot_v3 if version == "v3.0" else write_lerobot_v21)(tmp_path / "ds", lengths, tasks)
    (tmp_path / "ds" / "meta" / "stats.json").write_text(json.dumps({"action": {"min": [0.0], "max": [2.0]}}))
    before = sorted(str(p.relative_to(tmp_path / "ds")) for p in (tmp_path / "ds").rglob("*"))
    relabel_dataset(tiny_rn, tmp_path / "ds", tmp_path / "r.parquet", into=tmp_path / "new", text="open the drawer",
                    progress=False)
    assert sorted(str(p.relative_to(tmp_path / "ds")) for p in (tmp_path / "ds").rglob("*")) == before
    assert not list(tmp_path.glob(".*tmp")) and not list(tmp_path.glob("*.parts"))
    info = json.loads((tmp_path / "new" / "meta" / "info.json").read_text())
    assert info["codebase_version"] == version
    assert info["features"]["next.reward"] == {"dtype": "float32", "shape": [1], "names": None}
    stats = json.loads((tmp_path / "new" / "meta" / "stats.json").read_text())
    assert stats["action"] == {"min": [0.0], "max": [2.0]} and stats["next.reward"]["count"] == [sum(lengths)]
    assert set(stats["next.reward"]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    source, new = open_dataset(tmp_path / "ds"), open_dataset(tmp_path / "new")
    assert not new.problems and [e.length for e in new.episodes] == lengths
    from open_liv.data.check import check_dataset

    assert check_dataset(tmp_path / "new", samples=0, progress=False).ok
    side = pq.read_table(tmp_path / "r.parquet").to_pydict()
    for k, ep in enumerate(new.episodes):
        rewards = ep.fields["reward"]
        assert rewards[-1] == 0.0 and np.isfinite(rewards).all()  # the last frame starts no transition
        expected = [r for e, r in zip(side["episode_index"], side["next.reward"]) if e == k]
        np.testing.assert_array_equal(rewards[:-1], np.array(expected[:-1], np.float32))
        np.testing.assert_array_equal(new.read_frames(k, range(ep.length)), source.read_frames(k, range(ep.length)))
    for video in (tmp_path / "ds" / "videos").rglob("*.mp4"):
        copy = tmp_path / "new" / video.relative_to(tmp_path / "ds")
        assert not copy.is_symlink() and os.stat(copy).st_ino != os.stat(video).st_ino  # copied: independent
        assert copy.read_bytes() == video.read_bytes()
    data_file = next((tmp_path / "new" / "data").rglob("*.parquet"))
    assert reward_metadata(data_file)["goal"] == {"kind": "text", "text": "open the drawer", "image": None,
                                                  "image_sha256": None}
    with pytest.raises(ValueError, match="already exists"):
        relabel_dataset(tiny_rn, tmp_path / "ds", into=tmp_path / "new", text="x", progress=False)
    with pytest.raises(ValueError, match="lies inside the dataset it relabels"):
        relabel_dataset(tiny_rn, tmp_path / "ds", tmp_path / "ds" / "data" / "chunk-000" / "r.parquet", text="x",
                        progress=False)


def test_relabel_with_an_image_goal_and_into_refused_for_other_formats(tiny_rn, tmp_path):
    videos = write_manifest(tmp_path / "data", [5, 4], ["push", "pull"])
    goal = videos[0][-1]
    relabel_dataset(tiny_rn, tmp_path / "data", tmp_path / "r.parquet", goal_image=goal, progress=False)
    got = pq.read_table(tmp_path / "r.parquet").to_pydict()
    assert got["reward"][:4] == pytest.approx(list(RewardModel(tiny_rn, image=goal).rewards(videos[0])), abs=1e-5)
    assert got["episode"][:5] == [0] * 5 and got["reward"][4] is None
    from open_liv.relabelling import reward_metadata

    assert reward_metadata(tmp_path / "r.parquet")["goal"]["kind"] == "image"
    with pytest.raises(ValueError, match="^into writes a LeRobot dataset.*liv-manifest.*: use out FILE.parquet"):
        relabel_dataset(tiny_rn, tmp_path / "data", into=tmp_path / "new", text="push", progress=False)
