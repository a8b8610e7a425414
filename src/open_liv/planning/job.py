"""`liv plan`'s folder job: episodes planned in a process pool, each saved as it finishes, a rerun
with the same settings continuing a killed one, then the summary, the value curves and the videos."""

from __future__ import annotations

from typing import Any, Callable, Iterator

import numpy as np

from ..jobs import SettingError, atomic_write_json, check_settings, claimed_folder, map_in_processes
from ..runs import input_paths
from .config import PlanArgs, check_training_suite, goal_marker_warning
from .protocol import WARM_STARTS, EpisodeRunner, PlanSettings, oracle_reference

_runner: EpisodeRunner | None = None


def _start_worker(settings: PlanSettings) -> None:
    global _runner
    _runner = EpisodeRunner(settings)


def _run_in_worker(episode: int) -> dict[str, Any]:
    assert _runner is not None
    return _runner.run(episode)


def plan_episodes(settings: PlanSettings, episodes: list[int], *, workers: int = 1,
                  model=None) -> Iterator[dict[str, Any]]:
    """Plan each episode (index into the held-out placements) and yield its summary as it finishes, in
    any order with workers > 1 (one env and one model per process, each with cores / workers threads).
    `model`: the reward's model, loaded already (one worker plans with it instead of loading it again).
    The settings are validated here, once, never in the workers."""
    settings.validate()
    return _plan_episodes(settings, episodes, workers, model)


def _plan_episodes(settings: PlanSettings, episodes: list[int], workers: int, model) -> Iterator[dict[str, Any]]:
    if not episodes:
        return
    if min(workers, len(episodes)) <= 1:
        runner = EpisodeRunner(settings, model=model)
        try:
            for episode in episodes:
                yield runner.run(episode)
        finally:
            runner.close()
        return
    yield from map_in_processes(_run_in_worker, episodes, workers=workers, initializer=_start_worker,
                                initargs=(settings,), ordered=False)


def settings_record(settings: PlanSettings, model_id: str | None) -> dict[str, Any]:
    """What a folder's episodes depend on (JSON): a rerun with other settings must not mix into it."""
    import dataclasses
    import hashlib

    record = {k: v for k, v in dataclasses.asdict(settings).items()
              if k not in ("model", "goal_image", "record_episodes")}
    record["text"] = settings.goal_text() if settings.reward == "model" else settings.text
    record["mppi"]["beta"] = list(settings.mppi.beta)
    for planner in ("cem", "mppi"):  # only the planner in use
        if settings.planner != planner:
            del record[planner]
    if not record["hide_goal_marker"]:  # at its default it stays out: older folders still match
        del record["hide_goal_marker"]
    if record["suite"] == "metaworld":  # likewise (folders from before the suite interface)
        del record["suite"]
    defaults = {"cem": {"select": "best", "clip_samples": True}, "mppi": {"shift_fill": "repeat"}}
    for planner, options in defaults.items():  # options at their defaults stay out: older folders still match
        for name, default in options.items():
            if planner in record and record[planner].get(name) == default:
                del record[planner][name]
    record["model"] = model_id if settings.reward == "model" else None
    record["goal_image"] = (None if settings.goal_image is None
                            else hashlib.sha256(np.ascontiguousarray(settings.goal_image).tobytes()).hexdigest()[:16])
    return record


def plan_model_id(model) -> str:
    """The model part of a plan folder's settings, arch-weights-autocast-backend, of a ModelSpec or a
    loaded model (a spec's model converts its inference engine here, once, not in every worker)."""
    from ..modelspec import ModelSpec, model_fingerprint

    if isinstance(model, ModelSpec):
        model = model.load()
        model.inference_engine()
    identity = model_fingerprint(model)
    return f"{identity['arch']}-{identity['weights']}-{identity['autocast'] or 'fp32'}-{identity['backend']}"


def plan_to_folder(settings: PlanSettings, episodes: int, out, *, model_id: str | None = None, workers: int = 1,
                   videos: int = 2, progress: bool = True, fps: int = 10, model=None) -> dict[str, Any]:
    """Plan `episodes` episodes and write OUT/episodes/episode_NNN.json as each finishes, then
    OUT/summary.json, OUT/values.png (per-episode value curves) and OUT/videos/episode_NNN.{mp4,gif} of
    the first `videos` episodes with the instruction on the frame. A rerun continues a killed one
    (finished episodes are kept); OUT must not hold episodes planned with other settings. `model`: as
    in `plan_episodes`."""
    settings.validate()
    return _plan_to_folder(settings, episodes, out, model_id=model_id, workers=workers, videos=videos,
                           progress=progress, fps=fps, model=model)


def _plan_to_folder(settings: PlanSettings, episodes: int, out, *, model_id: str | None, workers: int,
                    videos: int, progress: bool, fps: int, model) -> dict[str, Any]:
    import dataclasses
    import json
    from pathlib import Path

    from tqdm.auto import tqdm

    from ..data.video import write_video
    from ..plots import captioned, episode_values, write_gif

    if episodes < 1:
        raise SettingError("{} must be >= 1; got " + str(episodes), "episodes")
    out = Path(out)
    if settings.reward == "model" and model_id is None:
        model_id = plan_model_id(settings.model)
    record = settings_record(settings, model_id)
    out.mkdir(parents=True, exist_ok=True)

    def hint(differ: list[str], saved: dict) -> str:
        return (f"; the default warm start is now the planning study's k for the task: pass "
                f"--steps-before-success {saved['steps_before_success']} to continue this folder"
                if "steps_before_success" in differ and "steps_before_success" in saved else "")

    check_settings(out / "settings.json", record, holds="episodes planned", remedy="pick another --out or delete it",
                   hint=hint)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    path = lambda i: out / "episodes" / f"episode_{i:03d}.json"  # noqa: E731
    todo = [i for i in range(episodes) if not path(i).exists()]
    videos = min(videos, episodes)
    lost = [i for i in range(videos) if i not in todo and not (out / "videos" / f"episode_{i:03d}.gif").exists()
            and "skipped" not in json.loads(path(i).read_text())]
    todo = sorted(set(todo) | set(lost))  # a video lost to a kill is planned again
    settings = dataclasses.replace(settings, record_episodes=videos)
    if settings.reward == "oracle":
        caption = f"oracle: {settings.task}"
    else:
        caption = settings.goal_text() or f"goal image ({settings.task})"
    bar = tqdm(total=episodes, initial=episodes - len(todo), desc=f"plan {settings.task} ({settings.planner})",
               unit="episode", disable=not progress)
    try:
        for result in _plan_episodes(settings, todo, workers, model):
            frames = result.pop("frames", None)
            if frames is not None:
                (out / "videos").mkdir(exist_ok=True)
                flags = [""] + ["success" if result["first_success"] is not None and t >= result["first_success"]
                                else "" for t in range(len(frames) - 1)]
                shown = captioned(frames, caption, flags=flags)
                stem = out / "videos" / f"episode_{result['episode']:03d}"
                write_video(stem.with_suffix(".mp4"), shown, fps=fps)
                write_gif(shown, stem.with_suffix(".gif"), fps=fps)
            atomic_write_json(path(result["episode"]), result, indent=None)
            bar.update(1)
    finally:
        bar.close()
    results = [json.loads(path(i).read_text()) for i in range(episodes)]
    played = [r for r in results if "skipped" not in r]
    summary = {**{k: record[k] for k in ("task", "planner", "reward", "text", "steps_before_success", "model")},
               "episodes": len(played), "successes": sum(r["success"] for r in played),
               "success_rate": float(np.mean([r["success"] for r in played])) if played else None,
               "skipped": len(results) - len(played),
               "candidate_success_rate": (float(np.mean([bool(r["candidate_reached"]) for r in played]))
                                          if played and all(r.get("candidate_reached") is not None for r in played)
                                          else None),
               "seconds_per_episode": float(np.mean([r["seconds"]["total"] for r in played])) if played else None,
               "seconds_split": {k: float(np.mean([r["seconds"].get(k, 0.0) for r in played]))
                                 for k in ("physics", "render", "score", "execute")} if played else {},
               "settings": record}
    ceiling = oracle_reference(settings.task, settings.steps_before_success, settings.suite)
    summary["oracle_reference"] = None if ceiling is None else {"steps_before_success": ceiling[0],
                                                              "success_rate": ceiling[1], "episodes": 20}
    atomic_write_json(out / "summary.json", summary)
    curves = [{"values": r["values"] if r["values"] is not None else r["env_rewards"], "success": r["success"],
               "first_success": r["first_success"] if r["values"] is not None else
               (None if r["first_success"] is None else r["first_success"] - 1)} for r in played]
    if curves:
        episode_values(curves, out / "values.png", title=f"{settings.task}: \"{caption}\" ({settings.planner}, "
                       f"{summary['successes']}/{summary['episodes']} solved)",
                       ylabel="value S(frame, goal)" if settings.reward == "model" else "MetaWorld reward")
    return summary


def run_plan(config: PlanArgs, *, say: Callable[[str], None] = print, progress: bool = True) -> dict[str, Any]:
    """`liv plan`: validate, claim OUT, load the model once (its engine converted here, not in every
    worker), plan and write the folder (`plan_to_folder`); returns its summary."""
    config.validate()
    check_training_suite(config)  # a model trained in another suite is refused, naming both
    goal_marker_warning(config)  # the model's training renders, where its run records them
    with claimed_folder(config.out, "plan", own_files=("settings.json",),  # locked while it is planned
                        inputs=input_paths([config.model, config.goal_image])):
        return _plan_claimed(config, say, progress)


def _plan_claimed(config: PlanArgs, say: Callable[[str], None], progress: bool) -> dict[str, Any]:
    from ..envs.rendering import select_gl_backend
    from ..tasks import get_task

    select_gl_backend()
    model_id, image_size, model = None, None, None
    if config.planner != "random" and config.reward == "model":
        model = config.model.load()
        model.inference_engine()  # converts (and caches) once here, not in every worker
        model_id, image_size = plan_model_id(model), model.image_size
    settings = config.settings(image_size)  # validated there, once
    if config.steps_before_success is None:
        measured = config.suite == "metaworld" and get_task(config.task).name in WARM_STARTS
        say(f"warm start: {settings.steps_before_success} expert steps before success ("
            + ("the planning study's k for this task" if measured else "the planning study did not measure this "
               "task; the default") + "; --steps-before-success changes it)")
    return _plan_to_folder(settings, config.episodes, config.out, model_id=model_id, workers=config.workers,
                           videos=config.videos, progress=progress, fps=10, model=model)
