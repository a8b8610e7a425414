"""Dataset readers: every format returns the frames that were written; formats are detected."""

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from open_liv.data import (
    DatasetError,
    EpicKitchensDataset,
    LeRobotDataset,
    ManifestDataset,
    PlainVideoDataset,
    detect_format,
    open_dataset,
)
from open_liv.data.video import probe

from .factories import (
    CAMERA,
    link_shared_epic_clip,
    nearest_frame,
    video_frames,
    write_epic,
    write_lerobot_v3,
    write_lerobot_v21,
    write_manifest,
    write_plain_videos,
)

LOSSY_TOLERANCE = 8.0  # mean absolute error (0-255) allowed for decoded h264/AV1 frames


def assert_decoded(got: np.ndarray, written: np.ndarray, indices) -> None:
    """Lossy frames: close to the written frame, and nearer to it than to any other frame."""
    for frame, i in zip(got, indices):
        assert np.abs(frame.astype(int) - written[i].astype(int)).mean() < LOSSY_TOLERANCE
        assert nearest_frame(frame, written) == i


@pytest.mark.parametrize("codec", ["libx264", "libsvtav1"])
def test_lerobot_v3_many_episodes_per_file(tmp_path, codec):
    lengths, tasks = [7, 12, 5, 9, 6], ["open drawer", "close drawer", "open drawer", "push", "push"]
    videos = write_lerobot_v3(tmp_path / "ds", lengths, tasks, codec=codec, max_episodes_per_file=2)
    ds = open_dataset(tmp_path / "ds")
    assert isinstance(ds, LeRobotDataset) and ds.format == "lerobot-v3.0" and ds.camera == CAMERA
    assert ds.problems == [] and ds.fps == 10
    assert [e.length for e in ds.episodes] == lengths and [e.text for e in ds.episodes] == tasks
    # three mp4s and three parquets: the later episodes sit at non-zero offsets inside their file
    assert len(list((tmp_path / "ds/videos").rglob("*.mp4"))) == 3
    assert len(list((tmp_path / "ds/data").rglob("*.parquet"))) == 3
    assert ds.video_time(1, 0) == pytest.approx(0.7)
    for k, n in enumerate(lengths):
        idx = [0, n // 2, n - 1, n // 2]
        assert_decoded(ds.read_frames(k, idx), videos[k], idx)
    state = ds.episodes[3].fields["state"]
    assert state.shape == (9, 4) and state[0, 0] == 3000 and ds.episodes[3].fields["action"][0, 0] == 3


def test_lerobot_v3_success_flags_and_frame_tasks(tmp_path):
    write_lerobot_v3(tmp_path / "ds", [4, 4], ["push", "push"], success=[True, False])
    ds = open_dataset(tmp_path / "ds")
    assert [e.success for e in ds.episodes] == [True, False]
    assert ds.text_at(0, 3) == "push"


def test_lerobot_v3_tasks_parquet_as_pandas_writes_it(tmp_path):
    write_lerobot_v3(tmp_path / "ds", [4, 4], ["a", "b"])
    schema = pq.read_schema(tmp_path / "ds/meta/tasks.parquet")
    assert b"pandas" in schema.metadata and set(schema.names) == {"task", "task_index"}
    # a file written by pandas<2 names the index column __index_level_0__: read that too
    import pyarrow as pa

    pq.write_table(pa.table({"task_index": [0, 1], "__index_level_0__": ["a", "b"]}),
                   tmp_path / "ds/meta/tasks.parquet")
    assert [e.text for e in open_dataset(tmp_path / "ds").episodes] == ["a", "b"]


def test_lerobot_v21_one_file_per_episode(tmp_path):
    lengths, tasks = [6, 9, 4], ["pick", "place", "pick"]
    videos = write_lerobot_v21(tmp_path / "ds", lengths, tasks)
    ds = open_dataset(tmp_path / "ds")
    assert ds.format == "lerobot-v2.1" and ds.problems == []
    assert [e.text for e in ds.episodes] == tasks
    for k, n in enumerate(lengths):
        assert_decoded(ds.read_frames(k, range(n)), videos[k], range(n))


def test_lerobot_unknown_camera_names_the_keys(tmp_path):
    write_lerobot_v3(tmp_path / "ds", [4], ["a"])
    with pytest.raises(DatasetError, match=f"unknown camera key 'top'; this dataset has {CAMERA}"):
        open_dataset(tmp_path / "ds", camera="top")


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_manifest_frames_are_exact(tmp_path, suffix):
    videos = write_manifest(tmp_path / "m", [5, 8], ["open drawer", "push button"], suffix=suffix)
    ds = open_dataset(tmp_path / "m")
    assert isinstance(ds, ManifestDataset) and ds.problems == []
    got = ds.read_frames(1, [7, 0, 3])
    if suffix == ".png":  # lossless
        assert np.array_equal(got, videos[1][[7, 0, 3]])
    for frame, i in zip(got, [7, 0, 3]):  # whatever the codec: exactly what PIL decodes from the file
        assert np.array_equal(frame, np.asarray(Image.open(tmp_path / f"m/video_1/{i}{suffix}").convert("RGB")))


def test_epic_layout_frames_are_exact_and_one_based(tmp_path):
    csv_path = write_epic(tmp_path / "epic", [("P01", "P01_11", 6, "open microwave"),
                                              ("P02", "P02_03", 4, "close fridge")], first_frame=100)
    ds = open_dataset(tmp_path / "epic")
    assert isinstance(ds, EpicKitchensDataset) and ds.problems == []
    assert [e.length for e in ds.episodes] == [6, 4] and ds.episodes[1].text == "close fridge"
    got = ds.read_frames(0, [0, 5])
    for frame, number in zip(got, [100, 105]):  # frame 0 of the clip is start_frame itself
        expected = np.asarray(Image.open(tmp_path / f"epic/P01/rgb_frames/P01_11/frame_{number:010d}.jpg"))
        assert np.array_equal(frame, expected)
    assert open_dataset(csv_path).format == "epic-kitchens"
    original = EpicKitchensDataset(csv_path, frame_offset=1)  # the original release's indexing
    assert np.array_equal(original.read_frames(0, [0])[0], ds.read_frames(0, [1])[0])


def test_epic_over_one_mp4_per_video(tmp_path):
    from open_liv.data.video import write_video

    frames = video_frames(30)
    write_video(tmp_path / "P01_11.mp4", frames, fps=10)
    (tmp_path / "ann.csv").write_text("participant_id,video_id,narration,start_frame,stop_frame\n"
                                      "P01,P01_11,open microwave,11,20\n")
    ds = EpicKitchensDataset(tmp_path / "ann.csv")
    assert ds.episodes[0].length == 10
    # EPIC frame 11 (1-based) is video frame 10
    assert_decoded(ds.read_frames(0, [0, 9]), frames, [10, 19])


def test_real_epic_frames_in_epic_layout(tmp_path, epic_frames):
    link_shared_epic_clip(tmp_path, epic_frames)
    ds = open_dataset(tmp_path)
    assert ds.episodes[0].length == 57 and ds.episodes[0].text == "open microwave"
    frames = ds.read_frames(0, [0, 56])
    assert frames.shape == (2, 256, 456, 3)
    assert np.array_equal(frames[1], np.asarray(Image.open(epic_frames[-1])))


@pytest.mark.parametrize("suffix,codec", [(".mp4", "libx264"), (".webm", "libvpx-vp9")])
def test_plain_videos_with_start_and_end(tmp_path, suffix, codec):
    videos = write_plain_videos(tmp_path / "v", [(20, "open drawer", 5, 15), (8, "push", None, None)],
                                suffix=suffix, codec=codec)
    ds = open_dataset(tmp_path / "v")
    assert isinstance(ds, PlainVideoDataset) and ds.problems == []
    assert [e.length for e in ds.episodes] == [10, 8]
    assert_decoded(ds.read_frames(0, [0, 9]), videos[0], [5, 14])
    assert_decoded(ds.read_frames(1, range(8)), videos[1], range(8))


def test_a_video_rewritten_at_the_same_path_is_read_anew(tmp_path):
    # open files are kept between reads; a dataset regenerated in place (same names) must not be
    # served from the old, unlinked file
    old = write_plain_videos(tmp_path / "v", [(8, "push", None, None)], seed=0)
    assert_decoded(open_dataset(tmp_path / "v").read_frames(0, range(8)), old[0], range(8))
    new = write_plain_videos(tmp_path / "v", [(8, "push", None, None)], seed=5)
    assert_decoded(open_dataset(tmp_path / "v").read_frames(0, range(8)), new[0], range(8))


def test_read_frames_keeps_order_and_decodes_repeats_once(tmp_path):
    write_manifest(tmp_path / "m", [6], ["a"])
    ds = open_dataset(tmp_path / "m")
    calls = []
    original = ds._read_unique
    ds._read_unique = lambda ep, idx: calls.append(list(idx)) or original(ep, idx)
    got = ds.read_frames(0, [4, 1, 4, 4, 0])
    assert calls == [[0, 1, 4]]
    assert np.array_equal(got[0], got[2]) and np.array_equal(got[0], got[3])
    with pytest.raises(DatasetError, match="has 6 frames; asked for frame 6"):
        ds.read_frames(0, [6])


def test_detect_format_and_override(tmp_path):
    write_manifest(tmp_path / "m", [4], ["a"])
    assert detect_format(tmp_path / "m") == "liv-manifest"
    assert detect_format(tmp_path / "m" / "manifest.csv") == "liv-manifest"
    assert open_dataset(tmp_path / "m", format="liv-manifest").format == "liv-manifest"
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="cannot tell the dataset format"):
        detect_format(tmp_path / "empty")
    with pytest.raises(DatasetError, match="no such file"):
        open_dataset(tmp_path / "nothing")
    with pytest.raises(DatasetError, match="unknown format"):
        open_dataset(tmp_path / "m", format="hdf5")


def test_probe_counts_frames(tmp_path):
    from open_liv.data.video import write_video

    duration = write_video(tmp_path / "a.mp4", video_frames(13), fps=10)
    info = probe(tmp_path / "a.mp4")
    assert info.frames == 13 and info.fps == 10 and duration == pytest.approx(1.3)


def test_open_dataset_passes_frame_offset_to_epic(tmp_path):
    write_epic(tmp_path / "epic", [("P01", "P01_11", 6, "open microwave")], first_frame=100)
    ds, late = open_dataset(tmp_path / "epic"), open_dataset(tmp_path / "epic", frame_offset=1)
    assert isinstance(late, EpicKitchensDataset) and late.frame_offset == 1
    for k in range(5):  # frame k read one late is frame k + 1
        assert np.array_equal(late.read_frames(0, [k])[0], ds.read_frames(0, [k + 1])[0])
    # one late, the clip's last frame is the file after stop_frame, which this clip does not have
    assert ds.problems == [] and "frame_0000000106.jpg missing" in str(late.problems[0])
    write_manifest(tmp_path / "m", [4], ["a"])
    with pytest.raises(DatasetError, match=r"frame_offset= applies to EPIC-KITCHENS datasets only \(this is "
                                           r"liv-manifest\)"):
        open_dataset(tmp_path / "m", frame_offset=1)
    assert open_dataset(tmp_path / "m", frame_offset=0).format == "liv-manifest"
