"""`liv data check`: a summary for good datasets, and each kind of problem reported with exit status 1."""

import json

import pyarrow as pa
import pyarrow.parquet as pq

from open_liv.cli import main
from open_liv.data.check import check_dataset

from .factories import (
    CAMERA,
    link_shared_epic_clip,
    truncate_keeping_header,
    write_empty_lerobot,
    write_epic,
    write_lerobot_v3,
    write_lerobot_v21,
    write_manifest,
    write_plain_videos,
)


def run_check(capsys, *args):
    code = main(["data", "check", *map(str, args)])
    return code, capsys.readouterr().out


def test_good_datasets_of_every_format(tmp_path, capsys):
    write_lerobot_v3(tmp_path / "v3", [6, 8, 7], ["open drawer", "push", "open drawer"])
    write_lerobot_v21(tmp_path / "v21", [5, 6], ["a", "b"])
    write_manifest(tmp_path / "m", [5, 7], ["a", "b"])
    write_epic(tmp_path / "epic", [("P01", "P01_01", 6, "open microwave")])
    write_plain_videos(tmp_path / "v", [(12, "push", None, None)])
    for path, fmt in [("v3", "lerobot-v3.0"), ("v21", "lerobot-v2.1"), ("m", "liv-manifest"),
                      ("epic", "epic-kitchens"), ("v", "videos")]:
        code, out = run_check(capsys, tmp_path / path)
        assert code == 0, out
        assert f"format    {fmt}" in out and "OK        no problems found" in out
        assert "samples/s" in out and "frames/s" in out
    code, out = run_check(capsys, tmp_path / "v3", "--json")
    report = json.loads(out)
    assert report["ok"] and report["episodes"] == 3 and report["frames"] == 21 and report["unique_texts"] == 2
    assert report["camera"] == CAMERA and report["lengths"] == [6, 8, 7]
    assert report["decoded"] == "every frame of 3 episodes" and report["decoded_frames"] == 21


def test_summary_has_a_length_histogram(tmp_path):
    write_manifest(tmp_path / "m", [3, 4, 9, 9, 10], ["a", "b", "c", "d", "e"])
    lines = check_dataset(tmp_path / "m", samples=0).lines()
    assert any(line.lstrip().startswith("3-") and "#" in line for line in lines)
    assert "lengths   min 3, median 9, max 10" in lines


def test_real_epic_clip_with_a_one_line_csv(tmp_path, capsys, epic_frames):
    link_shared_epic_clip(tmp_path, epic_frames)
    code, out = run_check(capsys, tmp_path / "EPIC_100_validation.csv")
    assert code == 0, out
    assert "frames    57" in out


def problems(path, **kw):
    report = check_dataset(path, samples=0, **kw)
    assert not report.ok
    return "\n".join(str(p) for p in report.problems)


def test_missing_video_file(tmp_path, capsys):
    write_lerobot_v3(tmp_path / "ds", [5, 5, 5], ["a", "b", "c"], max_episodes_per_file=1)
    video = tmp_path / f"ds/videos/{CAMERA}/chunk-000/file-001.mp4"
    video.unlink()
    code, out = run_check(capsys, tmp_path / "ds")
    assert code == 1
    assert f"episode 1: {video}: video file missing" in out


def test_corrupt_and_truncated_video(tmp_path):
    write_lerobot_v3(tmp_path / "ds", [20, 20], ["a", "b"], max_episodes_per_file=1)
    video = tmp_path / f"ds/videos/{CAMERA}/chunk-000/file-001.mp4"
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
    assert "file-001.mp4" in problems(tmp_path / "ds")
    video.write_bytes(b"\x00" * 100)
    assert "file-001.mp4: corrupt or unreadable video" in problems(tmp_path / "ds")


def test_missing_and_corrupt_frame_files(tmp_path):
    write_manifest(tmp_path / "m", [6, 6], ["a", "b"])
    (tmp_path / "m/video_0/2.png").unlink()
    (tmp_path / "m/video_1/4.png").write_bytes(b"garbage")
    found = problems(tmp_path / "m")
    assert "episode 0: " in found and "frame 2 missing" in found
    assert "episode 1: " in found and "video_1/4.png: corrupt image" in found

    write_epic(tmp_path / "epic", [("P01", "P01_01", 6, "open microwave")], first_frame=100)
    (tmp_path / "epic/P01/rgb_frames/P01_01/frame_0000000103.jpg").unlink()
    assert "1 frame file(s) missing, first frame_0000000103.jpg" in problems(tmp_path / "epic")


def test_short_episodes_and_empty_text(tmp_path):
    write_manifest(tmp_path / "m", [2, 6, 6], ["a", "", "c"])
    found = problems(tmp_path / "m")
    assert "episode 0: " in found and "2 frame(s); the sampler needs at least 3" in found
    assert "episode 1: " in found and "empty or missing text" in found


def test_timestamps_that_do_not_match_fps(tmp_path):
    write_lerobot_v3(tmp_path / "ds", [6, 6], ["a", "b"], max_episodes_per_file=None)
    path = tmp_path / "ds/data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    ts = table.column("timestamp").to_numpy().copy()
    ts[8] += 0.05  # episode 1, frame 2
    table = table.set_column(table.column_names.index("timestamp"), "timestamp", pa.array(ts, pa.float32()))
    pq.write_table(table, path)
    found = problems(tmp_path / "ds")
    assert "episode 1: " in found and "timestamps do not match fps 10: frame 2 at 0.2500 s, expected 0.2000 s" in found


def test_video_at_another_rate_than_info_json(tmp_path):
    write_lerobot_v3(tmp_path / "ds", [6], ["a"])
    info_path = tmp_path / "ds/meta/info.json"
    info = json.loads(info_path.read_text())
    info["fps"] = 20
    info_path.write_text(json.dumps(info))
    found = problems(tmp_path / "ds")
    assert "video runs at 10 fps, meta/info.json says 20" in found
    assert "timestamps do not match fps 20" in found


def test_unknown_camera_key(tmp_path, capsys):
    write_lerobot_v3(tmp_path / "ds", [6], ["a"])
    code, out = run_check(capsys, tmp_path / "ds", "--camera", "observation.images.wrist")
    assert code == 1 and "unknown camera key 'observation.images.wrist'" in out


def test_plain_video_end_past_the_video(tmp_path):
    write_plain_videos(tmp_path / "v", [(10, "push", 0, 40)])
    assert "start/end 0..40 outside the video's 10 frames" in problems(tmp_path / "v")


def test_not_a_dataset(tmp_path, capsys):
    code, out = run_check(capsys, tmp_path)
    assert code == 1 and "cannot tell the dataset format" in out


def test_every_frame_is_decoded_by_default(tmp_path):
    # a PNG cut short keeps its header: PIL opens it, only decoding the pixels fails; frame 33 of a
    # 40-frame episode is neither its first, middle nor last frame, and lies past the first decode chunk
    write_manifest(tmp_path / "m", [8, 40, 8], ["a", "b", "c"])
    bad = tmp_path / "m/video_1/33.png"
    truncate_keeping_header(bad)
    report = check_dataset(tmp_path / "m", samples=0)
    assert not report.ok
    assert [str(p) for p in report.problems] == [f"episode 1: {bad}: corrupt image (image file is truncated)"]
    assert report.decoded == "every frame of 3 episodes"
    assert any(line.startswith("decode    ") and "frames/s (every frame of 3 episodes)" in line
               for line in report.lines())
    assert report.to_dict()["decoded"] == "every frame of 3 episodes"

    bad.write_bytes((tmp_path / "m/video_1/32.png").read_bytes())  # repaired: every frame decodes
    report = check_dataset(tmp_path / "m", samples=0)
    assert report.ok and report.decoded_frames == 56 and report.decoded_frames_per_s > 0


def test_sample_decodes_every_frame_of_some_episodes_and_says_so(tmp_path):
    write_manifest(tmp_path / "m", [8, 40, 8], ["a", "b", "c"])
    truncate_keeping_header(tmp_path / "m/video_1/33.png")
    # two of three episodes, evenly spread: the first and the last; episode 1 gets first/middle/last only
    report = check_dataset(tmp_path / "m", samples=0, sample=2)
    rest = "every frame of 2 of 3 episodes (--sample 2), first/middle/last frame of the rest"
    assert report.ok and report.decoded == rest and report.decoded_frames == 8 + 3 + 8
    assert any(line.startswith("decode    ") and line.endswith(f"frames/s ({rest})") for line in report.lines())
    report = check_dataset(tmp_path / "m", samples=0, sample=3)
    assert not report.ok and "video_1/33.png: corrupt image" in str(report.problems[0])
    assert report.decoded == "every frame of 3 episodes"
    report = check_dataset(tmp_path / "m", samples=0, sample=0)
    assert report.decoded == "first/middle/last frame of each of 3 episodes (--sample 0)"
    # a header that does not read is still found in an episode that is not fully decoded
    (tmp_path / "m/video_1/30.png").write_bytes(b"garbage")
    assert "video_1/30.png: corrupt image" in problems(tmp_path / "m", sample=1)


def test_decode_progress_bar(tmp_path, capsys):
    write_manifest(tmp_path / "m", [5, 7], ["a", "b"])
    assert check_dataset(tmp_path / "m", samples=0, progress=True).ok
    assert "12/12" in capsys.readouterr().err


def test_a_dataset_without_episodes_is_a_problem(tmp_path, capsys):
    # annotations.jsonl without a line: the cheapest empty dataset
    (tmp_path / "v").mkdir()
    (tmp_path / "v/annotations.jsonl").write_text("")
    assert f"{tmp_path / 'v'}: no episodes" in problems(tmp_path / "v")
    # what `--episodes 0` writes: a LeRobot dataset closed with no episode
    write_empty_lerobot(tmp_path / "lr")
    code, out = run_check(capsys, tmp_path / "lr")
    assert code == 1 and f"{tmp_path / 'lr'}: no episodes" in out
    # a manifest with its header and no row is refused when opened
    (tmp_path / "m").mkdir()
    (tmp_path / "m/manifest.csv").write_text("directory,text,num_frames\n")
    assert "manifest.csv: needs columns directory, text, num_frames (no rows)" in problems(tmp_path / "m")


def test_epic_frame_offset_reads_one_frame_late(tmp_path):
    write_epic(tmp_path / "epic", [("P01", "P01_01", 6, "open microwave")], first_frame=100)
    assert check_dataset(tmp_path / "epic", samples=0).ok
    # the original release's indexing reads frames 101..106 for a clip of 100..105: 106 is not there
    found = problems(tmp_path / "epic", frame_offset=1)
    assert "frame_0000000106.jpg" in found
