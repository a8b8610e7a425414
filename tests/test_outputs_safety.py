"""What `liv reward`, `eval-reward`, `embed` and `report` write when things go wrong, and what their pages
say (issue 39): a full disk leaves no cut-short file and one message naming the file; an episode without
frames is a counted, reported skip; the report names the model and shows a dataset episode's success;
the value axis has room for its widest label. Every test here failed on the code before it, but the two
that check valid input comes out as before (a GIF is a GIF; no skip recorded where none happened)."""

import errno
import json
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from open_liv.cli import main

from .factories import CAMERA, video_frames, write_lerobot_v3

FULL = "while writing it; nothing cut short was left"


def _frame_folder(path: Path, n: int = 8) -> Path:
    from PIL import Image

    path.mkdir(parents=True)
    for i, frame in enumerate(video_frames(n)):
        Image.fromarray(frame).save(path / f"{i}.png")
    return path


def _page_data(page: str) -> dict:
    return json.loads(page.split("<script id='report-data' type='application/json'>")[1].split("</script>")[0])


def _no_file_at(path: Path) -> None:
    assert not path.exists(), f"{path} was left behind"
    assert not path.with_name(f".{path.name}.tmp").exists(), f"the temporary file of {path} was left behind"


# --- 1. a full disk -----------------------------------------------------------------------------------

def test_a_full_disk_while_writing_the_reward_gif_leaves_no_cut_short_gif(tiny_rn, tmp_path, monkeypatch):
    from PIL import Image

    from open_liv.scoring import score_video

    clip = _frame_folder(tmp_path / "clip")
    real_save = Image.Image.save

    def save(self, fp, format=None, **params):
        if str(fp).endswith(".gif") or str(format).upper() == "GIF":  # the GIF, not the PNG matplotlib writes
            with open(fp, "wb") as f:
                f.write(b"GIF89a\x40\x01")  # the first bytes made it to disk, then the disk was full
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_save(self, fp, format, **params)

    monkeypatch.setattr(Image.Image, "save", save)
    out = tmp_path / "out"
    with pytest.raises(OSError) as caught:
        score_video(tiny_rn, clip, out, text="move the block", animate=True)
    message = str(caught.value)
    assert str(out / "reward_curve.gif") in message and FULL in message, message
    assert caught.value.errno == errno.ENOSPC
    _no_file_at(out / "reward_curve.gif")
    assert (out / "values.csv").is_file() and (out / "reward_curve.png").is_file()  # written before, complete


def test_the_reward_gif_is_still_a_gif(tiny_rn, tmp_path):
    from PIL import Image

    from open_liv.scoring import score_video

    score_video(tiny_rn, _frame_folder(tmp_path / "clip"), tmp_path / "out", text="move the block", animate=True)
    with Image.open(tmp_path / "out" / "reward_curve.gif") as gif:
        assert gif.format == "GIF" and gif.n_frames == 8
    with Image.open(tmp_path / "out" / "reward_curve.png") as png:
        assert png.format == "PNG"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "reward_curve.gif", "reward_curve.png", "values.csv", "values.json"]


@pytest.mark.parametrize("where", ["episodes", "frames"])
def test_a_full_disk_in_embed_is_one_line_naming_the_file(tmp_path, monkeypatch, capsys, where):
    write_lerobot_v3(tmp_path / "d", [5, 6], ["open the drawer", "press the button"])
    if where == "episodes":  # pq.write_table: a Python OSError with its errno
        def write_table(table, where, *args, **kwargs):
            Path(where).write_bytes(b"PAR1\x15\x04")
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(pq, "write_table", write_table)
    else:  # the streaming writer: pyarrow's own OSError, whose errno is not set
        def write_table(self, table, *args, **kwargs):
            raise OSError("Error writing bytes to file. Detail: [errno 28] No space left on device")

        monkeypatch.setattr(pq.ParquetWriter, "write_table", write_table)
    out = tmp_path / "emb"
    assert main(["embed", "--data", str(tmp_path / "d"), "--out", str(out), "--model", "tiny-rn",
                 "--precision", "fp32"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and FULL in err and str(out / f"{where}.parquet") in err, err
    assert err.count(FULL) == 1
    for name in ("frames.parquet", "episodes.parquet"):
        _no_file_at(out / name)


def test_a_full_disk_writing_the_report_or_a_figure_names_it(tmp_path, monkeypatch):
    from open_liv.plots import confusion_heatmap
    from open_liv.report import EpisodeView, Series, write_report

    real_write_text = Path.write_text

    def write_text(self, text, *args, **kwargs):
        if self.name.endswith(".html.tmp"):
            real_write_text(self, text[:100], *args, **kwargs)
            raise OSError(errno.EDQUOT, "Disk quota exceeded")
        return real_write_text(self, text, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", write_text)
    episode = EpisodeView(name="e", task="t", length=3, frames=[np.zeros((8, 8, 3), np.uint8)] * 3, kept=[0, 1, 2],
                          series=[Series("text goal", [0.1, 0.2, 0.3])])
    with pytest.raises(OSError, match=FULL) as caught:
        write_report(tmp_path / "r.html", [episode], title="t")
    assert str(tmp_path / "r.html") in str(caught.value) and caught.value.errno == errno.EDQUOT
    _no_file_at(tmp_path / "r.html")

    import matplotlib.figure

    def savefig(self, fname, *args, **kwargs):
        Path(fname).write_bytes(b"\x89PNG")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", savefig)
    with pytest.raises(OSError, match=FULL) as caught:
        confusion_heatmap(np.eye(2), ["a", "b"], tmp_path / "confusion.png")
    assert str(tmp_path / "confusion.png") in str(caught.value)
    _no_file_at(tmp_path / "confusion.png")


# --- 2. an episode without frames ------------------------------------------------------------------------

def _write(root: Path, episodes) -> None:
    """A LeRobot v3 dataset of (frames, task, success) episodes, one video file each."""
    from open_liv.data.writer import LeRobotWriter

    writer = LeRobotWriter(root, fps=10, camera=CAMERA, state_dim=4, action_dim=2, success=True,
                           max_episodes_per_file=1)
    for frames, task, ok in episodes:
        n = len(frames)
        writer.add_episode(frames, task, state=np.zeros((n, 4), np.float32), action=np.zeros((n, 2), np.float32),
                           success=[ok and i == n - 1 for i in range(n)])
    writer.close()


def _empty_episode(root: Path, episode: int) -> None:
    """Set the episode's length in the metadata to 0 (a recording cut before its first frame)."""
    (path,) = (root / "meta" / "episodes").glob("*/*.parquet")
    table = pq.read_table(path)
    lengths = table.column("length").to_pylist()
    lengths[episode] = 0
    pq.write_table(table.set_column(table.schema.get_field_index("length"), "length", pa.array(lengths, pa.int64())),
                   path)


@pytest.fixture
def with_an_empty_episode(tmp_path):
    """Episode 1 (the only one of its task) has no frames; the reference is the same dataset without it."""
    eps = [(video_frames(6, seed=0), "open the drawer", True), (video_frames(7, seed=1), "lift the cup", True),
           (video_frames(8, seed=2), "open the drawer", False), (video_frames(5, seed=3), "press the button", True),
           (video_frames(6, seed=4), "press the button", False)]
    _write(tmp_path / "broken", eps)
    _empty_episode(tmp_path / "broken", 1)
    _write(tmp_path / "reference", eps[:1] + eps[2:])
    return tmp_path / "broken", tmp_path / "reference"


def test_eval_reward_skips_an_episode_without_frames_counts_and_says_it(tiny_rn, with_an_empty_episode, caplog,
                                                                          capsys):
    from open_liv.data import open_dataset
    from open_liv.evaluation import evaluate_dataset

    broken, reference = with_an_empty_episode
    dataset = open_dataset(broken)
    assert [ep.length for ep in dataset.episodes] == [6, 0, 8, 5, 6]
    with caplog.at_level("INFO", logger="open_liv"):
        result = evaluate_dataset(tiny_rn, dataset, progress=False)
    said = [r for r in caplog.records if r.name.startswith("open_liv") and "episode 1 has no frames" in r.getMessage()]
    assert said, [r.getMessage() for r in caplog.records]
    expected = evaluate_dataset(tiny_rn, open_dataset(reference), progress=False)
    assert result["skipped_episodes"] == 1 and result["episodes_without_frames"] == [1]
    assert result["episodes"] == expected["episodes"] == 4
    assert result["notes"] == ["episode 1 has no frames: skipped (1 of 5 episodes)"] + expected["notes"]
    skip = {"skipped_episodes", "episodes_without_frames", "notes", "curves"}
    assert {k: v for k, v in result.items() if k not in skip} == {k: v for k, v in expected.items() if k not in skip}
    assert "lift the cup" not in result["goals"]
    assert [c["episode"] for c in result["curves"]] == [0, 2, 3, 4]
    for got, want in zip(result["curves"], expected["curves"]):
        assert got["value_text"] == want["value_text"] and got["value_image"] == want["value_image"]

    out = broken.parent / "eval"  # the command: a line on stderr, the count in metrics.json and the printout
    assert main(["eval-reward", "--data", str(broken), "--out", str(out), "--model", "tiny-rn", "--precision",
                 "fp32"]) == 0
    captured = capsys.readouterr()
    assert "episode 1 has no frames: skipped" in captured.err and "Traceback" not in captured.err
    assert "skipped_episodes             1" in captured.out
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["skipped_episodes"] == 1 and metrics["episodes"] == 4 and metrics["episodes_without_frames"] == [1]
    assert main(["report", "--eval", str(out)]) == 0  # the report of it: the four scored episodes
    page = (out / "report.html").read_text()
    assert page.count("<tr class='episode'") == 4
    (row,) = re.findall(r"<tr data-key='skipped_episodes'>(.*?)</tr>", page)  # the metric's row, shown by its key
    assert "<code class='key'>skipped_episodes</code>" in row and row.endswith("<td>1</td>"), row


def test_a_dataset_whose_episodes_all_lack_frames_is_refused_by_number(tiny_rn, tmp_path):
    from open_liv.data import open_dataset
    from open_liv.evaluation import evaluate_dataset

    _write(tmp_path / "d", [(video_frames(4), "a", True)])
    _empty_episode(tmp_path / "d", 0)
    with pytest.raises(ValueError, match="no episode has frames .episode 0 has no frames.; nothing to evaluate"):
        evaluate_dataset(tiny_rn, open_dataset(tmp_path / "d"), progress=False)


def test_an_evaluation_without_empty_episodes_records_no_skip(tiny_rn, tmp_path):
    from open_liv.data import open_dataset
    from open_liv.evaluation import evaluate_dataset, format_evaluation

    write_lerobot_v3(tmp_path / "d", [5, 6], ["open the drawer", "press the button"], success=[True, True])
    result = evaluate_dataset(tiny_rn, open_dataset(tmp_path / "d"), progress=False)
    assert "skipped_episodes" not in result and "episodes_without_frames" not in result
    assert not any("skipped" in line for line in format_evaluation(result))


# --- 3. the report names the model ----------------------------------------------------------------------

def test_the_report_names_the_model_and_warns_of_random_weights(tiny_rn, tmp_path):
    from open_liv.report import report_from_video

    clip = _frame_folder(tmp_path / "clip")
    page = report_from_video(tiny_rn, clip, tmp_path / "a.html", text="move", model_name="runs/mw/final").read_text()
    head = page.split("<div class='top'>")[0]  # near the title
    assert "model: <b>runs/mw/final</b>" in head and "values are meaningless" not in page
    page = report_from_video(tiny_rn, clip, tmp_path / "b.html", text="move", model_name="tiny-rn",
                             random_weights=True).read_text()
    head = page.split("<div class='top'>")[0]
    assert "model: <b>tiny-rn</b>" in head and "random weights — values are meaningless" in head
    assert _page_data(page)["model"] == "tiny-rn" and _page_data(page)["random_weights"] is True


def test_the_report_of_an_evaluation_names_the_model_it_recorded(tiny_rn, tmp_path):
    from open_liv.data import open_dataset
    from open_liv.evaluation import evaluate_dataset
    from open_liv.report import report_from_evaluation
    from open_liv.scoring import save_evaluation

    write_lerobot_v3(tmp_path / "d", [5, 6], ["open the drawer", "press the button"], success=[True, True])
    dataset = open_dataset(tmp_path / "d")
    source = {"data": str(tmp_path / "d"), "camera": None, "frame_offset": 0, "image_size": tiny_rn.image_size}
    save_evaluation(evaluate_dataset(tiny_rn, dataset, progress=False), dataset, tmp_path / "e",
                    source={**source, "model": "tiny-rn", "random_weights": True})
    head = report_from_evaluation(tmp_path / "e", progress=False).read_text().split("<div class='top'>")[0]
    assert "model: <b>tiny-rn</b>" in head and "random weights — values are meaningless" in head
    head = report_from_evaluation(tmp_path / "e", tmp_path / "named.html", progress=False,
                                  model_name="weights/liv-rn50").read_text().split("<div class='top'>")[0]
    assert "model: <b>weights/liv-rn50</b>" in head
    save_evaluation(evaluate_dataset(tiny_rn, dataset, progress=False), dataset, tmp_path / "old", source=source)
    head = report_from_evaluation(tmp_path / "old", progress=False).read_text().split("<div class='top'>")[0]
    assert "model:" not in head  # an evaluation that records no model: nothing made up


# --- 4. success of a dataset episode ----------------------------------------------------------------------

def test_the_episode_table_shows_the_success_of_a_dataset_episode(tmp_path, capsys):
    write_lerobot_v3(tmp_path / "d", [5, 6], ["open the drawer", "press the button"], success=[True, False])
    write_lerobot_v3(tmp_path / "u", [5], ["open the drawer"])
    flags = {}
    for name, data, episode in (("ok", "d", 0), ("failed", "d", 1), ("unlabelled", "u", 0)):
        out = tmp_path / f"{name}.html"
        assert main(["report", "--data", str(tmp_path / data), "--episode", str(episode), "--model", "tiny-rn",
                     "--precision", "fp32", "--out", str(out)]) == 0
        flags[name] = out.read_text().split("<td class='flag'>")[1].split("</td>")[0]
    assert flags == {"ok": "✓", "failed": "✗", "unlabelled": "–"}


# --- 5. the value axis has room for its labels ------------------------------------------------------------

def test_the_value_axis_labels_keep_their_minus_sign(browser, tmp_path):
    """An untrained model's values differ in the 5th decimal ("-0.000043"): no label may start left of
    the chart, and both panels keep one time axis."""
    from open_liv.report import EpisodeView, Series, write_report

    rng = np.random.default_rng(0)
    frames = [np.zeros((8, 8, 3), np.uint8)] * 30
    pages = {}
    for name, base in (("small", 0.0613), ("negative", -0.0613), ("large", -123.4567)):
        values = base + 1e-5 * np.cumsum(rng.normal(size=30))
        ep = EpisodeView(name=name, task="t", length=30, frames=frames, kept=list(range(30)),
                         series=[Series("text goal", values)],
                         reward=Series("reward", np.diff(values), "#444444"))
        pages[name] = write_report(tmp_path / f"{name}.html", [ep], title=name)
    for name, page in pages.items():
        browser.get(page.as_uri())
        lefts = browser.execute_script(
            "return [...document.querySelectorAll('#chart text, #reward-chart text')]"
            ".map(t => [t.textContent, t.getBBox().x])")
        assert all(x >= 0 for _, x in lefts), (name, lefts)
        assert any(text.startswith("-") for text, _ in lefts)
        axes = browser.execute_script(
            "return ['chart', 'reward-chart'].map(id => +document.querySelector('#' + id + ' line:nth-of-type(2)')"
            ".getAttribute('x1'))")
        assert axes[0] == axes[1] >= 56
