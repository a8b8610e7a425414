"""The LIV sampler: index rules, stack order, augmentations, seeds, sharding, bad episodes."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.utils.data import DataLoader

from open_liv.data import DatasetError, LIVSampler, SamplerConfig, draw_indices, draw_tcn_indices, open_dataset
from open_liv.data.sampler import prepare_frames
from open_liv.transforms import resize_shorter_and_crop

from .factories import write_epic, write_lerobot_v3, write_manifest


@settings(max_examples=300, deadline=None)
@given(n=st.integers(3, 400), seed=st.integers(0, 2**32 - 1), alpha=st.floats(0.5, 1.0))
def test_subclip_rule(n, seed, alpha):
    o0, og, ot, ot1, otext = draw_indices(n, "subclip", np.random.default_rng(seed), text_alpha=alpha)
    assert 0 <= o0 <= n - 3
    assert o0 + 1 <= og <= n - 1
    assert o0 <= ot <= og - 1 and ot1 == ot + 1
    assert max(math.floor(alpha * n) - 1, 0) <= otext <= n - 1


@settings(max_examples=200, deadline=None)
@given(n=st.integers(2, 400), seed=st.integers(0, 2**32 - 1))
def test_whole_episode_rule(n, seed):
    o0, og, ot, ot1, otext = draw_indices(n, "episode", np.random.default_rng(seed))
    assert o0 == 0 and og == otext == n - 1
    assert 0 <= ot <= n - 2 and ot1 == ot + 1


@settings(max_examples=200, deadline=None)
@given(n=st.integers(3, 400), seed=st.integers(0, 2**32 - 1))
def test_tcn_frames_sorted_and_distinct(n, seed):
    t0, t1, t2 = draw_tcn_indices(n, np.random.default_rng(seed))
    assert 0 <= t0 < t1 < t2 <= n - 1


def test_rules_cover_their_ranges():
    rng = np.random.default_rng(0)
    draws = np.array([draw_indices(10, "subclip", rng) for _ in range(5000)])
    assert set(draws[:, 0]) == set(range(0, 8)) and set(draws[:, 1]) == set(range(1, 10))
    assert set(draws[:, 4]) == {8, 9}  # floor(0.95 * 10) - 1 = 8
    with pytest.raises(ValueError, match="at least 3 frames"):
        draw_indices(2, "subclip", rng)


@pytest.fixture
def manifest(tmp_path):
    write_manifest(tmp_path / "m", [12, 9, 15, 10, 8, 11], ["open drawer", "push", "open drawer", "close",
                                                            "push", "open"])
    return open_dataset(tmp_path / "m")


def test_sample_layout_and_stack_order(manifest):
    sampler = LIVSampler(manifest, SamplerConfig(image_size=32, seed=1, sampling="subclip"))
    assert sampler.roles == ("o0", "og", "ot", "ot1", "otext")
    sample = next(iter(sampler))
    assert sample["frames"].shape == (5, 3, 32, 32) and sample["frames"].dtype == torch.uint8
    assert sample["reward"].item() == -1.0
    ep = sample["episode"]
    assert sample["text"] == manifest.episodes[ep].text
    frames = manifest.read_frames(ep, sample["indices"].tolist())
    expected = prepare_frames(frames, 32, "none", np.random.default_rng(0))
    assert torch.equal(sample["frames"], expected)  # [o0, og, ot, ot1, otext], in that order


def test_frames_resized_as_the_model_preprocesses(manifest):
    frames = manifest.read_frames(0, [0, 1])  # 48x64: shorter side to 32, centre crop
    out = prepare_frames(frames, 32, "none", np.random.default_rng(0))
    reference = resize_shorter_and_crop(torch.from_numpy(frames).permute(0, 3, 1, 2).float(), 32)
    assert (out.float() - reference).abs().max() <= 0.5  # only the rounding back to uint8


def test_rctraj_crop_is_shared_and_metaworld_is_per_frame():
    frame = np.random.default_rng(0).integers(0, 256, (1, 60, 80, 3), dtype=np.uint8)
    same = np.repeat(frame, 5, axis=0)
    shared = prepare_frames(same, 24, "rctraj", np.random.default_rng(3))
    assert all(torch.equal(shared[0], shared[i]) for i in range(5))
    per_frame = prepare_frames(same, 24, "metaworld", np.random.default_rng(3))
    assert not torch.equal(per_frame[0], per_frame[1])
    assert per_frame.shape == shared.shape == (5, 3, 24, 24)
    with pytest.raises(ValueError, match="unknown augmentation"):
        prepare_frames(same, 24, "blur", np.random.default_rng(0))


def test_tcn_frames_are_appended(manifest):
    sample = next(iter(LIVSampler(manifest, SamplerConfig(image_size=16, tcn=True))))
    assert sample["frames"].shape[0] == 8
    t = sample["indices"][5:].tolist()
    assert t == sorted(t) and len(set(t)) == 3


def take(sampler, k):
    stream = iter(sampler)
    return [next(stream) for _ in range(k)]


def test_seed_reproduces_samples(manifest):
    a = take(LIVSampler(manifest, SamplerConfig(image_size=16, seed=7, augment="rctraj")), 10)
    b = take(LIVSampler(manifest, SamplerConfig(image_size=16, seed=7, augment="rctraj")), 10)
    c = take(LIVSampler(manifest, SamplerConfig(image_size=16, seed=8, augment="rctraj")), 10)
    assert all(torch.equal(x["frames"], y["frames"]) and x["episode"] == y["episode"] for x, y in zip(a, b))
    assert any(not torch.equal(x["indices"], y["indices"]) for x, y in zip(a, c))


def test_rank_sharding_covers_episodes_once(manifest):
    seen = []
    for rank in range(3):
        sampler = LIVSampler(manifest, SamplerConfig(image_size=16), rank=rank, world_size=3)
        seen.append([s["episode"] for s in take(sampler, 2)])  # one epoch of a 2-episode shard
    flat = [e for shard in seen for e in shard]
    assert sorted(flat) == list(range(6))


def test_dataloader_workers_and_ranks_do_not_repeat(manifest):
    first_epoch = []
    for rank in range(3):  # 3 ranks x 2 workers = 6 streams owning one episode each
        sampler = LIVSampler(manifest, SamplerConfig(image_size=16, seed=3), rank=rank, world_size=3)
        stream = iter(DataLoader(sampler, batch_size=None, num_workers=2))
        mine = [next(stream)["episode"] for _ in range(4)]  # workers alternate: w0, w1, w0, w1
        assert mine[0] == mine[2] and mine[1] == mine[3]
        first_epoch += mine[:2]
    assert sorted(first_epoch) == list(range(6))


def test_fewer_episodes_than_streams_still_yields_distinct_streams(manifest):
    a = take(LIVSampler(manifest, SamplerConfig(image_size=16), rank=0, world_size=8), 5)
    b = take(LIVSampler(manifest, SamplerConfig(image_size=16), rank=1, world_size=8), 5)
    assert [x["indices"].tolist() for x in a] != [x["indices"].tolist() for x in b]


def test_broken_episode_raises_naming_it(tmp_path):
    write_manifest(tmp_path / "m", [6, 6, 6], ["a", "b", "c"])
    (tmp_path / "m/video_1/3.png").unlink()
    ds = open_dataset(tmp_path / "m")
    with pytest.raises(DatasetError, match=r"(?s)1 broken episode.*--skip-bad.*episode 1: .*video_1: frame 3 missing"):
        LIVSampler(ds, SamplerConfig(image_size=16))


def test_skip_bad_skips_counts_and_never_yields_it(tmp_path, caplog):
    write_manifest(tmp_path / "m", [6, 6, 2, 6], ["a", "b", "too short", "d"])
    for i in range(6):  # corrupt: found only when decoded
        (tmp_path / f"m/video_1/{i}.png").write_bytes(b"not a png")
    ds = open_dataset(tmp_path / "m")
    sampler = LIVSampler(ds, SamplerConfig(image_size=16, skip_bad=True, sampling="subclip"))
    assert list(sampler.skipped) == [2]  # too short for sub-clips, known up front
    samples = take(sampler, 30)
    assert {s["episode"] for s in samples} == {0, 3}
    assert 1 in sampler.skipped and "corrupt image" in sampler.skipped[1]
    assert "skipping" in caplog.text


def test_corrupt_frame_raises_without_skip_bad(tmp_path):
    write_manifest(tmp_path / "m", [6], ["a"])
    for i in range(6):
        (tmp_path / f"m/video_0/{i}.png").write_bytes(b"garbage")
    sampler = LIVSampler(open_dataset(tmp_path / "m"), SamplerConfig(image_size=16))
    with pytest.raises(DatasetError, match=r"video_0/\d\.png: corrupt image"):
        take(sampler, 1)


def test_truncated_video_raises_naming_the_file(tmp_path):
    write_lerobot_v3(tmp_path / "ds", [30], ["push"], max_episodes_per_file=None)
    video = next((tmp_path / "ds/videos").rglob("*.mp4"))
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 3])
    ds = open_dataset(tmp_path / "ds")
    sampler = LIVSampler(ds, SamplerConfig(image_size=16))
    with pytest.raises(DatasetError, match=r"file-000\.mp4"):
        take(sampler, 5)


def test_auto_sampling_is_the_originals_rule(manifest, tmp_path):
    """The original draws sub-clips for EPIC-KITCHENS only; its LIV-manifest (realrobot) data gets whole
    episodes."""
    assert LIVSampler(manifest, SamplerConfig(image_size=16)).rule == "episode"
    write_epic(tmp_path / "epic", [("P01", "P01_01", 6, "open microwave")])
    assert LIVSampler(open_dataset(tmp_path / "epic"), SamplerConfig(image_size=16)).rule == "subclip"
    for s in take(LIVSampler(manifest, SamplerConfig(image_size=16, seed=2)), 8):
        n = manifest.episodes[s["episode"]].length
        assert s["indices"].tolist()[:2] == [0, n - 1] and s["indices"].tolist()[4] == n - 1


def test_lerobot_uses_whole_episodes_by_default(tmp_path):
    write_lerobot_v3(tmp_path / "ds", [8, 9], ["a", "b"])
    sampler = LIVSampler(open_dataset(tmp_path / "ds"), SamplerConfig(image_size=16))
    assert sampler.rule == "episode"
    for s in take(sampler, 6):
        n = 8 if s["episode"] == 0 else 9
        assert s["indices"].tolist()[0] == 0 and s["indices"].tolist()[1] == n - 1
    sub = LIVSampler(open_dataset(tmp_path / "ds"), SamplerConfig(image_size=16, sampling="subclip"))
    assert sub.rule == "subclip"


def test_resume_continues_the_stream_exactly(manifest):
    resumed_sampler = LIVSampler(manifest, SamplerConfig(image_size=16, seed=4))
    resumed_sampler.resume(step=3, batch_size=4)
    rest = take(resumed_sampler, 4)
    assert [(s["episode"], s["indices"].tolist()) for s in rest] == \
        [(s["episode"], s["indices"].tolist()) for s in take(LIVSampler(manifest, SamplerConfig(
            image_size=16, seed=4)), 16)[12:]]


def test_resume_with_dataloader_workers(manifest):
    def batches(sampler, n):
        loader = iter(DataLoader(sampler, batch_size=2, num_workers=2))
        return [next(loader)["indices"].tolist() for _ in range(n)]

    full = batches(LIVSampler(manifest, SamplerConfig(image_size=16, seed=5)), 7)
    sampler = LIVSampler(manifest, SamplerConfig(image_size=16, seed=5))
    sampler.resume(step=3, batch_size=2)
    assert batches(sampler, 4) == full[3:]


def test_frame_cache_gives_the_same_samples(tmp_path):
    write_lerobot_v3(tmp_path / "ds", [8, 9, 7], ["a", "b", "a"])
    ds = open_dataset(tmp_path / "ds")
    plain = take(LIVSampler(ds, SamplerConfig(image_size=16, sampling="subclip", seed=3)), 12)
    cached_sampler = LIVSampler(ds, SamplerConfig(image_size=16, sampling="subclip", seed=3, cache_mb=64))
    cached = take(cached_sampler, 12)
    assert cached_sampler._cache is not None and len(cached_sampler._cache) == 3
    for a, b in zip(plain, cached):
        assert a["indices"].tolist() == b["indices"].tolist() and a["text"] == b["text"]
        assert torch.equal(a["frames"], b["frames"])
    too_small = LIVSampler(ds, SamplerConfig(image_size=16, cache_mb=0))
    take(too_small, 2)
    assert too_small._cache is None
    tiny_budget = LIVSampler(ds, SamplerConfig(image_size=256, cache_mb=1))  # 24 frames x 192 KiB > 1 MiB
    take(tiny_budget, 2)
    assert tiny_budget._cache is None


def _original_subclip(n, rng, alpha=0.95):
    """The sub-clip rule as it was before transitions per sample could be more than one."""
    start = int(rng.integers(0, n - 2))
    goal = int(rng.integers(start + 1, n))
    t = int(rng.integers(start, goal))
    return [start, goal, t, t + 1, int(rng.integers(max(int(alpha * n) - 1, 0), n))]


@pytest.mark.parametrize("seed", range(20))
def test_one_transition_per_sample_is_the_original_rule_draw_for_draw(seed):
    assert draw_indices(17, "subclip", np.random.default_rng(seed)).tolist() == _original_subclip(
        17, np.random.default_rng(seed))


@pytest.mark.parametrize("rule", ["subclip", "episode"])
def test_several_transitions_are_consecutive_frames_inside_the_clip(rule):
    rng = np.random.default_rng(3)
    for _ in range(2000):
        idx = draw_indices(9, rule, rng, pairs=4)
        o0, og, ot, ot1, otext, *rest = idx.tolist()
        window = [ot, ot1, *rest]
        assert window == list(range(ot, ot + 5))
        assert o0 <= ot and window[-1] <= og <= 8 and otext <= 8
    with pytest.raises(ValueError, match="4 transition\\(s\\) needs at least 6 frames; got 5"):
        draw_indices(5, "subclip", rng, pairs=4)
    with pytest.raises(ValueError, match="pairs must be >= 1"):
        draw_indices(9, "subclip", rng, pairs=0)
