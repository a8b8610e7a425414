"""`liv report`: the self-contained HTML page, built from an evaluation and from one video, and driven
in a real headless Chromium (Selenium): no console errors, the episode list, the slider moving the
image and the markers, the downsampling rule, keyboard play."""

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from open_liv.cli import main
from open_liv.report import MAX_FRAMES, kept_frames

from .factories import video_frames, write_lerobot_v3


def test_kept_frames_rule():
    assert kept_frames(10) == list(range(10))
    long = kept_frames(500)
    assert len(long) == MAX_FRAMES and long[0] == 0 and long[-1] == 499


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    lengths = [12, 9, 80, 10]  # episode 2 is longer than MAX_FRAMES: the page keeps 64 of its frames
    write_lerobot_v3(root / "data", lengths, ["open the drawer", "press the button"] * 2,
                     success=[True, True, True, False], max_episodes_per_file=None)
    assert main(["eval-reward", "--model", "tiny-rn",
                 "--data", str(root / "data"), "--out", str(root / "eval"), "--precision",
                 "fp32"]) == 0
    assert main(["report", "--eval", str(root / "eval")]) == 0
    return root


def test_report_from_an_evaluation_is_one_offline_file(evaluation):
    page = (evaluation / "eval" / "report.html").read_text()
    assert page.count("<tr class='episode'") == 4
    assert "http://" not in page.replace("http://www.w3.org/2000/svg", "") and "https://" not in page
    assert "<script src" not in page and "<link" not in page
    data = json.loads(page.split("<script id='report-data' type='application/json'>")[1].split("</script>")[0])
    assert [len(e["kept"]) for e in data["episodes"]] == [12, 9, MAX_FRAMES, 10]
    curves = json.loads((evaluation / "eval" / "curves.json").read_text())
    np.testing.assert_allclose(data["episodes"][2]["series"][0]["values"], curves[2]["value_text"], atol=1e-5)


def test_report_errors(evaluation, tmp_path, capsys):
    assert main(["report", "--eval", str(tmp_path)]) == 1
    assert "neither an eval-reward output" in capsys.readouterr().err
    moved = tmp_path / "eval"
    shutil.copytree(evaluation / "eval", moved)
    source = json.loads((moved / "metrics.json").read_text())
    source["source"]["data"] = str(tmp_path / "gone")
    (moved / "metrics.json").write_text(json.dumps(source))
    assert main(["report", "--eval", str(moved)]) == 1
    err = capsys.readouterr().err
    assert "cannot be read" in err and "gone: no such file or folder" in err and "--data" in err
    assert main(["report", "--eval", str(moved), "--data", str(evaluation / "data")]) == 0
    assert main(["report", "--model", "tiny-rn", "--video", str(tmp_path / "x.mp4")]) == 1
    assert "give a goal" in capsys.readouterr().err


def test_report_from_a_video(tmp_path):
    from PIL import Image

    (tmp_path / "clip").mkdir()
    for i, frame in enumerate(video_frames(20, 64, 80)):
        Image.fromarray(frame).save(tmp_path / "clip" / f"{i}.png")
    Image.fromarray(video_frames(20, 64, 80)[-1]).save(tmp_path / "goal.png")
    assert main(["report", "--model", "tiny-rn",
                 "--video", str(tmp_path / "clip"), "--text", "move the block", "--goal-image",
                 str(tmp_path / "goal.png"), "--out", str(tmp_path / "r.html")]) == 0
    page = (tmp_path / "r.html").read_text()
    data = json.loads(page.split("<script id='report-data' type='application/json'>")[1].split("</script>")[0])
    (episode,) = data["episodes"]
    assert episode["length"] == 20 and [s["label"] for s in episode["series"]] == [
        "text goal: move the block", "image goal"]
    assert episode["series"][1]["values"][-1] == pytest.approx(1.0, abs=1e-4)  # the last frame is the goal


def test_the_page_in_a_real_browser(evaluation, browser, tmp_path):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    page = evaluation / "eval" / "report.html"
    browser.get_log("browser")  # the shared browser's earlier pages: not this one's
    browser.get(page.as_uri())
    errors = [e for e in browser.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]
    assert not errors, errors
    rows = browser.find_elements(By.CSS_SELECTOR, "#episode-list tr.episode")
    assert len(rows) == 4
    data = browser.execute_script("return window.report.data")

    def set_slider(k):
        browser.execute_script("const s = document.getElementById('slider'); s.value = arguments[0];"
                               "s.dispatchEvent(new Event('input'));", k)

    def marker(n=0):
        dot = browser.find_element(By.ID, f"marker-{n}")
        return int(dot.get_attribute("data-frame")), float(dot.get_attribute("data-value"))

    set_slider(7)  # episode 0 keeps every frame: frame 7's image, the marker at value 7 of each curve
    episode = data["episodes"][0]
    assert browser.find_element(By.ID, "frame").get_attribute("src") == episode["frames"][7]
    for n, series in enumerate(episode["series"]):
        frame, value = marker(n)
        assert frame == 7 and value == pytest.approx(series["values"][7], abs=1e-6)
    reward = marker(len(episode["series"]))
    assert reward == (7, pytest.approx(episode["reward"]["values"][7], abs=1e-6))

    rows[2].click()  # the 80-frame episode: frame 33 shows its nearest kept frame
    assert browser.execute_script("return document.body.dataset.episode") == "2"
    episode = data["episodes"][2]
    set_slider(33)
    nearest = min(range(len(episode["kept"])), key=lambda i: abs(episode["kept"][i] - 33))
    assert browser.find_element(By.ID, "frame").get_attribute("src") == episode["frames"][nearest]
    frame, value = marker(0)
    assert frame == episode["kept"][nearest] and value == pytest.approx(episode["series"][0]["values"][frame])
    assert browser.find_element(By.ID, "slider").get_attribute("max") == "79"

    body = browser.find_element(By.TAG_NAME, "body")
    body.send_keys(Keys.ARROW_RIGHT)
    assert browser.find_element(By.ID, "slider").get_attribute("value") == "34"
    body.send_keys(Keys.SPACE)  # plays: the frame advances on its own
    browser.implicitly_wait(0)
    import time

    time.sleep(0.5)
    body.send_keys(Keys.SPACE)
    assert int(browser.find_element(By.ID, "slider").get_attribute("value")) > 34

    from selenium.webdriver.common.action_chains import ActionChains

    rows[0].click()  # hovering the chart at the last frame's x shows the last frame
    chart = browser.find_element(By.ID, "chart")
    width = chart.size["width"]
    x_last = 56 + (width - 56 - 170) - width / 2  # the plot's right edge (margins 56 and 170 px), from the centre
    ActionChains(browser).move_to_element_with_offset(chart, int(x_last), 0).perform()
    assert browser.find_element(By.ID, "slider").get_attribute("value") == "11"
    set_slider(7)
    browser.execute_script("window.scrollTo(0, 0)")
    shot = tmp_path / "report.png"
    browser.save_screenshot(str(shot))
    assert shot.stat().st_size > 10_000
    assert not [e for e in browser.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]
    if os.environ.get("OPEN_LIV_SCREENSHOT"):  # how docs/report.png is made, of OPEN_LIV_REPORT_PAGE if given
        if os.environ.get("OPEN_LIV_REPORT_PAGE"):
            browser.set_window_size(1280, 1760)  # the metrics, the first episode's panels and the table's start
            browser.get(Path(os.environ["OPEN_LIV_REPORT_PAGE"]).resolve().as_uri())
            browser.execute_script("window.report.open(0); window.report.show(Math.floor("
                                   "window.report.data.episodes[0].length * 0.6))")
            browser.save_screenshot(str(shot))
            browser.set_window_size(1280, 1000)
        shutil.copyfile(shot, Path(os.environ["OPEN_LIV_SCREENSHOT"]))


def test_failed_episodes_image_goal_is_a_success_of_their_task(evaluation):
    """A failure's own last frame is no goal (its curve would rise to 1 and read like a success): its
    image curve is measured against the last frame of its task's first successful episode."""
    curves = json.loads((evaluation / "eval" / "curves.json").read_text())
    assert [c["image_goal"] for c in curves] == [None, None, None, "last frame of episode 1 (a success of this task)"]
    assert abs(curves[3]["value_image"][-1] - 1.0) > 1e-4  # not its own last frame (1 to 1e-6 in fp32)
    assert curves[1]["value_image"][-1] == pytest.approx(1.0, abs=1e-4)
    page = (evaluation / "eval" / "report.html").read_text()
    data = json.loads(page.split("<script id='report-data' type='application/json'>")[1].split("</script>")[0])
    labels = [s["label"] for s in data["episodes"][3]["series"]]
    assert labels == ["text goal", "image goal: last frame of episode 1 (a success of this task)"]
    metrics = json.loads((evaluation / "eval" / "metrics.json").read_text())
    for task, value in metrics["voc_per_task"].items():  # the per-task rows of the HTML table, named and keyed
        row = page.split(f"<span class='label'>Text VOC: {task}</span>")[1].split("</tr>")[0]
        assert f"voc_per_task[&quot;{task}&quot;]</code>" in row and row.endswith(f"</td><td>{value:.3f}</td>")


def test_a_failure_without_a_successful_episode_of_its_task_has_no_image_curve(tmp_path):
    write_lerobot_v3(tmp_path / "d", [6, 7], ["open the drawer", "press the button"], success=[True, False],
                     kinds=["expert", "random"])
    assert main(["eval-reward", "--model", "tiny-rn",
                 "--data", str(tmp_path / "d"), "--out", str(tmp_path / "e"), "--precision",
                 "fp32"]) == 0
    assert main(["report", "--eval", str(tmp_path / "e")]) == 0
    page = (tmp_path / "e" / "report.html").read_text()
    data = json.loads(page.split("<script id='report-data' type='application/json'>")[1].split("</script>")[0])
    assert [s["label"] for s in data["episodes"][1]["series"]] == ["text goal"]
    assert "Success AUC vs random failures" in page and "success_auc_by_failure_kind[&quot;random&quot;]" in page


def test_report_of_a_dataset_episode_in_a_real_browser(browser, tmp_path, capsys):
    from selenium.webdriver.common.by import By

    write_lerobot_v3(tmp_path / "d", [6, 9, 7], ["open the drawer", "press the button", "open the drawer"])
    assert main(["report", "--model", "tiny-rn",
                 "--data", str(tmp_path / "d"), "--episode", "7", "--out", str(tmp_path / "r.html")]) == 1
    err = capsys.readouterr().err
    assert "--episode 7: " in err and "has 3 episodes (0..2)" in err
    assert main(["report", "--model", "tiny-rn",
                 "--data", str(tmp_path / "d"), "--episode", "1", "--out", str(tmp_path / "r.html"),
                 "--precision", "fp32"]) == 0
    browser.get((tmp_path / "r.html").as_uri())
    assert not [e for e in browser.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]
    data = browser.execute_script("return window.report.data")
    (episode,) = data["episodes"]
    assert episode["length"] == 9 and episode["task"] == "press the button" and len(episode["reward"]["values"]) == 8
    assert browser.find_element(By.ID, "frame-label").text == "frame 0 of 0–8 (9 frames)"
    browser.execute_script("window.report.show(8)")
    assert browser.find_element(By.ID, "frame-label").text == "frame 8 of 0–8 (9 frames)"
    reward_dot = browser.find_element(By.ID, f"marker-{len(episode['series'])}")
    assert not reward_dot.is_displayed()  # the last frame starts no transition: no reward there
    browser.execute_script("window.report.show(7)")
    assert reward_dot.is_displayed() and float(reward_dot.get_attribute("data-value")) == pytest.approx(
        episode["reward"]["values"][7])
    browser.save_screenshot(str(tmp_path / "episode.png"))
    if os.environ.get("OPEN_LIV_EPISODE_SCREENSHOT"):
        shutil.copyfile(tmp_path / "episode.png", os.environ["OPEN_LIV_EPISODE_SCREENSHOT"])
    assert not [e for e in browser.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]
