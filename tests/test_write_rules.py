"""The folder and file rules (issue 49): no file the project writes follows a link it did not make; no
command replaces a file it did not write, or writes inside a dataset it reads. Each test failed on the
code before it, but the ones that check that the project's own files are still replaced."""

import errno
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from open_liv import jobs
from open_liv.cli import main

from .factories import video_frames, write_lerobot_v3, write_manifest

OUTSIDE = '{"mine": "keep me"}\n'


def _outside(tmp_path: Path) -> Path:
    """A file of the user's outside the output folder, which no link may lead a write to."""
    path = tmp_path / "elsewhere" / "precious.json"
    path.parent.mkdir(exist_ok=True)
    path.write_text(OUTSIDE)
    return path


def _no_traceback(err: str) -> None:
    """One error line, last (after the library's notes, such as tiny-rn's random weights)."""
    lines = err.splitlines()
    assert "Traceback" not in err and lines[-1].startswith("liv: error: ") and sum(
        line.startswith("liv: error") for line in lines) == 1, err


# --- 1. files jobs.py makes in a folder follow no link --------------------------------------------------

FOLDER_COMMANDS = {  # every folder-taking command goes through the same lock; these fail fast without a model load
    "eval-reward": ["eval-reward", "--model", "tiny-rn", "--data", "nodata"],
    "embed": ["embed", "--model", "tiny-rn", "--data", "nodata"],
    "reward": ["reward", "--model", "tiny-rn", "--video", "novideo.mp4", "--text", "open"],
}


@pytest.mark.parametrize("command", list(FOLDER_COMMANDS))
@pytest.mark.parametrize("dangling", [False, True])
def test_a_lock_file_linked_outside_the_folder_is_refused_and_nothing_is_written_through_it(
        tmp_path, capsys, command, dangling):
    target = tmp_path / "elsewhere" / "made.json" if dangling else _outside(tmp_path)
    target.parent.mkdir(exist_ok=True)
    out = tmp_path / "out1"
    out.mkdir()
    (out / jobs.LOCK).symlink_to(target)
    assert main(FOLDER_COMMANDS[command] + ["--out", str(out)]) == 1
    err = capsys.readouterr().err
    _no_traceback(err)
    assert f"{out / jobs.LOCK} (the lock file of --out {out}) is a link to {target}" in err and "remove it" in err
    assert (not target.exists()) if dangling else target.read_text() == OUTSIDE
    assert (out / jobs.LOCK).is_symlink()  # the user's link is named, not removed


def test_the_marker_and_the_temporary_names_follow_no_link(tmp_path):
    outside = _outside(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    (out / jobs.MARKER).symlink_to(outside)
    with pytest.raises(jobs.OutputError, match=r"\.open_liv_job \(the marker of --out .*\) is a link to"):
        jobs.claim_folder(out, "embed")
    assert outside.read_text() == OUTSIDE
    jobs.release_folders()

    target = tmp_path / "run" / "metrics.json"  # atomic_path's fixed temporary name: a link there is removed
    target.parent.mkdir()
    for planted in (outside, tmp_path / "elsewhere" / "dangling"):
        (target.parent / ".metrics.json.tmp").symlink_to(planted)
        jobs.atomic_write_json(target, {"step": 1})
        assert target.read_text() == '{\n  "step": 1\n}\n' and not target.is_symlink()
        assert outside.read_text() == OUTSIDE and not (tmp_path / "elsewhere" / "dangling").exists()
        assert sorted(p.name for p in target.parent.iterdir()) == ["metrics.json"]

    keep = tmp_path / "elsewhere" / "folder"  # atomic_folder's temporary folder: a link there is removed
    keep.mkdir()
    (keep / "mine.txt").write_text("mine")
    (tmp_path / ".dataset.tmp").symlink_to(keep)
    with jobs.atomic_folder(tmp_path / "dataset") as tmp:
        (tmp / "info.json").write_text("{}")
    assert (tmp_path / "dataset" / "info.json").is_file() and not (tmp_path / "dataset").is_symlink()
    assert sorted(p.name for p in keep.iterdir()) == ["mine.txt"] and not (tmp_path / ".dataset.tmp").exists()
    (tmp_path / "linked").symlink_to(keep)  # a folder replaced whole is never a link's target
    with pytest.raises(jobs.OutputError, match="linked .the folder to write. is a link to"):
        with jobs.atomic_folder(tmp_path / "linked", replace=True):
            pass
    assert sorted(p.name for p in keep.iterdir()) == ["mine.txt"]


# --- 2. a lock file that cannot be used is one line naming it ---------------------------------------------

def test_a_lock_file_that_is_a_folder_or_a_fifo_is_one_line_naming_it(tmp_path, capsys):
    out = tmp_path / "out"
    (out / jobs.LOCK).mkdir(parents=True)
    assert main(FOLDER_COMMANDS["eval-reward"] + ["--out", str(out)]) == 1
    err = capsys.readouterr().err
    _no_traceback(err)
    assert f"{out / jobs.LOCK} (the lock file of --out {out}) is a folder" in err and f"rm -r {out / jobs.LOCK}" in err
    (out / jobs.LOCK).rmdir()
    os.mkfifo(out / jobs.LOCK)  # opened without waiting for a reader: refused, not a hang
    with pytest.raises(jobs.OutputError, match="is a fifo"):
        jobs.lock_folder(out, "embed")


def test_a_lock_file_that_cannot_be_opened_names_it_and_the_fix(tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (out / jobs.LOCK).write_text('{"pid": 1}\n')
    real_open = os.open

    def immutable(path, flags, *args, **kwargs):  # chattr +i, as a test that may run as root can have it
        if Path(path).name == jobs.LOCK:
            raise PermissionError(errno.EPERM, "Operation not permitted", str(path))
        return real_open(path, flags, *args, **kwargs)

    monkeypatch.setattr(os, "open", immutable)
    assert main(FOLDER_COMMANDS["embed"] + ["--out", str(out)]) == 1
    err = capsys.readouterr().err
    _no_traceback(err)
    assert (f"--out {out}: cannot open its lock file {out / jobs.LOCK} for writing (Operation not permitted: it is "
            f"immutable (chattr +i) or another user's); remove it (`chattr -i {out / jobs.LOCK}` first") in err


# --- 3. a single output file replaces only what open-liv wrote ---------------------------------------------

@pytest.fixture
def dataset(tmp_path):
    write_lerobot_v3(tmp_path / "ds", [4, 5], ["open the drawer", "press the button"])
    return tmp_path / "ds"


def _foreign_parquet(path: Path) -> bytes:
    pq.write_table(pa.table({"mine": [1, 2, 3]}), path)
    return path.read_bytes()


@pytest.mark.parametrize("merge", [False, True])
def test_relabel_does_not_replace_a_parquet_it_did_not_write(dataset, tmp_path, capsys, merge):
    out = tmp_path / "precious.parquet"
    before = _foreign_parquet(out)
    argv = ["relabel", "--data", str(dataset), "--model", "tiny-rn", "--precision", "fp32", "--text-from-task",
            "--out", str(out)] + (["--merge"] if merge else [])
    assert main(argv) == 1
    err = capsys.readouterr().err
    _no_traceback(err)
    assert f"--out {out} exists (a file) and open-liv did not write it" in err and "--overwrite" in err
    assert out.read_bytes() == before and not out.with_name(out.name + ".parts").exists()


def test_relabel_replaces_its_own_output_and_a_foreign_one_with_overwrite(dataset, tmp_path, capsys):
    out = tmp_path / "precious.parquet"
    _foreign_parquet(out)
    argv = ["relabel", "--data", str(dataset), "--model", "tiny-rn", "--precision", "fp32", "--text-from-task",
            "--out", str(out)]
    assert main(argv + ["--overwrite"]) == 0
    assert pq.read_schema(out).names[:3] == ["index", "episode_index", "frame_index"]
    assert main(argv) == 0  # its own earlier output: replaced without asking, as before
    assert jobs.written_here(out) and jobs.PARQUET_MARK == __import__("open_liv.relabelling").relabelling.METADATA_KEY


def test_report_and_convert_do_not_replace_a_file_they_did_not_write(tmp_path, capsys):
    import numpy as np

    from open_liv.report import EpisodeView, Series, write_report

    mine = tmp_path / "mine.html"
    mine.write_text("<html><body>my notes</body></html>")
    (tmp_path / "ev").mkdir()
    assert main(["report", "--eval", str(tmp_path / "ev"), "--out", str(mine)]) == 1
    err = capsys.readouterr().err
    _no_traceback(err)
    assert f"--out {mine} exists (a file) and open-liv did not write it" in err
    assert mine.read_text() == "<html><body>my notes</body></html>"

    page = write_report(tmp_path / "page.html", [EpisodeView(
        name="e", task="t", length=2, frames=[np.zeros((8, 8, 3), np.uint8)] * 2, kept=[0, 1],
        series=[Series("text goal", [0.1, 0.2])])], title="t")
    assert jobs.written_here(page) and not jobs.written_here(mine)
    jobs.check_replaceable(page)  # a page open-liv wrote: replaced
    jobs.check_replaceable(mine, overwrite=True)
    (tmp_path / "link.html").symlink_to(page)  # a link is the user's: replaced only with --overwrite
    with pytest.raises(jobs.OutputError, match=r"exists \(a link to .*page.html\) and open-liv did not write it"):
        jobs.check_replaceable(tmp_path / "link.html")

    model = tmp_path / "hf-model"  # another library's model folder: its config.json is not replaced
    model.mkdir()
    (model / "config.json").write_text('{"model_type": "clip"}')
    assert main(["convert", "-p", str(tmp_path / "weights.pt"), "-o", str(model), "--arch", "tiny-rn"]) == 1
    err = capsys.readouterr().err
    _no_traceback(err)
    assert f"--out {model / 'config.json'} exists (a file) and open-liv did not write it" in err
    assert (model / "config.json").read_text() == '{"model_type": "clip"}'


def test_convert_replaces_a_model_folder_it_wrote(tmp_path, tiny_rn):
    import torch

    tiny_rn.save_pretrained(tmp_path / "m")
    assert jobs.written_here(tmp_path / "m" / "config.json") and jobs.written_here(tmp_path / "m" / "model.safetensors")
    torch.save(tiny_rn.clip.state_dict(), tmp_path / "weights.pt")
    assert main(["convert", "-p", str(tmp_path / "weights.pt"), "-o", str(tmp_path / "m"), "--arch", "tiny-rn"]) == 0


# --- 4. a default output never lands inside a dataset it reads ---------------------------------------------

def test_a_report_beside_a_datasets_video_is_refused_and_written_where_asked(dataset, tmp_path, capsys):
    (video,) = sorted((dataset / "videos").rglob("*.mp4"))[:1]
    before = sorted(p.relative_to(dataset) for p in dataset.rglob("*"))
    assert main(["report", "--video", str(video), "--text", "open the drawer", "--model", "tiny-rn"]) == 1
    err = capsys.readouterr().err
    _no_traceback(err)
    assert f"lies inside the dataset {dataset.resolve()}, which {video} belongs to" in err and "give --out" in err
    assert sorted(p.relative_to(dataset) for p in dataset.rglob("*")) == before
    mine = dataset / "videos" / "mine.html"  # an --out given inside the dataset: refused all the same
    assert main(["report", "--video", str(video), "--text", "open", "--model", "tiny-rn", "--out", str(mine)]) == 1
    err = capsys.readouterr().err
    _no_traceback(err)
    assert f"--out {mine} lies inside the dataset {dataset.resolve()}, which {video} belongs to" in err
    assert sorted(p.relative_to(dataset) for p in dataset.rglob("*")) == before
    elsewhere = tmp_path / "pages" / "mine.html"  # and written where the user names a place outside it
    assert main(["report", "--video", str(video), "--text", "open", "--model", "tiny-rn", "--precision", "fp32",
                 "--out", str(elsewhere)]) == 0
    assert jobs.written_here(elsewhere) and sorted(p.relative_to(dataset) for p in dataset.rglob("*")) == before

    write_manifest(tmp_path / "frames", [4], ["open the drawer"])  # a frame folder of a LIV manifest dataset
    (folder,) = [p for p in (tmp_path / "frames").iterdir() if p.is_dir()]
    assert main(["report", "--video", str(folder), "--text", "open", "--model", "tiny-rn"]) == 1
    assert "lies inside the dataset" in capsys.readouterr().err and not list((tmp_path / "frames").glob("*.html"))

    clip = tmp_path / "clips" / "clip.mp4"  # a video of no dataset: its page beside it, as before
    clip.parent.mkdir()
    from open_liv.data.video import write_video

    write_video(clip, video_frames(4), 10)
    assert main(["report", "--video", str(clip), "--text", "open", "--model", "tiny-rn", "--precision", "fp32"]) == 0
    assert (tmp_path / "clips" / "clip_report.html").is_file()


# --- 5. folders named after a user's path follow no link -----------------------------------------------------

@pytest.mark.parametrize("shard", [None, "0/2"])
def test_a_link_at_relabels_parts_folder_is_refused(dataset, tmp_path, capsys, shard):
    out = tmp_path / "r.parquet"
    parts = out.with_name("r.parquet.parts" if shard is None else "r.parquet.shard-0-of-2.parts")
    keep = tmp_path / "elsewhere"
    keep.mkdir()
    parts.symlink_to(keep)
    argv = ["relabel", "--data", str(dataset), "--model", "tiny-rn", "--precision", "fp32", "--text-from-task",
            "--out", str(out)] + ([] if shard is None else ["--shard", shard])
    assert main(argv) == 1
    err = capsys.readouterr().err
    _no_traceback(err)
    assert f"{parts} (the parts folder of --out {out}) is a link to {keep}" in err
    assert list(keep.iterdir()) == [] and not out.exists()
    if shard is not None:  # the merge finds the linked shard folders and refuses them the same way
        parts.with_name("r.parquet.shard-1-of-2.parts").symlink_to(keep)
        assert main(argv[:-2] + ["--merge"]) == 1
        assert f"{parts} (the folder of shard 0/2 of --out {out}) is a link" in capsys.readouterr().err


def test_relabel_into_a_link_is_refused_before_any_work(dataset, tmp_path, capsys):
    keep = tmp_path / "elsewhere"
    keep.mkdir()
    for target in (keep, tmp_path / "nowhere"):
        into = tmp_path / "linked"
        into.unlink(missing_ok=True)
        into.symlink_to(target)
        assert main(["relabel", "--data", str(dataset), "--model", "tiny-rn", "--text-from-task", "--into",
                     str(into)]) == 1
        err = capsys.readouterr().err
        _no_traceback(err)
        assert f"--into {into} already exists" in err
        assert list(keep.iterdir()) == [] and not (tmp_path / "nowhere").exists()


# --- 6. no output lies inside what a command reads: a dataset an input belongs to, a model folder ------------

def _listing(folder: Path) -> list:
    return sorted((p.relative_to(folder), p.stat().st_size) for p in folder.rglob("*"))


def _clip(tmp_path: Path) -> Path:
    """A video of no dataset."""
    from open_liv.data.video import write_video

    clip = tmp_path / "clips" / "clip.mp4"
    clip.parent.mkdir(parents=True, exist_ok=True)
    write_video(clip, video_frames(4), 10)
    return clip


def test_an_out_given_inside_the_dataset_of_a_video_or_a_goal_image_is_refused(dataset, tmp_path, capsys):
    from PIL import Image

    (video,) = sorted((dataset / "videos").rglob("*.mp4"))[:1]
    goal = dataset / "goal.png"  # a goal image kept in a LeRobot dataset's folder is the dataset's
    Image.fromarray(video_frames(1)[0]).save(goal)
    before = _listing(dataset)
    scores = dataset / "videos" / "scores"
    for argv, given in ((["--video", str(video)], video), (["--video", str(_clip(tmp_path)), "--goal-image", str(goal)],
                                                            goal)):
        assert main(["reward", "--model", "tiny-rn", *argv, "--text", "x", "--out", str(scores)]) == 1
        err = capsys.readouterr().err
        _no_traceback(err)
        assert f"--out {scores} lies inside the dataset {dataset.resolve()}, which {given} belongs to" in err
        assert _listing(dataset) == before
    assert main(["reward", "--model", "tiny-rn", "--precision", "fp32", "--video", str(video), "--text", "x",
                 "--out", str(tmp_path / "scores")]) == 0  # elsewhere: written
    assert (tmp_path / "scores" / "values.csv").is_file() and _listing(dataset) == before


@pytest.fixture
def model_folder(tmp_path, tiny_rn):
    tiny_rn.save_pretrained(tmp_path / "M")
    return tmp_path / "M"


MODEL_READERS = {  # every folder- or file-writing command that reads a model: --out inside its folder
    "eval-reward": (["--data", "{ds}"], "eval"),
    "embed": (["--data", "{ds}"], "emb"),
    "reward": (["--video", "{clip}", "--text", "open"], "scores"),
    "plan": (["--task", "drawer-close"], "plan"),
    "relabel": (["--data", "{ds}", "--text-from-task"], "r.parquet"),
    "report": (["--video", "{clip}", "--text", "open"], "r.html"),
}


@pytest.mark.parametrize("command", list(MODEL_READERS))
def test_no_command_writes_inside_the_model_folder_it_reads(dataset, model_folder, tmp_path, capsys, command):
    flags, name = MODEL_READERS[command]
    clip = _clip(tmp_path)
    out = model_folder / name
    before = _listing(model_folder)
    argv = [command, "--model", str(model_folder), *[f.format(ds=dataset, clip=clip) for f in flags], "--out", str(out)]
    assert main(argv) == 1
    err = capsys.readouterr().err
    _no_traceback(err)
    assert f"--out {out} lies inside {model_folder}, which `liv {command}` reads" in err
    assert _listing(model_folder) == before


def test_overwrite_never_allows_writing_into_an_input(dataset, model_folder, tmp_path, capsys):
    """The input refusals come before `check_replaceable`'s, so --overwrite (for a user's own file) never
    lets a command replace what it reads."""
    data_file = next((dataset / "data").rglob("*.parquet"))
    before = data_file.read_bytes()
    argv = ["relabel", "--data", str(dataset), "--model", "tiny-rn", "--text-from-task", "--overwrite"]
    assert main([*argv, "--out", str(data_file)]) == 1
    err = capsys.readouterr().err
    _no_traceback(err)
    assert "lies inside the dataset it relabels" in err and data_file.read_bytes() == before
    foreign = model_folder / "notes.parquet"  # a file of the user's in the model folder it reads
    kept = _foreign_parquet(foreign)
    assert main(["relabel", "--data", str(dataset), "--model", str(model_folder), "--text-from-task", "--overwrite",
                 "--out", str(foreign)]) == 1
    assert f"lies inside {model_folder}, which `liv relabel` reads" in capsys.readouterr().err
    assert foreign.read_bytes() == kept


# --- 7. a dataset is what the readers would open, and names the file ------------------------------------------

def test_a_dataset_root_is_what_the_readers_open_and_names_the_file(tmp_path):
    from .factories import write_epic, write_plain_videos

    write_lerobot_v3(tmp_path / "le", [3], ["open the drawer"])
    write_manifest(tmp_path / "man", [3], ["open"])
    write_plain_videos(tmp_path / "pv", [(4, "open", None, None)])
    write_epic(tmp_path / "ep", [("P01", "P01_01", 3, "open")])
    own = {"le": ["", "meta/info.json", next((tmp_path / "le" / "videos").rglob("*.mp4"))],
           "man": ["", "manifest.csv", "video_0"], "pv": ["", "annotations.jsonl", "clip_0.mp4"],
           "ep": ["", "EPIC_100_train.csv", "P01/rgb_frames/P01_01", "P01_01.mp4"]}
    for name, paths in own.items():
        for path in paths:
            assert jobs.dataset_root(tmp_path / name / path) == (tmp_path / name).resolve(), (name, path)
    (tmp_path / "pv" / "mine.mp4").write_bytes(b"")  # in the folder, named by no index line: no dataset's
    (tmp_path / "man" / "mine").mkdir()
    (tmp_path / "ep" / "P02").mkdir()
    for path in ("pv/mine.mp4", "man/mine", "ep/P02"):
        assert jobs.dataset_root(tmp_path / path) is None, path

    proj = tmp_path / "proj"  # common index names of other tools, and garbage, are no dataset
    (proj / "clips").mkdir(parents=True)
    (proj / "annotations.jsonl").write_text('{"image": "a.png", "label": "cat"}\n')
    (proj / "manifest.csv").write_text("file,sha256\nclips/a.mp4,00\n")
    (proj / "notes.csv").write_bytes(b"\x00\xff" * 100)
    (proj / "clips" / "a.mp4").write_bytes(b"")
    (proj / "clips" / "meta").mkdir()
    (proj / "clips" / "annotations.jsonl").mkdir()  # a folder by an index's name
    os.mkfifo(proj / "clips" / "manifest.csv")  # read, it would wait for a writer: never opened
    assert jobs.dataset_root(proj / "clips" / "a.mp4") is None
    (tmp_path / "le" / "meta" / "info.json").write_text("{cut sh")  # a damaged LeRobot index: still its dataset
    assert jobs.dataset_root(tmp_path / "le" / "meta") == (tmp_path / "le").resolve()


def test_a_video_beside_another_tools_index_gets_its_page_beside_it(tmp_path, capsys):
    proj = tmp_path / "proj"
    clip = _clip(proj)
    (proj / "annotations.jsonl").write_text('{"image": "a.png", "label": "cat"}\n')
    (proj / "manifest.csv").write_text("file,sha256\nclips/clip.mp4,00\n")
    assert main(["report", "--video", str(clip), "--text", "open", "--model", "tiny-rn", "--precision", "fp32"]) == 0
    assert (proj / "clips" / "clip_report.html").is_file()


def test_the_index_columns_are_the_readers(tmp_path):
    from open_liv.data import DatasetError, ManifestDataset, folders

    assert jobs.EPIC_COLUMNS == folders.EPIC_COLUMNS
    (tmp_path / "manifest.csv").write_text("directory\nx\n")
    with pytest.raises(DatasetError, match="needs columns " + ", ".join(jobs.MANIFEST_COLUMNS)):
        ManifestDataset(tmp_path)


# --- 8. a page written before the mark is still open-liv's ------------------------------------------------

def _page(path: Path) -> Path:
    import numpy as np

    from open_liv.report import EpisodeView, Series, write_report

    return write_report(path, [EpisodeView(name="e", task="t", length=2, frames=[np.zeros((8, 8, 3), np.uint8)] * 2,
                                           kept=[0, 1], series=[Series("text goal", [0.1, 0.2])])], title="t")


def test_a_page_written_before_the_mark_is_replaced_as_open_livs(tmp_path, capsys):
    old = _page(tmp_path / "report.html")  # a page as `liv report` wrote it before HTML_MARK: the same, less the tag
    old.write_text(old.read_text().replace(jobs.HTML_MARK, "", 1))
    assert jobs.written_here(old)
    jobs.check_replaceable(old)
    page = old.read_bytes()
    for name, text in (("head.html", page[:4096].decode(errors="ignore")),  # the beginning alone, or the end alone
                       ("tail.html", "<!doctype html><html><head><title>mine</title>" + page[-8000:].decode())):
        (tmp_path / name).write_text(text)
        assert not jobs.written_here(tmp_path / name), name
    big = tmp_path / "big.html"  # the end is found past a page's frames (read from there, not whole)
    big.write_bytes(page.replace(b"<section id='player'>", b"<!--" + b"x" * 2**21 + b"-->" + b"<section id='player'>"))
    assert jobs.written_here(big)


# --- 9. every file written into a held folder, not only the ones named after it, follows no link ---------------

def test_a_video_a_log_and_a_folder_linked_out_of_a_held_folder_are_not_written_through(tmp_path):
    from open_liv import runs
    from open_liv.data.video import probe, write_video

    outside = _outside(tmp_path)
    keep = tmp_path / "elsewhere" / "videos"
    keep.mkdir()
    run = tmp_path / "run"
    with jobs.claimed_folder(run, "plan"):
        (run / "clip.mp4").symlink_to(outside)  # a link at the file: replaced by the new file, its target kept
        write_video(run / "clip.mp4", video_frames(3), 10)
        assert not (run / "clip.mp4").is_symlink() and probe(run / "clip.mp4").frames == 3
        assert outside.read_text() == OUTSIDE
        (run / "videos").symlink_to(keep)  # a folder of the run linked elsewhere: nothing goes into it
        with pytest.raises(jobs.OutputError, match=r"run/videos is a link to .*elsewhere/videos; open-liv makes this "
                                                   r"folder itself"):
            write_video(run / "videos" / "ep.mp4", video_frames(3), 10)
        with pytest.raises(jobs.OutputError, match="run/videos is a link"):
            jobs.atomic_write_json(run / "videos" / "eval.json", {})
        assert list(keep.iterdir()) == []
        (run / runs.METRICS).symlink_to(outside)  # the appended log
        with pytest.raises(jobs.OutputError, match=r"metrics.jsonl \(the metrics log of .*run\) is a link to"):
            runs.MetricsLog(run)
        assert outside.read_text() == OUTSIDE
    jobs.release_folders()
    mine = tmp_path / "mine"  # outside any held folder the user places files as they like: a link is theirs
    (tmp_path / "linked").symlink_to(keep)
    write_video(tmp_path / "linked" / "clip.mp4", video_frames(2), 10)
    assert (keep / "clip.mp4").is_file() and not mine.exists()


def test_a_resumed_rl_run_refuses_a_linked_metrics_log(tmp_path, capsys):
    from open_liv import runs

    run = tmp_path / "rl"
    argv = ["rl", "train", "--task", "drawer-close", "--reward", "oracle-dense", "--out", str(run), "--steps", "10",
            "--episode-steps", "5", "--learning-starts", "5", "--batch-size", "4", "--hidden", "8", "--eval-episodes",
            "0", "--no-progress"]
    assert main(argv) == 0
    outside = _outside(tmp_path)
    (run / runs.METRICS).unlink()
    (run / runs.METRICS).symlink_to(outside)
    assert main(["rl", "train", "--resume", str(run), "--steps", "20", "--no-progress"]) == 1
    err = capsys.readouterr().err
    _no_traceback(err)
    assert f"{run / runs.METRICS} (the metrics log of {run}) is a link to {outside}" in err
    assert outside.read_text() == OUTSIDE


def test_demos_write_only_into_their_own_folder_and_replace_a_stopped_runs_files(tmp_path, capsys):
    from open_liv.data import open_dataset
    from open_liv.envs import suite
    from open_liv.envs.demos import DemoConfig, generate

    suite.register_suite("tiny", "tests.tiny_suite:SUITE")
    try:
        mine = tmp_path / "mine"  # a folder of the user's: refused, nothing in it replaced
        (mine / "meta").mkdir(parents=True)
        (mine / "meta" / "tasks.parquet").write_text("mine")
        with pytest.raises(jobs.OutputError, match="is not empty .* and was not made by `liv demos`"):
            generate(DemoConfig(out=mine, suite="tiny", episodes=1, failures=0, size=16), progress=False)
        assert (mine / "meta" / "tasks.parquet").read_text() == "mine"
        jobs.release_folders()

        out = tmp_path / "d"  # a run stopped before its end: its files go, a link among them is not followed
        outside = _outside(tmp_path)
        jobs.claim_folder(out, "demos")
        jobs.release_folders()
        (out / "videos" / "chunk-000").mkdir(parents=True)
        (out / "videos" / "chunk-000" / "file-000.mp4").symlink_to(outside)
        (out / "data").mkdir()
        (out / "data" / "stale.parquet").write_text("stale")
        summary = generate(DemoConfig(out=out, suite="tiny", episodes=2, failures=0, size=16), progress=False)
        assert summary.expert == {"push-right": [True, True]} and outside.read_text() == OUTSIDE
        assert not (out / "data" / "stale.parquet").exists() and len(open_dataset(out).episodes) == 2
        with pytest.raises(FileExistsError, match="a dataset is already there"):  # a finished one is kept
            generate(DemoConfig(out=out, suite="tiny", episodes=1, failures=0, size=16), progress=False)
    finally:
        suite.SUITES.pop("tiny", None)
        suite._LOADED.pop("tiny", None)
        jobs.release_folders()


def test_convert_never_replaces_its_input_and_takes_a_folder(tmp_path, tiny_rn, capsys):
    from safetensors.torch import save_file

    folder = tmp_path / "F"
    folder.mkdir()
    save_file({k: v.contiguous() for k, v in tiny_rn.clip.state_dict().items()}, str(folder / "model.safetensors"))
    before = (folder / "model.safetensors").read_bytes()
    argv = ["convert", "-p", str(folder / "model.safetensors"), "--arch", "tiny-rn"]
    assert main([*argv, "-o", str(folder), "--overwrite"]) == 1  # --overwrite is for a user's file, not the input
    err = capsys.readouterr().err
    _no_traceback(err)
    assert f"is {folder / 'model.safetensors'}, which `liv convert` reads" in err
    assert (folder / "model.safetensors").read_bytes() == before
    tiny_rn.save_pretrained(tmp_path / "M")  # an open-liv model folder: no output inside it
    assert main(["convert", "-p", str(tmp_path / "M" / "model.safetensors"), "--arch", "tiny-rn", "-o",
                 str(tmp_path / "M" / "sub")]) == 1
    assert f"lies inside {tmp_path / 'M'}, which `liv convert` reads" in capsys.readouterr().err
    (tmp_path / "v.txt").write_text("mine")
    assert main([*argv, "-o", str(tmp_path / "v.txt")]) == 1
    err = capsys.readouterr().err
    _no_traceback(err)
    assert f"--out {tmp_path / 'v.txt'} is a file; give the model folder to write" in err


def test_no_output_inside_the_run_of_a_checkpoint_a_command_reads(dataset, tmp_path, capsys):
    run = tmp_path / "T"
    jobs.claim_folder(run, "train")
    jobs.release_folders()
    (run / "checkpoints").mkdir()
    (run / "checkpoints" / "step_00000001.pt").write_bytes(b"weights")
    out = run / "checkpoints" / "emb"
    assert main(["embed", "--data", str(dataset), "--model", "tiny-rn", "--pretrained",
                 str(run / "checkpoints" / "step_00000001.pt"), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    _no_traceback(err)
    assert f"--out {out} lies inside {run}, which `liv embed` reads" in err and not out.exists()


def test_a_lock_refused_in_a_parts_folder_names_the_parts_folder(dataset, tmp_path, capsys):
    out = tmp_path / "r.parquet"
    parts = tmp_path / "r.parquet.parts"
    parts.mkdir()
    (parts / jobs.LOCK).symlink_to(_outside(tmp_path))
    assert main(["relabel", "--data", str(dataset), "--model", "tiny-rn", "--text-from-task", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    _no_traceback(err)
    assert f"(the lock file of the parts folder of --out {out}, {parts}) is a link to" in err


def test_a_runs_tensorboard_folder_linked_elsewhere_is_refused_and_a_fresh_run_removes_its_old_links(tmp_path):
    from open_liv import runs

    keep = tmp_path / "elsewhere" / "tb"
    keep.mkdir(parents=True)
    run = tmp_path / "run"
    with jobs.claimed_folder(run, "train"):
        for target in (keep, tmp_path / "nowhere"):  # a folder elsewhere, or a dangling link
            (run / "tensorboard").unlink(missing_ok=True)
            (run / "tensorboard").symlink_to(target)
            with pytest.raises(jobs.OutputError, match=r"run/tensorboard \(the TensorBoard folder of .*run\) is a "
                                                       r"link to"):
                runs.MetricsLog(run, tensorboard="tensorboard")
        assert list(keep.iterdir()) == [] and not (tmp_path / "nowhere").exists()
    jobs.release_folders()


def test_a_fresh_train_run_removes_a_linked_record_folder_without_following_it(tmp_path, capsys):
    write_lerobot_v3(tmp_path / "ds", [6, 7], ["open the drawer", "close the drawer"])
    keep = tmp_path / "elsewhere"
    keep.mkdir()
    (keep / "mine.txt").write_text("mine")
    run = tmp_path / "run"
    argv = ["train", "--data", str(tmp_path / "ds"), "--out", str(run), "--steps", "1", "--batch-size", "2",
            "--image-size", "32", "--no-progress", "--precision", "fp32"]
    assert main(argv) == 0
    import shutil

    for name in ("checkpoints", "final", "curves"):
        shutil.rmtree(run / name, ignore_errors=True)
    (run / "curves").symlink_to(keep)  # a run of ours without checkpoints: its old records go, the link with them
    assert main(argv) == 0
    assert not (run / "curves").is_symlink() and (keep / "mine.txt").read_text() == "mine"
