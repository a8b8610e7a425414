"""Reading a dataset safely: paths stay inside its root, malformed metadata and bad values are named
errors or problems (never a traceback or a silent wrong sample), and every image mode reads right."""

import json
import os
import shutil
import struct
import warnings
import zlib

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image

from open_liv.data import DatasetError, open_dataset
from open_liv.data.base import read_image, resolve_inside
from open_liv.data.check import check_dataset

from .factories import CAMERA, write_lerobot_v3, write_lerobot_v21, write_plain_videos

V3_DATA = "data/chunk-000/file-000.parquet"
V3_EPISODES = "meta/episodes/chunk-000/file-000.parquet"


def problems(path) -> str:
    return "\n".join(map(str, check_dataset(path, samples=0).problems))


def edit_info(root, **changes):
    path = root / "meta/info.json"
    info = json.loads(path.read_text())
    info.update(changes)
    path.write_text(json.dumps(info))


def edit_parquet(path, column, change):
    table = pq.read_table(path)
    values = np.array(table.column(column).to_pylist(), dtype=np.float64)
    change(values)
    i = table.column_names.index(column)
    pq.write_table(table.set_column(i, column, pa.array(list(values), table.schema.field(i).type)), path)


@pytest.fixture(scope="module")
def v3_source(tmp_path_factory):
    """A written v3.0 dataset (2 episodes, one file each) that tests copy before they break it."""
    root = tmp_path_factory.mktemp("v3") / "ds"
    write_lerobot_v3(root, [5, 6], ["open drawer", "push"], max_episodes_per_file=None)
    return root


@pytest.fixture(scope="module")
def v21_source(tmp_path_factory):
    root = tmp_path_factory.mktemp("v21") / "ds"
    write_lerobot_v21(root, [4, 5], ["a", "b"])
    return root


@pytest.fixture
def v3(tmp_path, v3_source):
    return shutil.copytree(v3_source, tmp_path / "ds")


@pytest.fixture
def v21(tmp_path, v21_source):
    return shutil.copytree(v21_source, tmp_path / "ds")


def refused(root, match: str) -> str:
    with pytest.raises(DatasetError, match=match) as e:
        open_dataset(root)
    message = str(e.value)
    assert "\n" not in message and "Traceback" not in message
    return message


# --- 1. every path a dataset names lies inside its root -----------------------------------------------


def test_resolve_inside_returns_the_resolved_path_or_refuses(tmp_path):
    (tmp_path / "root/a").mkdir(parents=True)
    os.symlink(tmp_path / "root/a", tmp_path / "root/link")
    root = tmp_path / "root"
    assert resolve_inside(root, root / "link/x.parquet") == (root / "a/x.parquet").resolve()
    assert resolve_inside(root, root) == root.resolve()
    assert resolve_inside(root, root / "a/../a/y.mp4") == (root / "a/y.mp4").resolve()


def test_a_dataset_named_by_a_relative_path_reads(tmp_path, monkeypatch):
    write_lerobot_v3(tmp_path / "ds", [3, 4], ["a", "b"])
    monkeypatch.chdir(tmp_path)
    dataset = open_dataset("ds")  # root / relative, not root / root / relative
    assert not dataset.problems and dataset.read_frames(1, [0, 3]).shape[0] == 2
    with pytest.raises(DatasetError, match=r"resolves to .*outside the dataset root .*copy the files in"):
        resolve_inside(tmp_path / "root", tmp_path / "root/../rootless/x")  # a prefix of the name is not inside


@pytest.mark.parametrize("key", ["data_path", "video_path"])
def test_v3_template_that_climbs_out_of_the_root_is_refused(v3, key):
    outside = v3.parent / "elsewhere"
    shutil.copytree(v3, outside)  # the files exist out there: only the rule stops reading them
    template = json.loads((v3 / "meta/info.json").read_text())[key]
    edit_info(v3, **{key: "../elsewhere/" + template})
    message = refused(v3, "outside the dataset root")
    assert f"resolves to {(outside / template.split('/')[0]).resolve()}" in message
    assert key in message and "episode 0" in message and "copy the files in" in message


def test_v3_absolute_template_is_refused(v3):
    outside = shutil.copytree(v3, v3.parent / "elsewhere")
    edit_info(v3, data_path=str(outside) + "/data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
    refused(v3, f"resolves to {outside.resolve()}/data/.*outside the dataset root {v3.resolve()}")


@pytest.mark.parametrize("folder", ["data", f"videos/{CAMERA}", "meta/episodes"])
def test_v3_folder_linked_outside_the_root_is_refused(v3, folder):
    shutil.move(v3 / folder, v3.parent / "moved")
    os.symlink(v3.parent / "moved", v3 / folder)
    refused(v3, f"{v3 / folder}.* resolves to {(v3.parent / 'moved').resolve()}.*outside the dataset root")


def test_v3_meta_file_linked_outside_the_root_is_refused(v3):
    shutil.move(v3 / "meta/tasks.parquet", v3.parent / "tasks.parquet")
    os.symlink(v3.parent / "tasks.parquet", v3 / "meta/tasks.parquet")
    refused(v3, "tasks.parquet resolves to .*outside the dataset root")


def test_v3_links_that_stay_inside_the_root_are_read(v3):
    (v3 / "store").mkdir()
    for folder in ("data", f"videos/{CAMERA}"):
        shutil.move(v3 / folder, v3 / "store" / folder.replace("/", "_"))
        os.symlink(v3 / "store" / folder.replace("/", "_"), v3 / folder)
    ds = open_dataset(v3)
    assert ds.problems == [] and [e.length for e in ds.episodes] == [5, 6]
    assert ds.read_frames(1, [0, 5]).shape == (2, 48, 64, 3)


@pytest.mark.parametrize("key", ["data_path", "video_path"])
def test_v21_template_that_climbs_out_of_the_root_is_refused(v21, key):
    shutil.copytree(v21, v21.parent / "elsewhere")
    template = json.loads((v21 / "meta/info.json").read_text())[key]
    edit_info(v21, **{key: "../elsewhere/" + template})
    refused(v21, f"{key}.*resolves to .*elsewhere.*outside the dataset root")


def test_plain_video_outside_the_folder_is_refused(tmp_path):
    write_plain_videos(tmp_path / "v", [(6, "push", None, None)])
    shutil.move(tmp_path / "v/clip_0.mp4", tmp_path / "clip_0.mp4")
    (tmp_path / "v/annotations.jsonl").write_text(json.dumps({"video": "../clip_0.mp4", "text": "push"}) + "\n")
    refused(tmp_path / "v", r"annotations.jsonl: line 1: .*clip_0.mp4 resolves to .*outside the dataset root")


# --- 2. malformed metadata is a DatasetError naming the file and the fix --------------------------------


@pytest.mark.parametrize("key", ["data_path", "video_path"])
def test_info_json_without_a_path_template(v3, key):
    info = json.loads((v3 / "meta/info.json").read_text())
    del info[key]
    (v3 / "meta/info.json").write_text(json.dumps(info))
    refused(v3, f"info.json: no `{key}` path template")


@pytest.mark.parametrize("features, match", [
    (["a", "b"], "`features` must be an object"),
    ({CAMERA: "video"}, f"feature '{CAMERA}' must be an object"),
])
def test_info_json_features_of_the_wrong_type(v3, features, match):
    edit_info(v3, features=features)
    refused(v3, f"info.json: {match}")


@pytest.mark.parametrize("template, wrong", [("data/file-{0}.parquet", "0"), ("data/{camera}/file.parquet", "camera")])
def test_template_with_an_unknown_field(v3, template, wrong):
    edit_info(v3, data_path=template)
    message = refused(v3, "info.json: data_path .* cannot be filled")
    assert repr(template) in message and "{chunk_index}, {file_index}" in message and wrong in message


def test_v21_template_with_an_unknown_field(v21):
    edit_info(v21, video_path="videos/{camera}/episode_{episode_index:06d}.mp4")
    refused(v21, r"video_path .* cannot be filled .*\{episode_chunk\}, \{video_key\}, \{episode_index\}")


@pytest.mark.parametrize("fps", ["eighty", None, float("nan"), -5, [30]])
def test_fps_that_is_not_a_positive_number(v3, fps):
    edit_info(v3, fps=fps)
    message = refused(v3, "info.json: fps .* is not a positive number")
    assert f"fps {fps!r}" in message


def test_info_json_that_is_not_an_object(v3):
    (v3 / "meta/info.json").write_text("[1, 2]")
    refused(v3, "info.json: expected a JSON object")


@pytest.mark.parametrize("name, line, match", [
    ("tasks", '{"task": "a"}', r"tasks.jsonl: line 2: missing task_index"),
    ("tasks", '{"task_index": 1}', r"tasks.jsonl: line 2: missing task"),
    ("tasks", '{"task_index": 1, "ta', r"tasks.jsonl: line 2: not valid JSON .*cut short"),
    ("episodes", '{"episode_index": 1, "tasks": ["b"]}', r"episodes.jsonl: line 2: missing length"),
    ("episodes", '{"length": 5, "tasks": ["b"]}', r"episodes.jsonl: line 2: missing episode_index"),
    ("episodes", '{"episode_index": 1, "length": "five"}', r"episodes.jsonl: line 2: length 'five' is not an integer"),
    ("episodes", '{"episode_index": 1, "tasks": ["b"], "len', r"episodes.jsonl: line 2: not valid JSON .*cut short"),
    ("episodes", '[1, 5]', r"episodes.jsonl: line 2: expected a JSON object"),
])
def test_v21_jsonl_lines_name_the_file_and_line(v21, name, line, match):
    path = v21 / f"meta/{name}.jsonl"
    path.write_text(path.read_text().splitlines()[0] + "\n" + line + "\n")
    refused(v21, match)


@pytest.mark.parametrize("column", ["length", "data/file_index", f"videos/{CAMERA}/from_timestamp"])
def test_v3_episode_metadata_without_a_needed_column(v3, column):
    path = v3 / V3_EPISODES
    table = pq.read_table(path)
    pq.write_table(table.drop_columns([column]), path)
    refused(v3, f"{path}: missing columns \\[{column!r}\\]")


def test_v3_episode_metadata_with_an_empty_value(v3):
    path = v3 / V3_EPISODES
    table = pq.read_table(path)
    i = table.column_names.index("length")
    pq.write_table(table.set_column(i, "length", pa.array([5, None], pa.int64())), path)
    refused(v3, f"{path}: episode 1: no value for length")


# --- 3. timestamps that do not increase ----------------------------------------------------------------


def test_timestamps_that_go_back_name_the_episode_and_frame(v3):
    def swap(ts):  # episode 1 (rows 5..10): frames 3 and 4 swapped
        ts[8], ts[9] = ts[9], ts[8]
    edit_parquet(v3 / V3_DATA, "timestamp", swap)
    found = problems(v3)
    assert "episode 1: " in found and "timestamps do not increase: frame 4 at 0.3000 s after 0.4000 s" in found
    ds = open_dataset(v3)
    with pytest.raises(DatasetError, match="episode 1: .*timestamps do not increase: frame 4"):
        ds.read_frames(1, [2, 3, 4])
    assert ds.read_frames(0, [0, 4]).shape == (2, 48, 64, 3)  # the other episode reads as before


def test_non_finite_timestamps_are_a_problem(v3):
    edit_parquet(v3 / V3_DATA, "timestamp", lambda ts: ts.__setitem__(7, np.nan))
    assert "episode 1: " in (found := problems(v3)) and "timestamp is nan at frame 2" in found


# --- 4. NaN or inf in action and state ------------------------------------------------------------------


@pytest.mark.parametrize("column, value", [("action", np.nan), ("observation.state", np.inf)])
def test_non_finite_action_or_state_is_a_problem(v3, column, value):
    def poison(values):  # episode 1 (rows 5..10), frames 2 and 4
        values[7, -1] = values[9, 0] = value
    table = pq.read_table(v3 / V3_DATA)
    values = np.array(table.column(column).to_pylist(), dtype=np.float32)
    poison(values)
    i = table.column_names.index(column)
    flat = pa.FixedSizeListArray.from_arrays(pa.array(values.ravel(), pa.float32()), values.shape[1])
    pq.write_table(table.set_column(i, column, flat), v3 / V3_DATA)
    report = check_dataset(v3, samples=0)
    found = [str(p) for p in report.problems]
    assert len(found) == 1 and not report.ok, found
    assert found[0].startswith("episode 1: ") and f"{column} is {value} at frame 2" in found[0]
    assert V3_DATA in found[0]


# --- 5. images of every mode ----------------------------------------------------------------------------


def write_png(path, width, height, bit_depth, colour_type, samples: np.ndarray):
    """A PNG written by hand (Pillow cannot write 16-bit colour): one filter byte per row, then the samples."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    rows = samples.astype(">u2" if bit_depth == 16 else np.uint8).reshape(height, -1)
    raw = b"".join(b"\x00" + row.tobytes() for row in rows)
    header = struct.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw))
                     + chunk(b"IEND", b""))
    return path


GREY16 = np.array([[0, 255, 256, 0x1234, 0xFF00, 65535]], dtype=np.uint16)
GREY16_AS_8 = np.array([[0, 0, 1, 0x12, 0xFF, 255]], dtype=np.uint8)


def test_16_bit_grey_png_is_scaled_not_clipped(tmp_path):
    Image.fromarray(GREY16).save(tmp_path / "g.png")
    with Image.open(tmp_path / "g.png") as image:
        assert image.mode in ("I;16", "I")  # which one depends on the Pillow version
    got = read_image(tmp_path / "g.png")
    assert got.dtype == np.uint8 and got.shape == (1, 6, 3)
    np.testing.assert_array_equal(got, np.repeat(GREY16_AS_8[..., None], 3, axis=-1))
    hand = read_image(write_png(tmp_path / "h.png", 6, 1, 16, 0, GREY16))  # a 16-bit PNG from another writer
    np.testing.assert_array_equal(hand, got)


@pytest.mark.parametrize("mode, dtype", [("I;16", "<u2"), ("I;16B", ">u2")])
def test_16_bit_grey_tiff_is_scaled(tmp_path, mode, dtype):
    Image.frombytes(mode, (6, 1), GREY16.astype(dtype).tobytes()).save(tmp_path / "g.tif")
    np.testing.assert_array_equal(read_image(tmp_path / "g.tif")[..., 0], GREY16_AS_8)


def test_16_bit_pgm_opened_as_mode_i_is_scaled(tmp_path):
    path = tmp_path / "g.pgm"
    path.write_bytes(b"P5\n6 1\n65535\n" + GREY16.astype(">u2").tobytes())
    with Image.open(path) as image:
        assert image.mode in ("I", "I;16", "I;16B")
    np.testing.assert_array_equal(read_image(path)[..., 0], GREY16_AS_8)


def test_16_bit_rgb_png_keeps_the_high_byte(tmp_path):
    rgb = np.array([[[65535, 0x1234, 0], [256, 255, 0xABCD]]], dtype=np.uint16)
    got = read_image(write_png(tmp_path / "c.png", 2, 1, 16, 2, rgb))
    np.testing.assert_array_equal(got, (rgb >> 8).astype(np.uint8))


@pytest.mark.parametrize("mode, value", [("I", 70000), ("F", 0.5)])
def test_32_bit_int_and_float_images_are_refused_by_mode(tmp_path, mode, value):
    Image.new(mode, (4, 2), value).save(tmp_path / "x.tif")
    with pytest.raises(DatasetError, match=f"x.tif: image mode {mode!r} .* save it as 8-bit"):
        read_image(tmp_path / "x.tif")


def test_transparent_pixels_are_composited_onto_black(tmp_path):
    rgba = np.array([[[200, 100, 50, 255], [200, 100, 50, 128], [200, 100, 50, 0]]], dtype=np.uint8)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), [[[200, 100, 50], [100, 50, 25], [0, 0, 0]]])
    la = Image.fromarray(np.array([[[90, 255], [90, 0]]], dtype=np.uint8), "LA")
    la.save(tmp_path / "la.png")
    np.testing.assert_array_equal(read_image(tmp_path / "la.png"), [[[90, 90, 90], [0, 0, 0]]])


def test_palette_with_a_transparent_index_is_composited_without_a_warning(tmp_path):
    image = Image.new("P", (2, 1))
    image.putpalette([10, 20, 30, 200, 100, 50])
    image.putpixel((1, 0), 1)
    image.save(tmp_path / "p.png", transparency=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(read_image(tmp_path / "p.png"), [[[0, 0, 0], [200, 100, 50]]])


def test_opaque_rgba_reads_as_its_rgb(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    Image.fromarray(np.dstack([rgb, np.full((5, 7), 255, np.uint8)]), "RGBA").save(tmp_path / "o.png")
    np.testing.assert_array_equal(read_image(tmp_path / "o.png"), rgb)


@pytest.mark.parametrize("mode", ["L", "1", "CMYK", "YCbCr"])
def test_other_modes_convert_to_rgb(tmp_path, mode):
    image = Image.new("RGB", (4, 2), (255, 255, 255)).convert(mode)
    image.save(tmp_path / ("x.tif" if mode != "YCbCr" else "x.jpg"))
    got = read_image(tmp_path / ("x.tif" if mode != "YCbCr" else "x.jpg"))
    assert got.dtype == np.uint8 and got.shape == (2, 4, 3) and got.min() >= 250


def test_decompression_bomb_is_named_with_its_size(tmp_path, monkeypatch):
    Image.new("RGB", (20, 10)).save(tmp_path / "big.png")
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 50)  # 200 pixels: over twice the limit
    with pytest.raises(DatasetError, match=r"big.png: 200 pixels, over .*limit of 100; downscale it"):
        read_image(tmp_path / "big.png")


def test_image_between_one_and_two_bomb_limits_reads_under_warnings_as_errors(tmp_path, monkeypatch):
    Image.new("RGB", (20, 10), (1, 2, 3)).save(tmp_path / "large.png")
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 150)  # Pillow warns above 150, refuses above 300
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert read_image(tmp_path / "large.png")[0, 0].tolist() == [1, 2, 3]
