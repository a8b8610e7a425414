"""`liv data check`: a summary for good datasets, and each kind of problem reported with exit status 1."""

import json

import pyarrow as pa
import pyarrow.parquet as pq

from open_liv.cli import main
from open_liv.data.check import check_dataset

from .factories import (
    CAMERA,
    link_shared_epic_clip,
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
