"""What a new reader meets on a report page and in `liv reward` (issue 49): metrics named and explained,
each model's curves on their own axis, the line on why VOC and success AUC can disagree, and several
goals scored in one `liv reward` run with each goal's VOC printed."""

import html
import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from open_liv.cli import main

from .factories import video_frames, write_lerobot_v3


def _page_data(page: str) -> dict:
    return json.loads(page.split("<script id='report-data' type='application/json'>")[1].split("</script>")[0])


@pytest.fixture(scope="module")
def quickstart_like(tmp_path_factory):
    """A quickstart-shaped folder (eval/trained, eval/untrained) on a dataset with random-action failures;
    the trained model's curves span about 0.6, the untrained one's 1e-4 around 0.12, as on the kitchen."""
    root = tmp_path_factory.mktemp("reading")
    tasks = ["open the drawer", "press the button"] * 3
    write_lerobot_v3(root / "data", [10, 12, 11, 9, 10, 12], tasks, success=[True] * 4 + [False] * 2,
                     kinds=["expert"] * 4 + ["random"] * 2, max_episodes_per_file=None)
    assert main(["eval-reward", "--model", "tiny-rn", "--data", str(root / "data"),
                 "--out", str(root / "qs" / "eval" / "trained"), "--precision", "fp32"]) == 0
    shutil.copytree(root / "qs" / "eval" / "trained", root / "qs" / "eval" / "untrained")
    for name, (low, span) in {"trained": (-0.9, 0.6), "untrained": (0.119, 1e-4)}.items():
        path = root / "qs" / "eval" / name / "curves.json"
        curves = json.loads(path.read_text())
        for c in curves:
            t = np.linspace(0, 1, len(c["value_text"]))
            c["value_text"] = (low + span * (t + 0.1 * np.sin(7 * t))).tolist()
            if c["value_image"] is not None:
                c["value_image"] = (low + span * t ** 2).tolist()
        path.write_text(json.dumps(curves))
    assert main(["report", "--eval", str(root / "qs")]) == 0
    return root


def test_every_metric_has_a_label_and_a_line_saying_what_it_measures(quickstart_like):
    from open_liv.evaluation import SCALARS
    from open_liv.report import GROUPS, METRICS

    assert set(SCALARS) <= set(METRICS)  # the rule: a new metric gets its words too
    page = (quickstart_like / "qs" / "report.html").read_text()
    metrics = json.loads((quickstart_like / "qs" / "eval" / "trained" / "metrics.json").read_text())
    shown = [key for key in SCALARS if key in metrics]
    assert {"voc_text", "correct_minus_random", "success_auc_summed_reward"} <= set(shown)
    for key in shown:
        label, explanation = METRICS[key]
        # the label in words, the raw key kept small beside it (scripts map by it), and one line under it
        assert (f"<span class='label'>{html.escape(label)}</span> <code class='key'>{key}</code>"
                f"<div class='explain'>{html.escape(explanation)}</div>") in page
    assert "<td>voc_text</td>" not in page  # no bare key as the row's name
    label, _ = GROUPS["success_auc_by_failure_kind"]
    assert label.format("random") in page and "success_auc_by_failure_kind[&quot;random&quot;]" in page


def test_the_page_says_why_a_failure_can_have_a_high_voc_beside_an_auc_of_one(quickstart_like, tmp_path):
    page = (quickstart_like / "qs" / "report.html").read_text()
    note = re.search(r"<p class='note' id='voc-note'>(.*?)</p>", page).group(1)
    assert "VOC measures order" in note and "Success AUC measures the final value" in note
    from PIL import Image

    (tmp_path / "clip").mkdir()  # one video, no success AUC: the line says what VOC is, without the AUC
    for i, frame in enumerate(video_frames(6, 32, 32)):
        Image.fromarray(frame).save(tmp_path / "clip" / f"{i}.png")
    assert main(["report", "--model", "tiny-rn", "--video", str(tmp_path / "clip"), "--text", "move",
                 "--out", str(tmp_path / "r.html"), "--precision", "fp32"]) == 0
    note = re.search(r"<p class='note' id='voc-note'>(.*?)</p>", (tmp_path / "r.html").read_text()).group(1)
    assert "VOC measures order" in note and "AUC" not in note


def test_each_model_has_its_own_value_axis_in_a_real_browser(quickstart_like, browser, tmp_path):
    """The untrained model's curves (a span of 1e-4) drawn on the trained one's axis (a span of 0.6) were
    flat lines; each model now has its own panel, its curves filling its height."""
    from selenium.webdriver.common.by import By

    page = quickstart_like / "qs" / "report.html"
    browser.get_log("browser")
    browser.get(page.as_uri())
    assert not [e for e in browser.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]
    data = browser.execute_script("return window.report.data")
    panels = browser.find_elements(By.CSS_SELECTOR, "#value-charts svg")
    assert len(panels) == 2
    for panel, model in zip(panels, ("trained", "untrained")):
        assert f"value S of {model}" in panel.text
        height = float(panel.get_attribute("height"))
        for line in panel.find_elements(By.TAG_NAME, "polyline"):
            ys = [float(p.split(",")[1]) for p in line.get_attribute("points").split()]
            assert max(ys) - min(ys) > 0.4 * height, (model, max(ys) - min(ys))  # not a flat line
    episode = data["episodes"][0]
    browser.execute_script("window.report.show(5)")
    for n, series in enumerate(episode["series"]):  # marker-n is still the n-th curve, whichever panel
        dot = browser.find_element(By.ID, f"marker-{n}")
        assert float(dot.get_attribute("data-value")) == pytest.approx(series["values"][5], abs=1e-6)
    browser.execute_script("window.report.open(1)")  # another episode: still two panels, redrawn
    assert len(browser.find_elements(By.CSS_SELECTOR, "#value-charts svg")) == 2
    browser.execute_script("window.report.open(0); window.report.show(5); window.scrollTo(0, 0)")
    shot = tmp_path / "reading.png"
    browser.save_screenshot(str(shot))
    assert shot.stat().st_size > 10_000
    if os.environ.get("OPEN_LIV_READING_SCREENSHOT"):  # to look at the page
        shutil.copyfile(shot, os.environ["OPEN_LIV_READING_SCREENSHOT"])
    assert not [e for e in browser.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]


def _clip(tmp_path: Path) -> Path:
    from PIL import Image

    (tmp_path / "clip").mkdir()
    frames = video_frames(12, 48, 64)
    for i, frame in enumerate(frames):
        Image.fromarray(frame).save(tmp_path / "clip" / f"{i}.png")
    Image.fromarray(frames[-1]).save(tmp_path / "last.png")
    Image.fromarray(frames[3]).save(tmp_path / "third.png")
    return tmp_path / "clip"


def test_reward_scores_several_goals_with_one_model_load_and_prints_each_voc(tmp_path, capsys, monkeypatch):
    from open_liv.metrics import voc
    from open_liv.modelspec import ModelSpec

    clip = _clip(tmp_path)
    loads = []
    load = ModelSpec.load
    monkeypatch.setattr(ModelSpec, "load", lambda self, *a, **k: loads.append(1) or load(self, *a, **k))
    texts, images = ["move the block", "open the drawer", "press the button"], ["last.png", "third.png"]
    flags = ["reward", "--model", "tiny-rn", "--video", str(clip), "--precision", "fp32"]
    goals = [f for t in texts for f in ("--text", t)] + [f for i in images for f in ("--goal-image", str(tmp_path / i))]
    assert main([*flags, *goals, "--out", str(tmp_path / "all")]) == 0
    assert len(loads) == 1
    out = capsys.readouterr().out
    several = json.loads((tmp_path / "all" / "values.json").read_text())
    keys = ["text_1", "text_2", "text_3", "image_1", "image_2"]
    assert list(several["values"]) == keys and list(several["voc"]) == keys
    assert several["goals"]["text_2"] == {"text": "open the drawer"} and several["text"] == texts
    header = (tmp_path / "all" / "values.csv").read_text().splitlines()[0].split(",")
    assert header[2:7] == [f"value_{k}" for k in keys] and header[7:] == [f"next.reward_{k}" for k in keys]
    for key in keys:  # one line per goal, its VOC, and which goal it is
        line = next(line for line in out.splitlines() if line.strip().startswith(f"{key} goal:"))
        assert f"VOC {several['voc'][key]:+.3f}" in line
        assert several["voc"][key] == pytest.approx(voc(several["values"][key]))
    assert '("open the drawer")' in out and "(" + str(tmp_path / "third.png") + ")" in out

    # the same values as one run per goal, whose files keep their single-goal names
    for key, goal in [("text_2", ["--text", texts[1]]), ("image_2", ["--goal-image", str(tmp_path / "third.png")])]:
        single = tmp_path / key
        assert main([*flags, *goal, "--out", str(single)]) == 0
        kind = key.split("_")[0]
        alone = json.loads((single / "values.json").read_text())
        assert list(alone["values"]) == [kind] and list(alone["voc"]) == [kind]
        np.testing.assert_array_equal(alone["values"][kind], several["values"][key])
        assert alone["voc"][kind] == several["voc"][key]
        assert (single / "values.csv").read_text().splitlines()[0] == f"frame,time_s,value_{kind},next.reward_{kind}"
        line = capsys.readouterr().out.splitlines()[0]
        assert line.startswith(f"{kind:>5} goal: VOC ") and "(" not in line  # the goal the user typed: not repeated
    assert json.loads((tmp_path / "text_2" / "values.json").read_text())["text"] == texts[1]


def test_reward_checks_every_text_goal_before_loading(tmp_path, capsys):
    clip = _clip(tmp_path)
    assert main(["reward", "--model", "tiny-rn", "--video", str(clip), "--text", " ", "--text", "move",
                 "--out", str(tmp_path / "o")]) == 1
    assert "--text is empty" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
