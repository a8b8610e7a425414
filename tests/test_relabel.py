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

    def dies_on_the_third_batch_of_chunks(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(relabel_module, "encode_frames", dies_on_the_third_batch_of_chunks)
    with pytest.raises(KeyboardInterrupt):
        relabel_dataset(tiny_rn, tmp_path / "data", tmp_path / "r.parquet", text="push", progress=False)
    parts = tmp_path / "r.parquet.parts"
    assert sorted(p.name for p in parts.iterdir()) == ["manifest.json", "part-00000.parquet"]  # no partial file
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
    # the finished part was not computed again: of the 5 groups of chunks (part 0: 2, part 1: 2 (the
    # one-frame episode shares a group with the next chunk), part 2: 1) 3 remained
    assert calls["n"] == -100 + 3
    assert pq.read_table(tmp_path / "r.parquet").equals(pq.read_table(tmp_path / "whole.parquet"))


def test_bad_input_gets_clear_errors(tiny_rn, tmp_path):
    write_manifest(tmp_path / "data", [3], ["push"])
    out = tmp_path / "r.parquet"
    with pytest.raises(ValueError, match="either text_from_task"):
        relabel_dataset(tiny_rn, tmp_path / "data", out)
    with pytest.raises(ValueError, match="either text_from_task"):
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
    assert main(["relabel", "--data", str(tmp_path / "data"), "--text-from-task", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out}: {sum(LENGTHS) - 3} transitions of 3 episodes ({sum(LENGTHS)} frames" in printed
    assert pq.read_table(out).num_rows == sum(LENGTHS)
    frames = video_frames(4, 32, 32)
    np.savez(tmp_path / "b.npz", obs=frames, episode=np.zeros(4, int))
    assert main(["relabel", "--data", str(tmp_path / "b.npz"), "--text", "push", "--frame-offset", "1",
                 "--out", str(out)]) == 1
    assert "--camera and --frame-offset apply to datasets" in capsys.readouterr().err
