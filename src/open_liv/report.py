"""The reward report: one self-contained HTML page per evaluation, opened from disk, offline.

A page holds the metrics table (one column per model; each metric named, its key beside it, and one
line on what it measures), the goal-confusion heat map, the list of episodes (task, success, VOC, and
a line on why a VOC and a success AUC can disagree) and a player: the episode's frames beside its
value curves (text goal, image goal; one panel with its own value axis per model) and the per-step
reward of the first model, on one time axis. A
slider and play/pause scrub the video and move a marker on every curve; hovering a curve shows that
frame; space plays, the arrow keys step. Frames are embedded as JPEG at the model's input size; an
episode longer than `MAX_FRAMES` keeps `MAX_FRAMES` evenly spaced frames (first and last included):
the slider still indexes every original frame, the image shown is the nearest kept frame, and the
markers sit at that frame's values. No network access, no server: charts are plain SVG drawn by the
page's own script.
"""

from __future__ import annotations

import base64
import html
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from .flags import Model, Read, optional_flags
from .jobs import HTML_MARK
from .metrics import voc
from .modelspec import ModelSpec
from .readoptions import ReadOptions

MAX_FRAMES = 64
"""Frames kept per episode; the quickstart's 60 episodes of 112 px frames make a page of 17 MB."""
JPEG_QUALITY = 85
REWARD_NOTE = "the reward at frame t is S(t+1) − S(t), the step to the next frame; the last frame has none"
COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")


@dataclass
class Series:
    """One curve of an episode: a label, its colour and one value per original frame."""

    label: str
    values: Sequence[float]
    colour: str = COLOURS[0]
    group: str = ""
    """The panel it is drawn in: each group (a model) has its own panel and value axis, so a model whose
    values span 1e-4 is not drawn flat beside one that spans 1."""


@dataclass
class EpisodeView:
    """What the player shows of one episode."""

    name: str
    task: str
    length: int
    frames: list[np.ndarray]
    """The kept frames, uint8 (H,W,3), one per index of `kept`."""
    kept: list[int]
    series: list[Series]
    success: bool | None = None
    voc: dict[str, float | None] = field(default_factory=dict)
    """VOC with the text goal, per model."""
    reward: Series | None = None
    """Per-step reward r_t = V(t+1) − V(t) (length − 1 values, `reward.REWARD_CONVENTION`)."""


def kept_frames(length: int, limit: int = MAX_FRAMES) -> list[int]:
    """The frame indices a report embeds: all of them up to `limit`, else `limit` evenly spaced ones."""
    if length <= limit:
        return list(range(length))
    return sorted({int(round(x)) for x in np.linspace(0, length - 1, limit)})


def jpeg_data_uri(frame: np.ndarray, size: int | None = None) -> str:
    """A frame as a `data:image/jpeg;base64,...` URI, resized (shorter side, centre crop) to `size`."""
    from PIL import Image

    frame = np.asarray(frame)
    if size is not None and frame.shape[:2] != (size, size):
        import torch

        from .transforms import resize_shorter_and_crop

        t = torch.from_numpy(np.ascontiguousarray(frame)).permute(2, 0, 1)[None].float()
        frame = resize_shorter_and_crop(t, size)[0].round().clamp(0, 255).byte().permute(1, 2, 0).numpy()
    buffer = io.BytesIO()
    Image.fromarray(frame).save(buffer, format="JPEG", quality=JPEG_QUALITY)
    return "data:image/jpeg;base64," + base64.b64encode(buffer.getvalue()).decode()


def _cell(value) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return "nan" if not np.isfinite(value) else f"{value:.3f}"
    return html.escape(str(value))


METRICS = {
    "episodes": ("Episodes scored", "episodes with frames, each scored toward its own instruction"),
    "skipped_episodes": ("Episodes skipped", "episodes without frames: nothing to score"),
    "successful_episodes": ("Successful episodes", "episodes labelled a success; VOC and goal accuracy use these"),
    "voc_text": ("Text VOC", "does the value toward the episode's instruction rise over the episode? (successes; "
                             "+1: every frame, 0: no order)"),
    "voc_other_text": ("Text VOC, other instructions", "the same toward the dataset's other instructions: near 0 "
                                                       "if the reward follows the words"),
    "voc_image": ("Image VOC", "the same toward the episode's last frame as the goal image"),
    "goal_accuracy": ("Goal accuracy", "share of successes whose own instruction ends with the highest value"),
    "correct_minus_random": ("Correct − random goal", "final value toward its own instruction minus the mean toward "
                                                      "the others; > 0: the words matter"),
    "success_auc": ("Success AUC, final value", "chance a success ends higher than a failure of its instruction "
                                                "(1: always, 0.5: a coin toss)"),
    "success_auc_summed_reward": ("Success AUC, summed reward", "the same on the summed reward (last value minus "
                                                                "first)"),
    "paraphrase_goal_accuracy": ("Goal accuracy, paraphrases", "goal accuracy toward held-out rewordings of each "
                                                               "instruction"),
    "paraphrase_voc_text": ("Text VOC, paraphrases", "Text VOC toward held-out rewordings of each instruction"),
}
"""What the report's metrics table says of each `evaluation.SCALARS` key: (label, one line on what it
measures); the key itself stays on the page, small, so a script's name maps to the row."""
GROUPS = {"voc_per_task": ("Text VOC: {}", "Text VOC on this task's successes"),
          "success_auc_by_failure_kind": ("Success AUC vs {} failures", "success AUC against this kind of "
                                                                        "failure only")}
"""The same for the per-task and per-failure-kind sub-rows."""
VOC_VS_AUC = ("VOC measures order: does the value rise over the episode? Success AUC measures the final value: "
              "do successes end higher than failures? The two can disagree: a failure whose value climbs "
              "steadily but ends below every success has a high VOC beside an AUC of 1.")
"""The line above the episode table of a page with a success AUC, where failures show their VOC."""
VOC_NOTE = ("VOC measures order: does the value rise over the episode? (Spearman correlation of value with frame "
            "index: +1 rises every frame, 0 no order, −1 falls.)")
"""The same line on a page without a success AUC (one video, an unlabelled dataset)."""


def _metric_name(label: str, key: str, explanation: str) -> str:
    return (f"<span class='label'>{html.escape(label)}</span> <code class='key'>{html.escape(key)}</code>"
            f"<div class='explain'>{html.escape(explanation)}</div>")


def _metrics_table(metrics: dict[str, dict]) -> str:
    from .evaluation import SCALARS

    models = list(metrics)
    rows = [f"<tr><th>metric</th>{''.join(f'<th>{html.escape(m)}</th>' for m in models)}</tr>"]
    for key in SCALARS:
        if any(key in metrics[m] for m in models):
            label, explanation = METRICS.get(key, (key, ""))
            rows.append(f"<tr data-key='{key}'><td class='name' title='{html.escape(explanation, quote=True)}'>"
                        f"{_metric_name(label, key, explanation)}</td>"
                        f"{''.join(f'<td>{_cell(metrics[m].get(key))}</td>' for m in models)}</tr>")
    for group, (label, explanation) in GROUPS.items():
        keys = sorted({k for m in models for k in (metrics[m].get(group) or {})})
        for key in keys:
            cells = "".join(f"<td>{_cell((metrics[m].get(group) or {}).get(key))}</td>" for m in models)
            raw = f"{group}[{json.dumps(key)}]"
            said = "" if key != keys[0] else f"<div class='explain'>{html.escape(explanation)}</div>"
            rows.append(f"<tr class='{group}'><td class='sub' title='{html.escape(explanation, quote=True)}'>"
                        f"<span class='label'>{html.escape(label.format(key))}</span> "
                        f"<code class='key'>{html.escape(raw)}</code>{said}</td>{cells}</tr>")
    notes = [f"<li><b>{html.escape(m)}</b>: {html.escape(n)}</li>" for m in models for n in metrics[m].get("notes", [])]
    return (f"<table class='metrics'>{''.join(rows)}</table>"
            + (f"<ul class='notes'>{''.join(notes)}</ul>" if notes else ""))


def _confusion_table(matrix: Sequence[Sequence[float]], goals: Sequence[str], title: str) -> str:
    from matplotlib import colormaps

    m = np.asarray(matrix, dtype=float)
    finite = m[np.isfinite(m)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    cmap = colormaps["viridis"]
    head = "".join(f"<th class='goal'>{html.escape(g)}</th>" for g in goals)
    rows = [f"<tr><th>video's task \\ goal text</th>{head}</tr>"]
    for i, goal in enumerate(goals):
        cells = []
        for j in range(len(goals)):
            v = m[i, j]
            if not np.isfinite(v):
                cells.append("<td></td>")
                continue
            r, g, b, _ = cmap((v - lo) / (hi - lo) if hi > lo else 0.5)
            ink = "#000" if 0.299 * r + 0.587 * g + 0.114 * b > 0.5 else "#fff"
            cells.append(f"<td style='background:rgb({int(255 * r)},{int(255 * g)},{int(255 * b)});color:{ink}'>"
                         f"{v:.2f}</td>")
        rows.append(f"<tr><th>{html.escape(goal)}</th>{''.join(cells)}</tr>")
    return f"<h3>{html.escape(title)}</h3><table class='confusion'>{''.join(rows)}</table>"


def _episode_json(ep: EpisodeView, image_size: int | None) -> dict:
    return {"name": ep.name, "task": ep.task, "length": ep.length, "kept": ep.kept,
            "frames": [jpeg_data_uri(f, image_size) for f in ep.frames],
            "series": [{"label": s.label, "colour": s.colour, "group": s.group,
                        "values": [round(float(v), 5) for v in s.values]} for s in ep.series],
            "reward": None if ep.reward is None else {"label": ep.reward.label, "colour": ep.reward.colour,
                                                       "values": [round(float(v), 5) for v in ep.reward.values]}}


def _model_line(model_name: str | None, random_weights: bool) -> str:
    """The line under the title that names the model (empty when neither is known)."""
    if not model_name and not random_weights:
        return ""
    shown = html.escape(model_name or "an architecture")
    warning = " <span class='warning'>(random weights — values are meaningless)</span>" if random_weights else ""
    return f"<p class='model'>model: <b>{shown}</b>{warning}</p>"


def write_report(path: str | Path, episodes: Sequence[EpisodeView], *, title: str,
                 metrics: dict[str, dict] | None = None, confusion: tuple | None = None,
                 image_size: int | None = None, subtitle: str = "", model_name: str | None = None,
                 random_weights: bool = False) -> Path:
    """Write the page to `path` (atomically; a full disk is a `jobs.DiskFullError` naming it) and return
    it. `metrics`: {model: evaluate_dataset result}; `confusion`: (matrix, goals, title); frames are
    resized to `image_size` (the model's input size). `model_name` is shown under the title, with a
    warning when `random_weights`."""
    if not episodes:
        raise ValueError("a report needs at least one episode")
    models = [s.label for s in episodes[0].series]
    voc_models = list(episodes[0].voc)
    rows = []
    for i, ep in enumerate(episodes):
        flag = "–" if ep.success is None else ("✓" if ep.success else "✗")
        vocs = "".join(f"<td>{_cell(ep.voc.get(m))}</td>" for m in voc_models)
        rows.append(f"<tr class='episode' data-index='{i}' tabindex='0'><td>{html.escape(ep.name)}</td>"
                    f"<td>{html.escape(ep.task)}</td><td class='flag'>{flag}</td>{vocs}</tr>")
    voc_head = "".join(f"<th>VOC text, {html.escape(m)}</th>" for m in voc_models)
    # a failure's VOC beside the success AUC reads as a contradiction unless the page says what each measures
    with_auc = any((metrics or {}).get(m, {}).get("success_auc") is not None for m in (metrics or {}))
    voc_note = f"<p class='note' id='voc-note'>{html.escape(VOC_VS_AUC if with_auc else VOC_NOTE)}</p>"
    data = {"title": title, "episodes": [_episode_json(ep, image_size) for ep in episodes], "models": models,
            "model": model_name, "random_weights": bool(random_weights)}
    # no "<" at all inside the data block: "</script>", "<!--" and "<script" all change how a browser
    # parses a script element; "\u003c" is the same character to JSON
    payload = json.dumps(data).replace("<", "\\u003c")
    parts = [
        f"<!doctype html><html lang='en'><head><meta charset='utf-8'>{HTML_MARK}",  # how `liv report` knows its pages
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>" + _model_line(model_name, random_weights)
        + (f"<p class='subtitle'>{html.escape(subtitle)}</p>" if subtitle else ""),
        "<div class='top'>",
        f"<section id='metrics'><h2>Metrics</h2>{_metrics_table(metrics)}</section>" if metrics else "",
        f"<section id='confusion'>{_confusion_table(*confusion)}</section>" if confusion else "",
        "</div>",
        "<section id='player'><h2 id='player-title'></h2><div class='player'>",
        "<div class='stage'><img id='frame' alt='frame'><div id='frame-label'></div></div>",
        "<div class='charts'><div id='value-charts'><svg id='chart' width='640' height='260'></svg></div>",
        "<svg id='reward-chart' width='640' height='110'></svg></div></div>",
        "<div class='controls'><button id='play' type='button'>▶ play</button>",
        "<input id='slider' type='range' min='0' max='0' value='0' step='1'>",
        "<span class='hint'>space: play/pause · ←/→: step a frame · hover a curve: show that frame</span></div>",
        "</section>",
        f"<section id='episodes'><h2>Episodes ({len(episodes)})</h2>{voc_note}<table id='episode-list'>"
        f"<tr><th>episode</th><th>task</th><th>success</th>{voc_head}</tr>{''.join(rows)}</table></section>",
        f"<script id='report-data' type='application/json'>{payload}</script>",
        f"<script>{_JS}</script></body></html>",
    ]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    from .jobs import atomic_write_text

    atomic_write_text(path, "".join(parts))
    return path


# ----------------------------------------------------------------------------------------------------
# From an evaluation (liv eval-reward, liv quickstart) and from one video (liv reward)


def _evaluations(folder: Path) -> dict[str, Path]:
    """{model name: evaluation folder} for an eval-reward output or a quickstart folder (trained first)."""
    if (folder / "metrics.json").is_file() and (folder / "curves.json").is_file():
        return {folder.name: folder}
    found = {p.name: p for p in sorted((folder / "eval").glob("*")) if (p / "curves.json").is_file()}
    if not found:
        raise FileNotFoundError(f"{folder}: neither an eval-reward output (metrics.json + curves.json) nor a "
                                f"quickstart folder (eval/<model>/curves.json)")
    return dict(sorted(found.items(), key=lambda kv: kv[0] != "trained"))


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except ValueError as e:
        raise ValueError(f"{path}: unreadable ({e}; cut short?); run `liv eval-reward` again") from None


def report_from_evaluation(folder: str | Path, out: str | Path | None = None, *, data: str | Path | None = None,
                           progress: bool = True, model_name: str | None = None,
                           random_weights: bool = False) -> Path:
    """The report of an `liv eval-reward` output folder, or of a `liv quickstart` folder (its trained and
    untrained models side by side). Frames are re-read from the dataset the evaluation recorded (or
    `data`); writes FOLDER/report.html unless `out` is given. The page names `model_name` (default: the
    model the evaluation recorded in its source, if it records one), and warns when the evaluation
    recorded random weights or `random_weights` is given."""
    from tqdm.auto import tqdm

    from .data import DatasetError, open_dataset
    from .reward import potential_rewards

    folder = Path(folder)
    evaluations = _evaluations(folder)
    metrics = {name: _read_json(p / "metrics.json") for name, p in evaluations.items()}
    curves = {name: _read_json(p / "curves.json") for name, p in evaluations.items()}
    first = next(iter(metrics.values()))
    source = dict(first.get("source") or {})
    if data is not None:
        source["data"] = str(data)
    if not source.get("data"):
        raise ValueError(f"{folder}: the evaluation does not record its dataset (written by an older open-liv); "
                         f"pass --data D")
    try:
        dataset = open_dataset(source["data"], camera=source.get("camera"), frame_offset=source.get("frame_offset", 0))
    except DatasetError as e:
        raise DatasetError(f"the dataset this evaluation was made on cannot be read ({e}); pass --data D "
                           f"with its new place") from e
    by_episode = {name: {c["episode"]: c for c in cs} for name, cs in curves.items()}
    names = list(curves)
    episodes = []
    for c in tqdm(curves[names[0]], desc="report", unit="episode", disable=not progress):
        index = c["episode"]
        if index >= len(dataset) or dataset.episodes[index].length != len(c["value_text"]):
            raise DatasetError(f"{source['data']}: episode {index} is not the one evaluated (it has "
                               f"{dataset.episodes[index].length if index < len(dataset) else 'no'} frames, the "
                               f"evaluation {len(c['value_text'])}); pass --data with the evaluated dataset")
        length = len(c["value_text"])
        kept = kept_frames(length)
        series, vocs = [], {}
        for k, name in enumerate(names):
            mine = by_episode[name][index]
            group = name if len(names) > 1 else ""  # its own panel, which names the model
            series.append(Series("text goal", mine["value_text"], COLOURS[(2 * k) % len(COLOURS)], group))
            image_goal = mine.get("image_goal", None if mine["success"] else "own last frame")
            if mine.get("value_image") is not None and image_goal != "own last frame":
                # a failure's own last frame is no goal: older evaluations scored it so, and are not shown
                series.append(Series("image goal" + (f": {image_goal}" if image_goal else ""),
                                     mine["value_image"], COLOURS[(2 * k + 1) % len(COLOURS)], group))
            vocs[name] = voc(mine["value_text"])
        reward = Series(f"{names[0] + ': ' if len(names) > 1 else ''}reward, text goal",
                        potential_rewards(c["value_text"]), "#444444")
        episodes.append(EpisodeView(name=f"episode {index}", task=c["text"], length=length,
                                    frames=list(dataset.read_frames(index, kept)), kept=kept, series=series,
                                    success=c["success"], voc=vocs, reward=reward))
    confusion = None
    if "confusion" in first:
        confusion = (first["confusion"], first["goals"], f"goal confusion ({names[0]}): mean final value S(last "
                                                         f"frame, goal text)")
    recorded = source.get("model")
    if isinstance(recorded, dict):  # a fingerprint-like record: {"model": ..., "arch": ...}
        recorded = recorded.get("model") or recorded.get("arch")
    model_name = model_name or (str(recorded) if recorded else None)
    random_weights = bool(random_weights or source.get("random_weights"))
    title = f"reward report: {folder.name}" + (f" ({' vs '.join(names)})" if len(names) > 1 else "")
    subtitle = f"{len(episodes)} episodes of {source['data']}" + (
        f", camera {source['camera']}" if source.get("camera") else "")
    return write_report(Path(out) if out else folder / "report.html", episodes, title=title, metrics=metrics,
                        confusion=confusion, image_size=source.get("image_size"), subtitle=subtitle,
                        model_name=model_name, random_weights=random_weights)


def _episode_success(clip) -> bool | None:
    """The success label of the dataset episode a clip was read from (None: a video, or no labels)."""
    from .data import open_dataset

    source = clip.source
    if source.get("data") is None or source.get("episode") is None:
        return None
    dataset = open_dataset(source["data"], camera=source.get("camera"), frame_offset=source.get("frame_offset", 0))
    return dataset.episodes[int(source["episode"])].success


def report_from_video(model, clip, out: str | Path, *, text: str | None = None,
                      goal_image=None, units: str = "similarity", model_name: str | None = None,
                      random_weights: bool = False, success: bool | None = None) -> Path:
    """The report of one clip (a `data.Clip`, or a video file / frame folder path) against a text and/or
    image goal, as `liv reward`. The page names `model_name` (with a warning when `random_weights`);
    a dataset episode's success label is shown (read from its dataset unless `success` is given)."""
    from .data import Clip, read_clip
    from .metrics import voc
    from .reward import RewardModel, potential_rewards

    if not isinstance(clip, Clip):
        clip = read_clip(clip)
    frames = clip.frames
    values = RewardModel(model, text=text, image=goal_image, units=units).values_all(frames)
    labels = {"text": f"text goal: {text}", "image": "image goal"}
    series = [Series(labels[n], v, COLOURS[k]) for k, (n, v) in enumerate(values.items())]
    primary = "text" if "text" in values else "image"
    kept = kept_frames(len(frames))
    episode = EpisodeView(name=clip.name, task=text or "(image goal)", length=len(frames),
                          frames=[frames[i] for i in kept], kept=kept, series=series,
                          success=_episode_success(clip) if success is None else success,
                          voc={"model": voc(values[primary])},
                          reward=Series(f"reward, {primary} goal", potential_rewards(values[primary]), "#444444"))
    return write_report(out, [episode], title=f"reward report: {clip.name}", image_size=model.image_size,
                        subtitle=f"{len(frames)} frames; units: {units}; {REWARD_NOTE}", model_name=model_name,
                        random_weights=random_weights)


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:16px 24px;color:#222}
h1{font-size:20px;margin:0 0 4px} h2{font-size:16px;margin:16px 0 8px} h3{font-size:13px;margin:4px 0}
.subtitle{color:#666;margin:0 0 8px;font-size:13px} .top{display:flex;gap:32px;flex-wrap:wrap}
.model{margin:0 0 4px;font-size:13px} .model .warning{color:#b00020;font-weight:600}
table{border-collapse:collapse;font-size:12px} td,th{padding:3px 8px;border-bottom:1px solid #eee;text-align:right}
th:first-child,td:first-child{text-align:left} .notes{font-size:12px;color:#a15c00;max-width:520px}
.confusion td{text-align:center;min-width:44px} .confusion th.goal{writing-mode:vertical-rl;transform:rotate(180deg)}
tr.episode{cursor:pointer} tr.episode:hover{background:#f2f6fb} tr.episode.selected{background:#dbe8f7}
.flag{text-align:center} td.sub{padding-left:20px;color:#444}
td.name,td.sub{max-width:460px} code.key{font-size:10px;color:#999} .explain{font-size:11px;color:#777;margin-top:1px}
.note{font-size:12px;color:#555;max-width:880px;margin:0 0 8px}
.player{display:flex;gap:16px;align-items:flex-start;flex-wrap:wrap}
.charts,#value-charts{display:flex;flex-direction:column;gap:4px}
.stage img{width:224px;height:224px;image-rendering:pixelated;border:1px solid #ccc;background:#000}
#frame-label{font-size:12px;color:#555;margin-top:4px} .controls{display:flex;gap:12px;align-items:center;margin:8px 0}
#slider{width:560px} .hint{font-size:11px;color:#888} svg text{font-size:11px;fill:#555}
button{font-size:13px;padding:3px 10px}
"""

_JS = r"""
(function () {
  const data = JSON.parse(document.getElementById('report-data').textContent);
  const SVG = 'http://www.w3.org/2000/svg';
  const img = document.getElementById('frame'), slider = document.getElementById('slider');
  const label = document.getElementById('frame-label'), playButton = document.getElementById('play');
  const valueCharts = document.getElementById('value-charts'), rewardChart = document.getElementById('reward-chart');
  let charts = [document.getElementById('chart'), rewardChart];  // the value panels, then the reward's
  const M = {left: 56, right: 170, top: 20, bottom: 22}, MIN_LEFT = 56;  // M.left grows to fit the value labels
  let current = null, frame = 0, timer = null;

  function el(name, attrs, parent) {
    const e = document.createElementNS(SVG, name);
    for (const k in attrs) e.setAttribute(k, attrs[k]);
    if (parent) parent.appendChild(e);
    return e;
  }
  function fmt(v, span) {
    const digits = Math.max(0, Math.min(6, 2 - Math.floor(Math.log10(span || 1))));
    return (Math.abs(v) < 0.5 * Math.pow(10, -digits) ? 0 : v).toFixed(digits);
  }
  function scales(svg, n, lists) {
    const w = +svg.getAttribute('width'), h = +svg.getAttribute('height');
    let lo = Infinity, hi = -Infinity;
    for (const v of lists) for (const x of v) { if (x < lo) lo = x; if (x > hi) hi = x; }
    if (!isFinite(lo) || !isFinite(hi)) { lo = 0; hi = 0; }  // no values (a 1-frame clip has no reward)
    if (!(hi > lo)) { lo -= 0.5; hi += 0.5; }
    const pad = 0.05 * (hi - lo); lo -= pad; hi += pad;
    return {w, h, lo, hi,
      x: t => M.left + (n > 1 ? t / (n - 1) : 0) * (w - M.left - M.right),
      y: v => M.top + (1 - (v - lo) / (hi - lo)) * (h - M.top - M.bottom),
      frameAt: px => Math.max(0, Math.min(n - 1, Math.round((px - M.left) / (w - M.left - M.right) * (n - 1))))};
  }
  function ticks(s) { return [s.lo, (s.lo + s.hi) / 2, s.hi]; }
  function fitLeftMargin(ep, panels) {
    // the value labels end 4 px left of the axis: room for the widest one (an untrained model's values
    // differ in the 5th decimal: "-0.000043"), the same on every panel so they share one time axis
    const probe = el('text', {x: 0, y: -100}, charts[0]);
    let widest = 0;
    for (const [svg, series] of panels) {
      const s = scales(svg, ep.length, series.map(c => c.values));
      for (const v of ticks(s)) {
        probe.textContent = fmt(v, s.hi - s.lo);
        widest = Math.max(widest, probe.getComputedTextLength());
      }
    }
    charts[0].removeChild(probe);
    M.left = Math.max(MIN_LEFT, Math.ceil(widest) + 12);
  }
  function groups(ep) {
    // one panel per model, in the order its curves come: [[name, [series...]], ...]
    const out = [];
    for (const c of ep.series) {
      const name = c.group || '', found = out.find(g => g[0] === name);
      if (found) found[1].push(c); else out.push([name, [c]]);
    }
    return out;
  }
  function valuePanels(n) {
    // #chart is the first; the others are made (or removed) to fit, each its own value axis
    const first = document.getElementById('chart'), height = n > 1 ? 190 : 260;
    while (valueCharts.children.length > n) valueCharts.removeChild(valueCharts.lastChild);
    while (valueCharts.children.length < n) {
      el('svg', {id: 'chart-' + valueCharts.children.length, width: first.getAttribute('width')}, valueCharts);
    }
    const svgs = Array.from(valueCharts.children);
    for (const svg of svgs) svg.setAttribute('height', height);
    return svgs;
  }
  function drawPanel(svg, ep, series, yLabel, withXLabel) {
    while (svg.firstChild) svg.removeChild(svg.firstChild);
    const s = scales(svg, ep.length, series.map(c => c.values));
    el('line', {x1: M.left, x2: s.w - M.right, y1: s.h - M.bottom, y2: s.h - M.bottom, stroke: '#999'}, svg);
    el('line', {x1: M.left, x2: M.left, y1: M.top, y2: s.h - M.bottom, stroke: '#999'}, svg);
    for (const v of ticks(s)) {
      el('text', {x: M.left - 4, y: s.y(v) + 4, 'text-anchor': 'end'}, svg).textContent = fmt(v, s.hi - s.lo);
    }
    if (withXLabel) {
      el('text', {x: M.left, y: s.h - 6}, svg).textContent = '0';
      el('text', {x: s.w - M.right, y: s.h - 6, 'text-anchor': 'end'}, svg).textContent = String(ep.length - 1);
      el('text', {x: (M.left + s.w - M.right) / 2, y: s.h - 6, 'text-anchor': 'middle'}, svg).textContent = 'frame';
    }
    el('text', {x: M.left, y: 12}, svg).textContent = yLabel;
    const cursor = el('line', {class: 'cursor', y1: M.top, y2: s.h - M.bottom, stroke: '#bbb',
                               'stroke-dasharray': '3,3'}, svg);
    const markers = [];
    series.forEach((c, j) => {
      const pts = c.values.map((v, t) => s.x(t).toFixed(1) + ',' + s.y(v).toFixed(1)).join(' ');
      el('polyline', {points: pts, fill: 'none', stroke: c.colour, 'stroke-width': 2}, svg);
      el('text', {x: s.w - M.right + 8, y: M.top + 12 + 14 * j, fill: c.colour,
                  style: 'fill:' + c.colour}, svg).textContent = c.label;
      // marker-k is the k-th curve of the episode (the reward's after them), whichever panel holds it
      const k = ep.series.indexOf(c);
      markers.push({c, dot: el('circle', {r: 4, fill: c.colour, stroke: '#fff', 'stroke-width': 1, class: 'marker',
                                          id: 'marker-' + (k < 0 ? ep.series.length : k)}, svg)});
    });
    svg.frameAt = s.frameAt;
    if (!svg.hasHoverListener) {  // once per element: a panel is redrawn for every episode opened
      svg.hasHoverListener = true;
      svg.addEventListener('mousemove', ev => {
        const box = svg.getBoundingClientRect();
        show(svg.frameAt((ev.clientX - box.left) * +svg.getAttribute('width') / box.width));
      });
    }
    return {s, cursor, markers};
  }
  function nearestKept(ep, t) {
    let best = 0;
    for (let i = 0; i < ep.kept.length; i++) if (Math.abs(ep.kept[i] - t) < Math.abs(ep.kept[best] - t)) best = i;
    return best;
  }
  function show(t) {
    if (!current) return;
    const ep = current.ep;
    frame = Math.max(0, Math.min(ep.length - 1, t | 0));
    slider.value = frame;
    const k = nearestKept(ep, frame), shown = ep.kept[k];
    img.src = ep.frames[k];
    img.dataset.frame = shown;
    label.textContent = 'frame ' + frame + ' of 0–' + (ep.length - 1) + ' (' + ep.length + ' frames)'
      + (shown !== frame ? '; showing kept frame ' + shown : '');
    for (const panel of current.panels) {
      panel.cursor.setAttribute('x1', panel.s.x(shown)); panel.cursor.setAttribute('x2', panel.s.x(shown));
      for (const m of panel.markers) {
        // a reward series has no value at the last frame: no transition starts there
        const i = shown, v = m.c.values[i], has = i < m.c.values.length;
        m.dot.style.display = has ? '' : 'none';
        if (!has) continue;
        m.dot.setAttribute('cx', panel.s.x(i)); m.dot.setAttribute('cy', panel.s.y(v));
        m.dot.setAttribute('data-frame', i); m.dot.setAttribute('data-value', v);
      }
    }
  }
  function open(index) {
    stop();
    const ep = data.episodes[index];
    document.querySelectorAll('tr.episode').forEach(r => r.classList.toggle('selected', +r.dataset.index === index));
    document.getElementById('player-title').textContent = ep.name + ': ' + ep.task;
    const parts = groups(ep), svgs = valuePanels(parts.length);
    charts = svgs.concat([rewardChart]);
    fitLeftMargin(ep, parts.map((g, k) => [svgs[k], g[1]]).concat(ep.reward ? [[rewardChart, [ep.reward]]] : []));
    const panels = parts.map((g, k) => drawPanel(svgs[k], ep, g[1],
      parts.length > 1 ? 'value S of ' + g[0] + ' (its own scale)' : 'value S', !ep.reward && k === parts.length - 1));
    if (ep.reward) panels.push(drawPanel(rewardChart, ep, [ep.reward], 'reward', true));
    rewardChart.style.display = ep.reward ? '' : 'none';
    slider.max = ep.length - 1;
    current = {index, ep, panels};
    document.body.dataset.episode = index;
    show(0);
  }
  function stop() { if (timer) { clearInterval(timer); timer = null; } playButton.textContent = '▶ play'; }
  function play() {
    if (timer) return stop();
    if (frame >= current.ep.length - 1) show(0);
    playButton.textContent = '❚❚ pause';
    timer = setInterval(() => { if (frame >= current.ep.length - 1) stop(); else show(frame + 1); }, 100);
  }
  slider.addEventListener('input', () => show(+slider.value));
  playButton.addEventListener('click', play);
  document.querySelectorAll('tr.episode').forEach(r => {
    r.addEventListener('click', () => {
      open(+r.dataset.index); document.getElementById('player').scrollIntoView({block: 'nearest'});
    });
  });
  document.addEventListener('keydown', ev => {
    if (ev.target.tagName === 'INPUT' && ev.key !== ' ') return;  // the slider steps itself
    if (ev.key === ' ') { ev.preventDefault(); play(); }
    else if (ev.key === 'ArrowRight') { ev.preventDefault(); stop(); show(frame + 1); }
    else if (ev.key === 'ArrowLeft') { ev.preventDefault(); stop(); show(frame - 1); }
  });
  window.report = {open, show, data};
  open(0);
})();
"""


@optional_flags
@dataclass
class ReportArgs:
    """A self-contained HTML reward report (open it from disk, offline): the metrics, the goal confusion
    and every episode with a player (frames beside their value curves). Either --eval DIR (an
    eval-reward output, or a quickstart folder: trained vs untrained), or --video V, or --data DS
    --episode N, with a goal."""

    eval: Optional[Path] = None
    """An `liv eval-reward` output folder or a `liv quickstart` folder."""
    data: Optional[Path] = None
    """With --episode: the dataset whose episode to score. With --eval: the dataset, when it is no longer
    where the evaluation recorded it."""
    episode: Optional[int] = None
    """With --data: the episode to score (0-based)."""
    read: Read = field(default_factory=ReadOptions)
    video: Optional[Path] = None
    """An mp4/webm file or a frame folder, scored against --text and/or --goal-image."""
    weights: Model = field(default_factory=ModelSpec)
    text: Optional[str] = None
    """With --video or --episode: the text goal (with --episode and no goal: the episode's instruction)."""
    goal_image: Optional[Path] = None
    """With --video or --episode: the image goal (a PNG/JPEG)."""
    out: Optional[Path] = None
    """The .html file to write (default: DIR/report.html with --eval, V_report.html beside --video,
    report_episode_N.html in the working folder with --episode). A page inside what it reads (a dataset,
    one a video belongs to, a model folder) is refused, given or default: give --out elsewhere. A page
    there is replaced only when open-liv wrote it: see --overwrite."""
    overwrite: bool = False
    """Replace an --out file that open-liv did not write."""


def _evaluated_datasets(folder: Path) -> list[Path]:
    """The datasets an evaluation folder (eval-reward's, or a quickstart's eval/<model>/) records it read."""
    found = []
    for metrics in [folder / "metrics.json", *sorted(folder.glob("eval/*/metrics.json"))]:
        try:
            data = json.loads(metrics.read_text()).get("source", {}).get("data")
        except (OSError, ValueError, AttributeError):
            continue
        if data:
            found.append(Path(data))
    return found


def report(args: ReportArgs) -> Path:
    """`liv report`: the page of an evaluation folder, a video or an episode, after its flags and its output
    are checked (an .html file, never one of the inputs); returns the page's path."""
    from .jobs import SettingError, check_replaceable, literal, refuse_inputs, writable_dir
    from .runs import input_paths
    from .scoring import clip_and_goal

    if args.out is not None and args.out.is_dir():
        raise SettingError("{} " + literal(args.out) + " is a folder; give the .html file to write", "out")
    if args.out is not None and args.out.suffix.lower() not in (".html", ".htm"):
        raise SettingError("{} " + literal(args.out) + ": give an .html file to write (the report is one HTML page)",
                           "out")
    sources = [name for name, given in (("eval", args.eval), ("video", args.video), ("episode", args.episode))
               if given is not None]
    if len(sources) != 1:
        got = ("; got " + " and ".join("{}" for _ in sources)) if sources else ""
        raise SettingError("give one of {} DIR (an evaluation), {} V or {} DS {} N (with a goal)" + got, "eval",
                           "video", "data", "episode", *sources)
    if args.eval is not None:
        if args.text is not None or args.goal_image is not None:
            raise SettingError("{} and {} go with {} or {}; an evaluation has its own goals", "text", "goal_image",
                               "video", "episode")
        if args.read.given():
            raise SettingError("{} and {} go with {} {}; an evaluation records its own", "camera", "frame_offset",
                               "data", "episode")
        out = args.out if args.out is not None else args.eval / "report.html"
        refuse_inputs(out, [args.data, *_evaluated_datasets(args.eval)], "report", default=args.out is None)
        check_replaceable(out, "--out", overwrite=args.overwrite)
        writable_dir(out.parent)
        path = report_from_evaluation(args.eval, out, data=args.data)
    else:
        args.weights.check()
        if args.out is not None:
            out = args.out
        elif args.video is not None:
            video = args.video.resolve()  # `--video .` has no name of its own
            out = video.with_name(f"{video.stem}_report.html")
        else:
            out = Path(f"report_episode_{args.episode}.html")
        # (a default page, in the working folder or beside the video, is refused as a given one is)
        refuse_inputs(out, [args.video, args.data, args.goal_image, *input_paths([args.weights])], "report",
                      default=args.out is None)
        check_replaceable(out, "--out", overwrite=args.overwrite)
        writable_dir(out.parent)
        clip, texts, goals = clip_and_goal(args, "report")
        path = report_from_video(args.weights.load(), clip, out, text=next(iter(texts), None),
                                 goal_image=next(iter(goals), None),
                                 model_name=args.weights.name(), random_weights=args.weights.random_init())
    return path
