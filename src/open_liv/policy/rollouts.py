"""Rollout evaluation of BC policies in their suite (MetaWorld, the kitchen): held-out placements, the frame
rendered at the training size and camera and embedded by the same frozen encoder, the envs of a task stepped
as one batch, tasks split over processes. Success = the suite's success flag at any step within `max_steps`
(an episode stops at its first success). The simulator is reached only through `envs.suite`."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ..envs.placements import bc_eval_seeds
from ..jobs import SettingError, atomic_write_json, literal, lock_folder, map_in_processes
from ..modelspec import ModelSpec
from .cloning import InputLayout, load_policy, policy_inputs, task_codes

STATE_DIM = 18  # the state the demos record: MetaWorld's current half observation, the kitchen arm's joints
ACTION_DIM = 4  # MetaWorld's arm: hand xyz and gripper (a policy's suite gives its own: `Suite.action_dim`)


def policy_suite(meta: dict) -> str:
    """The suite a policy's demos were made in (runs from before the suite interface: MetaWorld)."""
    return str(meta.get("suite") or "metaworld")


PLACEMENTS_PER_TASK = 100  # bc_eval_seeds spaces the tasks' first seeds 100 apart


def placement_seeds(task: str, episodes: int, offset: int = 0) -> list[int]:
    """Reset seeds of a task's evaluation episodes (`envs.placements`: no demo or planning placement)."""
    return bc_eval_seeds(task, episodes, offset)


class PolicyActor:
    """A frozen encoder + BC policy acting on batches of (frame, observation) for one instruction."""

    def __init__(self, policy, layout: InputLayout, encoder):
        self.policy, self.layout, self.encoder = policy, layout, encoder
        self._codes: dict[str, np.ndarray] = {}

    def __call__(self, frames: np.ndarray, obs: np.ndarray, text: str) -> np.ndarray:
        from ..reward import encode_frames

        if text not in self._codes:
            self._codes[text] = task_codes(self.layout, [text], self.encoder)
        image = encode_frames(self.encoder, frames).numpy() if self.layout.image_dim else None
        x = policy_inputs(self.layout, image, np.repeat(self._codes[text], len(obs), 0), obs[:, :STATE_DIM])
        with torch.no_grad():
            return np.clip(self.policy(torch.from_numpy(x)).numpy(), -1.0, 1.0)


@dataclass
class TaskRollouts:
    task: str
    success: list[bool]
    first_success: list[int | None]
    frames: list[np.ndarray]
    """Recorded episodes' frames (T,H,W,3), the first `record` episodes."""
    actions: list[np.ndarray]

    @property
    def rate(self) -> float:
        return float(np.mean(self.success))


def rollout_task(envs: list, seeds: list[int], act: Callable[[np.ndarray, np.ndarray], np.ndarray], *,
                 max_steps: int = 150, record: int = 0) -> TaskRollouts:
    """Run one episode per env from placement `seeds[i]`, all envs stepped together: `act(frames, obs)`
    gets the frames and observations of the envs still running and returns their actions."""
    obs = [env.reset(seed=int(s))[0] for env, s in zip(envs, seeds)]
    n = len(envs)
    success, first = [False] * n, [None] * n
    recorded = [[] for _ in range(min(record, n))]
    actions = [[] for _ in range(n)]
    active = list(range(n))
    for t in range(max_steps):
        frames = np.stack([envs[i].render() for i in active])
        for j, i in enumerate(active):
            if i < len(recorded):
                recorded[i].append(frames[j])
        chosen = np.asarray(act(frames, np.stack([obs[i] for i in active])))
        still = []
        for j, i in enumerate(active):
            obs[i], _, _, truncated, info = envs[i].step(chosen[j])
            actions[i].append(np.asarray(chosen[j], dtype=np.float32))
            if info["success"]:
                success[i], first[i] = True, t
            elif not truncated:
                still.append(i)
        active = still
        if not active:
            break
    for i in range(len(recorded)):  # the frame after the last step
        recorded[i].append(envs[i].render())
    dim = int(envs[0].action_space.shape[0])
    return TaskRollouts(envs[0].task.name, success, first, [np.stack(r) for r in recorded],
                        [np.stack(a) if a else np.zeros((0, dim), np.float32) for a in actions])


def h264_cosine(encoder, frames: np.ndarray, *, fps: int = 80) -> float:
    """Mean cosine between the embedding of each rendered frame and that of its h264-decoded copy
    (training frames come from mp4 with the demo writer's settings; rollout frames are raw renders)."""
    import tempfile

    from ..data.video import decode_indices, write_video
    from ..reward import encode_frames

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frames.mp4"
        write_video(path, frames, fps, gop=2, crf=23)
        decoded = np.stack(decode_indices(path, range(len(frames))))
    a, b = encode_frames(encoder, frames), encode_frames(encoder, decoded)
    return float(torch.nn.functional.cosine_similarity(a, b, dim=-1).mean())


def choose_videos(success: list[bool], videos: int | None) -> list[int]:
    """The episodes to film: `videos=None` the first success and the first failure (where there are
    both); N the first N, successes and failures taken in turn while both last."""
    wins = [i for i, ok in enumerate(success) if ok]
    losses = [i for i, ok in enumerate(success) if not ok]
    if videos is None:
        return sorted(wins[:1] + losses[:1])
    chosen: list[int] = []
    while len(chosen) < min(videos, len(success)):
        for pool in (wins, losses):
            if pool and len(chosen) < videos:
                chosen.append(pool.pop(0))
    return sorted(chosen)


@dataclass
class RolloutShare:
    """One process's share of `evaluate_run`: every checkpoint on some of the tasks."""

    run: str
    checkpoints: list[str]
    tasks: list[str]
    episodes: int
    max_steps: int
    videos: int | None
    progress: bool = True
    position: int = 0
    offset: int = 0  # of the placement seeds: placement_set x episodes


def rollout_label(task: str, step: int, index: int, checkpoints: int) -> str:
    """The bc eval bar's description while one task rolls out at one checkpoint: both named, so the
    numbers beside it never read as another checkpoint's."""
    return f"bc eval {task} at step {step} (checkpoint {index + 1}/{checkpoints})"


def rollout_done(task: str, step: int, successes: int, episodes: int, done: dict[str, dict], tasks: int) -> str:
    """The text beside the bc eval bar once a task's rollout at one checkpoint ends: that rollout, and
    its checkpoint's mean success over the tasks done so far (`done`: task -> record), each with its step."""
    mean = np.mean([r["success"] for r in done.values()])
    return (f"done: {task} at step {step}, {successes}/{episodes}; "
            f"step {step}: {mean:.0%} over {len(done)}/{tasks} tasks")


def _evaluate_tasks(share: RolloutShare) -> dict:
    """One process's share: every checkpoint on its tasks (the encoder and envs built once)."""
    run, checkpoints, tasks, episodes = share.run, share.checkpoints, share.tasks, share.episodes
    max_steps, videos, progress, position = share.max_steps, share.videos, share.progress, share.position
    offset = share.offset
    from tqdm.auto import tqdm

    from ..envs.suite import get_suite

    _, meta, _ = load_policy(Path(run), Path(checkpoints[0]))
    suite = get_suite(policy_suite(meta))
    layout = InputLayout(**{f.name: meta["layout"][f.name] for f in fields(InputLayout)})
    needs_encoder = layout.image_dim > 0 or layout.task_encoding == "text"
    encoder = ModelSpec.from_dict(meta["config"]["encoder"]).load() if needs_encoder else None
    if encoder is not None and meta.get("encoder_weights"):
        from ..backends import weights_hash

        if weights_hash(encoder) != meta["encoder_weights"]:
            raise ValueError(f"{run}: the encoder {meta['config']['encoder'].get('model')} is not the one the policy "
                             f"was trained on (its weights changed); evaluate with the training encoder")
    out: dict[str, Any] = {"per_checkpoint": {}, "videos": {}, "h264_cosine": {}}
    bar = tqdm(total=len(tasks) * len(checkpoints) * episodes, desc=f"bc eval {', '.join(tasks)}", unit="episode",
               position=position, disable=not progress)
    for task in tasks:
        text = suite.task(task).instruction
        options = {"hide_goal_marker": True} if meta.get("goal_marker") is False else {}  # absent: shown
        envs = [suite.env(task, size=meta["image_size"], camera=meta["camera"], **options) for _ in range(episodes)]
        try:
            for k, checkpoint in enumerate(checkpoints):
                policy, _, step = load_policy(Path(run), Path(checkpoint))
                bar.set_description(rollout_label(task, step, k, len(checkpoints)))
                actor = PolicyActor(policy, layout, encoder)
                last = k == len(checkpoints) - 1
                record = episodes if last and videos != 0 else 0  # chosen once their outcomes are known
                result = rollout_task(envs, placement_seeds(task, episodes, offset),
                                      lambda f, o: actor(f, o, text), max_steps=max_steps,  # noqa: B023
                                      record=max(record, 1 if k == 0 and layout.image_dim else 0))
                out["per_checkpoint"].setdefault(str(step), {})[task] = {
                    "success": result.rate, "episodes": len(result.success), "successes": int(sum(result.success)),
                    "first_success": result.first_success}
                if k == 0 and layout.image_dim and result.frames:
                    out["h264_cosine"][task] = h264_cosine(encoder, result.frames[0])
                if last and videos != 0:
                    out["videos"][task] = [(i, result.frames[i], result.first_success[i])
                                           for i in choose_videos(result.success, videos)]
                bar.set_postfix_str(rollout_done(task, step, int(sum(result.success)), episodes,
                                                 out["per_checkpoint"][str(step)], len(tasks)), refresh=False)
                bar.update(episodes)
        finally:
            for env in envs:
                env.close()
    bar.close()
    return out



def best_checkpoint(success: dict[int, float]) -> tuple[int, list[int]]:
    """The best of evaluated checkpoints (step -> mean success) and the other steps tied with it: of tied
    checkpoints the latest is picked (the policy trained longest at that success)."""
    top = max(success.values())
    tied = sorted(step for step, rate in success.items() if rate >= top - 1e-9)  # means of equal counts
    return tied[-1], tied[:-1]


def _log_success(path: Path, records: list[dict]) -> None:
    """Add an evaluation's success records to a run's metrics.jsonl; a checkpoint evaluated before has its
    old record replaced, so each step has one."""
    from ..jobs import append_file, atomic_write_text
    from .cloning import read_metrics

    steps = {r["step"] for r in records}
    kept = [r for r in read_metrics(path) if not ("success/mean" in r and r.get("step") in steps)]
    if path.is_file() and len(kept) < len(path.read_text().splitlines()):  # replaced: written anew, atomically
        atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in kept + records))
        return
    with append_file(path, f"the metrics log of {path.parent}") as log:
        log.write("".join(json.dumps(r) + "\n" for r in records))


def _remove_videos(folder: Path) -> int:
    """Remove the videos an evaluation wrote (TASK_epNN_success|failure.mp4/.gif); returns how many files."""
    import re

    if not folder.is_dir():
        return 0
    ours = [p for p in folder.iterdir() if re.fullmatch(r".+_ep\d+_(success|failure)\.(mp4|gif)", p.name)]
    for p in ours:
        p.unlink()
    if not any(folder.iterdir()):
        folder.rmdir()
    return len(ours)


def evaluate_run(run: str | Path, *, episodes_per_task: int = 10, max_steps: int = 150, checkpoints: str = "all",
                 tasks: list[str] | None = None, workers: int | None = None, videos: int | None = None,
                 placement_set: int = 0, progress: bool = True, suite: str | None = None) -> dict:
    """Roll out a run's checkpoints (`all`, `last`, or comma-separated steps) on held-out placements and
    write RUN/eval.json, success entries in RUN/metrics.jsonl, RUN/success.png and RUN/videos/: at the
    last checkpoint, per task, the first success and the first failure (`videos=None`), or N episodes
    (`choose_videos`), named TASK_epNN_success|failure.mp4/.gif. `placement_set` k rolls out on the k-th
    disjoint set of `episodes_per_task` placements per task: give each policy seed of a study its own set,
    so that placement noise is part of the spread between seeds. The run rolls out in the suite its demos
    were made in; `suite`, when given, must be that one."""
    wanted = None
    if checkpoints not in ("all", "last"):
        try:
            wanted = {int(s) for s in checkpoints.split(",") if s.strip()}
        except ValueError:
            raise SettingError("{} " + literal(repr(checkpoints)) + ": give all, last, or comma-separated steps "
                               "such as 2000,4000", "checkpoints") from None
        if not wanted:
            raise SettingError("{} " + literal(repr(checkpoints)) + ": no step given", "checkpoints")
    if videos is not None and videos < 0:
        raise SettingError("{} must be >= 0 (0: none); got " + literal(videos), "videos")
    if workers is not None and workers < 1:
        raise SettingError("{} must be >= 1; got " + literal(workers), "workers")
    if episodes_per_task < 1 or max_steps < 1:
        raise SettingError("{} and {} must be >= 1; got " + literal(f"{episodes_per_task}, {max_steps}"),
                           "episodes_per_task", "max_steps")
    if placement_set < 0 or (placement_set + 1) * episodes_per_task > PLACEMENTS_PER_TASK:
        raise SettingError("{} x {} must stay within a task's " + literal(PLACEMENTS_PER_TASK) + " evaluation "
                           "placements; got " + literal(f"{placement_set} x {episodes_per_task}"),
                           "placement_set", "episodes_per_task")
    run = Path(run)
    if suite is not None:  # before the checkpoints are read: a run of another suite is named at once
        from ..envs.suite import check_same_suite
        from .cloning import read_policy_meta

        check_same_suite(suite, policy_suite(read_policy_meta(run, checked=False)), f"{run}: the policy (its demos)")
    _, meta, _ = load_policy(run)
    with lock_folder(run, "bc eval", "--run"):  # a training or another evaluation of the run is refused meanwhile
        return _evaluate_locked(run, meta, episodes_per_task, max_steps, checkpoints, wanted, tasks, workers,
                                videos, placement_set, progress)


def _evaluate_locked(run: Path, meta: dict, episodes_per_task: int, max_steps: int, checkpoints: str, wanted,
                     tasks, workers, videos, placement_set: int, progress: bool) -> dict:
    import os

    from ..data.video import write_video
    from ..envs.suite import get_suite, suite_tasks
    from ..plots import captioned, write_gif
    from .cloning import checkpoint_paths

    suite = get_suite(policy_suite(meta))
    if meta["action_dim"] != suite.action_dim:
        raise ValueError(f"{run}: the policy acts in {meta['action_dim']} dimensions, {suite.title}'s arm in "
                         f"{suite.action_dim}; `liv bc eval` rolls out in the suite of the policy's demos, so it "
                         f"needs a policy trained on {suite.title} demos (`liv demos --suite {suite.name}`)")
    if meta["camera"] not in suite.cameras:  # the run's, not a flag: named here, before any process starts
        raise ValueError(f"{run}: the policy was trained on frames of the camera {meta['camera']!r}, which "
                         f"{suite.title} does not have (its cameras: {', '.join(suite.cameras)}); `liv bc eval` "
                         f"renders the training camera, so it needs a policy trained on `liv demos` data")
    paths = checkpoint_paths(run)
    if checkpoints == "last":
        paths = paths[-1:]
    elif wanted is not None:
        paths = [p for p in paths if int(p.stem.split("_")[1]) in wanted]
        missing = wanted - {int(p.stem.split("_")[1]) for p in paths}
        if missing:
            raise ValueError(f"{run}: no checkpoint at steps {sorted(missing)}; it has "
                             f"{[int(p.stem.split('_')[1]) for p in checkpoint_paths(run)]}")
    table = suite_tasks(suite.name)
    names_by_text = {t.instruction: t.name for t in table.values()}
    trained = [names_by_text.get(text) for text in meta["layout"]["tasks"]]
    if tasks is None:
        unknown = [text for text, name in zip(meta["layout"]["tasks"], trained) if name is None]
        if unknown:
            raise SettingError(literal(f"{run}: instructions {unknown}") + f" are no {suite.name} task's; give "
                               "{} to roll out", "tasks")
        tasks = trained
    try:
        tasks = [suite.task(t).name for t in tasks]
    except ValueError as e:
        raise SettingError("{}: " + literal(e), "tasks") from None
    workers = max(1, min(workers or os.cpu_count() or 1, len(tasks)))  # default: one process per core
    shares = [tasks[i::workers] for i in range(workers)]
    jobs = [RolloutShare(str(run), [str(p) for p in paths], share, episodes_per_task, max_steps, videos, progress, k,
                   placement_set * episodes_per_task) for k, share in enumerate(shares)]
    parts = list(map_in_processes(_evaluate_tasks, jobs, workers=workers))
    per_checkpoint: dict[str, dict] = {}
    videos_out, cosines = {}, {}
    for part in parts:
        for step, results in part["per_checkpoint"].items():
            per_checkpoint.setdefault(step, {}).update(results)
        videos_out.update(part["videos"])
        cosines.update(part["h264_cosine"])
    summary = {"episodes_per_task": episodes_per_task, "max_steps": max_steps, "placement_set": placement_set,
               "tasks": tasks, "checkpoints": {}}
    records = []
    for step in sorted(per_checkpoint, key=int):
        results = {t: per_checkpoint[step][t] for t in tasks}
        mean = float(np.mean([r["success"] for r in results.values()]))
        summary["checkpoints"][step] = {"mean_success": mean, "per_task": results}
        records.append({"step": int(step), "success/mean": mean,
                        **{f"success/{t}": r["success"] for t, r in results.items()}})
    _log_success(run / "metrics.jsonl", records)
    steps = sorted(summary["checkpoints"], key=int)
    best, tied = best_checkpoint({int(s): summary["checkpoints"][s]["mean_success"] for s in steps})
    summary.update(best=best, best_tied_with=tied, last=int(steps[-1]),
                   best_mean_success=summary["checkpoints"][str(best)]["mean_success"],
                   last_mean_success=summary["checkpoints"][steps[-1]]["mean_success"],
                   h264_cosine=float(np.mean(list(cosines.values()))) if cosines else None,
                   h264_cosine_per_task=cosines)
    atomic_write_json(run / "eval.json", summary)
    removed = _remove_videos(run / "videos")  # they filmed the evaluation before: eval.json names this one's
    if removed and not any(videos_out.values()):
        logging.getLogger("open_liv").info(f"--videos 0: removed the {removed} video files of the previous "
                                           f"evaluation from {run / 'videos'} (they filmed that evaluation's "
                                           f"episodes, not this one's)")
    if any(videos_out.values()):
        (run / "videos").mkdir(exist_ok=True)
        summary["videos"] = []
        for task, episodes in videos_out.items():
            for i, frames, first in episodes:
                flags = ["success" if first is not None and t > first else "" for t in range(len(frames))]
                shown = captioned(frames, suite.task(task).instruction, flags=flags)
                stem = f"{task}_ep{i:02d}_{'failure' if first is None else 'success'}"
                write_video(run / "videos" / f"{stem}.mp4", shown, fps=20)
                write_gif(shown[::2], run / "videos" / f"{stem}.gif", fps=10)
                summary["videos"].append(f"{stem}.mp4")
        atomic_write_json(run / "eval.json", summary)
    from ..plots import success_curves

    success_curves({t: [(int(s), summary["checkpoints"][s]["per_task"][t]["success"]) for s in steps] for t in tasks},
                   run / "success.png", title=f"{run.name}: success over training ({episodes_per_task} episodes "
                   f"per task and checkpoint)")
    return summary
