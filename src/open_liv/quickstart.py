"""`liv quickstart`: the whole job on a CPU in one command.

MetaWorld expert demos (train split) and expert + failure episodes (held-out split) -> a tiny LIV
model trained from random initialisation with the `cpu-small` recipe, to a step count and a time
budget -> reward metrics of the trained model next to the same architecture untrained -> figures.
Every stage is recorded in `OUT/quickstart.json` when it finishes, so a second run with the same
settings continues where the first stopped, and one with other settings is refused.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Literal, Optional

from .jobs import SettingError, SettingFileExists, atomic_write_json, literal, mismatch_message, output_file
from .tasks import DEFAULT_TASKS

TABLE_METRICS = (("voc_text", "VOC (text goal)"), ("voc_other_text", "VOC, other tasks' text"),
                 ("voc_image", "VOC (image goal)"), ("goal_accuracy", "goal accuracy"),
                 ("correct_minus_random", "correct - random goal"), ("success_auc", "success AUC"),
                 ("paraphrase_goal_accuracy", "goal accuracy, paraphrases"),
                 ("paraphrase_voc_text", "VOC, paraphrases"))


@dataclass
class QuickstartConfig:
    """The main job on a CPU in one command: generate a suite's demos (MetaWorld, or the kitchen with
    --suite kitchen), train a tiny LIV model from scratch, and compare its rewards on held-out episodes with
    the untrained model's."""

    out: Path = Path("runs/quickstart")
    """Everything goes here: data/, train/ (with final/), eval/, metrics.json, figures."""
    suite: str = "metaworld"
    """The simulated suite: metaworld or kitchen."""
    tasks: Optional[list[str]] = None
    """The suite's tasks (space- or comma-separated; default: MetaWorld's six of the studies, the kitchen's
    five of the paper)."""
    episodes: int = 15
    """Expert training episodes per task."""
    heldout_episodes: int = 5
    """Held-out expert episodes per task (unseen placements)."""
    heldout_failures: int = 5
    """Held-out failure episodes per task."""
    failure_kind: Literal["mixed", "random", "other-expert"] = "random"
    """Failures: random actions (the setting the reference numbers were measured in), another
    task's expert under this task's instruction, or alternating."""
    size: int = 112
    """Frame size in pixels."""
    arch: str = "tiny-rn"
    """Architecture (see `liv models`), random initialisation."""
    image_size: Optional[int] = None
    """Model input size (default the recipe's: 112 px for tiny-rn). 64 makes each step about 2x cheaper,
    more steps in the budget but not a better reward (benchmarks/RESULTS.md, "Reward per CPU-second")."""
    steps: int = 600
    """Training steps (at most)."""
    minutes: float = 10.0
    """Training time budget: training stops at --steps or after this long, whichever comes first."""
    batch_size: int = 32
    """Samples per training step."""
    seed: int = 0
    """Seeds the demos' placements offset, the model init and the sampler."""
    workers: int = 0
    """Simulator processes for the demos (0: one per core)."""
    progress: bool = True
    """Progress bars."""

    def identity(self) -> dict:
        """The settings that define the results (not how fast or how verbosely they are made)."""
        d = {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(self).items()}
        d["tasks"] = self.task_names()
        for k in ("out", "workers", "progress"):
            d.pop(k)
        if d["image_size"] is None:  # absent at its default: quickstart folders made before it still match
            d.pop("image_size")
        if d["suite"] == "metaworld":  # likewise for the suite
            d.pop("suite")
        return d

    def task_names(self) -> list[str]:
        if self.tasks is None:
            return list(DEFAULT_TASKS) if self.suite == "metaworld" else list(_suite_defaults(self.suite))
        return [t.strip() for item in self.tasks for t in item.split(",") if t.strip()]

    def validate(self) -> None:
        from .envs.suite import suite_task, suite_tasks

        try:
            suite_tasks(self.suite)
        except ValueError as e:
            raise SettingError("{} " + literal(e), "suite") from None
        for name in self.task_names():
            try:
                suite_task(name, self.suite)  # unknown names (or another suite's) list the suite's table
            except ValueError as e:
                raise SettingError("{}: " + literal(e), "tasks") from None
        if not self.task_names():
            raise SettingError("{} is empty", "tasks")
        for name in ("episodes", "heldout_episodes", "steps", "batch_size", "size"):
            if getattr(self, name) < 1:
                raise SettingError("{} must be >= 1", name)
        if not self.minutes > 0:
            raise SettingError("{} must be > 0; got " + str(self.minutes), "minutes")
        from .training.config import MAX_IMAGE_SIZE

        if self.image_size is not None and (self.image_size < 32 or self.image_size % 16
                                            or self.image_size > MAX_IMAGE_SIZE):
            raise SettingError("{} must be a multiple of 16 from 32 to " + f"{MAX_IMAGE_SIZE}; got {self.image_size}",
                               "image_size")
        # the demos' settings are checked as `liv demos` checks them (counts, size, seed), named by the
        # quickstart's flags, before the folder is claimed: a refusal there would leave it holding them
        for split in ("train", "heldout"):
            names = {"episodes": "episodes" if split == "train" else "heldout_episodes",
                     "failures": "heldout_failures"}
            try:
                demo_config(self, split).validate()
            except SettingError as e:
                raise SettingError(e.template, *(names.get(s, s) if isinstance(s, str) else [names.get(n, n) for n in s]
                                                 for s in e.settings)) from None


@dataclass
class QuickstartResult:
    out: Path
    metrics: dict  # {"trained": {...}, "untrained": {...}}
    seconds: dict[str, float]  # per stage, this run or a previous one
    files: list[Path]
    train_steps: int = 0
    resumed: bool = False


class QuickstartRecord:
    """OUT/quickstart.json: the settings and the finished stages (with their times)."""

    def __init__(self, config: QuickstartConfig):
        self.path = config.out / "quickstart.json"
        self.identity = config.identity()
        self.done: dict[str, float] = {}
        self.resumed = False
        if self.path.exists():
            saved = json.loads(self.path.read_text())
            if saved.get("config") != self.identity:
                raise FileExistsError(mismatch_message(config.out, "a quickstart", saved.get("config", {}),
                                                       self.identity, "rerun with those settings to continue it, "
                                                       "or pick another --out"))
            self.done = dict(saved.get("done", {}))
            self.resumed = True
        elif config.out.exists() and any(not p.name.startswith(".") for p in config.out.iterdir()):
            raise FileExistsError(f"{config.out} exists and is not a quickstart folder (no quickstart.json); "
                                  f"pick another --out")

    def finish(self, stage: str, seconds: float) -> None:
        self.done[stage] = seconds
        self.save()

    def save(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(self.path, {"config": self.identity, "done": self.done})


def demo_config(config: QuickstartConfig, split: str):
    """The `liv demos` settings of the quickstart's train or held-out split (written to OUT/data/SPLIT)."""
    from .envs.demos import DemoConfig

    heldout = split == "heldout"
    return DemoConfig(out=config.out / "data" / split, suite=config.suite, tasks=config.task_names(),
                      episodes=config.heldout_episodes if heldout else config.episodes,
                      failures=config.heldout_failures if heldout else 0, failure_kind=config.failure_kind,
                      size=config.size, split=split, seed=config.seed, workers=config.workers)


def _suite_defaults(suite: str) -> tuple[str, ...]:
    from .envs.suite import get_suite

    return get_suite(suite).default_tasks


def run_quickstart(config: QuickstartConfig, say: Callable[[str], None] = print) -> QuickstartResult:
    """Run (or continue) the quickstart in `config.out`; `say` prints each stage's progress. The folder
    is locked for the run's life: a second quickstart into it is refused at once."""
    with contextlib.ExitStack() as hold:
        return _run_locked(config, say, hold)


def _run_locked(config: QuickstartConfig, say: Callable[[str], None], hold: contextlib.ExitStack) -> QuickstartResult:
    from .jobs import claimed_folder

    config.validate()
    if config.out.exists() and not config.out.is_dir():
        raise SettingFileExists("{} " + literal(config.out) + " is a file; pick a folder", "out")
    records: list[QuickstartRecord] = []  # read under the lock: a live quickstart is named as such
    hold.enter_context(claimed_folder(config.out, "quickstart", own_files=("quickstart.json",),
                                      check=lambda _: records.append(QuickstartRecord(config))))
    state = records[0]
    state.save()
    out = config.out
    tasks = config.task_names()
    stages = ["demos-train", "demos-heldout", "train", "evaluate"]
    if state.resumed:
        finished = [s for s in stages if s in state.done]
        say(f"continuing the quickstart in {out} (finished: {', '.join(finished) or 'nothing yet'})")

    def stage(number: int, name: str, what: str, fn: Callable[[], None]) -> None:
        if name in state.done:
            say(f"[{number}/4] {what}: done before ({state.done[name]:.0f} s)")
            return
        say(f"[{number}/4] {what} ...")
        start = time.perf_counter()
        fn()
        state.finish(name, time.perf_counter() - start)
        say(f"[{number}/4] {what}: {state.done[name]:.0f} s")

    def demos(split: str) -> Callable[[], None]:
        def make() -> None:
            from .envs.demos import generate

            target = out / "data" / split
            if target.exists():  # an interrupted write of ours: start the split again
                shutil.rmtree(target)
            summary = generate(demo_config(config, split), progress=config.progress)
            rates = ", ".join(f"{t} {sum(f)}/{len(f)}" for t, f in summary.expert.items())
            say(f"      {summary.episodes} episodes, {summary.frames} frames; expert success: {rates}")
        return make

    stage(1, "demos-train", f"training demos: {len(tasks)} tasks x {config.episodes} expert episodes, "
          f"{config.size} px", demos("train"))
    stage(2, "demos-heldout", f"held-out demos: {len(tasks)} tasks x ({config.heldout_episodes} expert + "
          f"{config.heldout_failures} {config.failure_kind} failure) episodes, unseen placements",
          demos("heldout"))
    train_info: dict = {}
    from .training import PRESETS

    recipe = recipe_summary(dataclasses.replace(PRESETS["cpu-small"],
                                                image_size=config.image_size or PRESETS["cpu-small"].image_size))
    stage(3, "train", f"training {config.arch} from scratch (cpu-small recipe: {recipe}): "
          f"{config.steps} steps or {config.minutes:g} min", lambda: train_info.update(
              _train(config)))
    metrics: dict = {}
    stage(4, "evaluate", "reward metrics on the held-out split: trained vs untrained",
          lambda: metrics.update(_evaluate(config)))
    if not metrics:
        metrics = json.loads((out / "metrics.json").read_text())
    if not (out / "report.html").exists():  # cheap: re-reads 64 frames per held-out episode
        from .report import report_from_evaluation

        report_from_evaluation(out, out / "report.html", progress=config.progress)
    files = sorted(p for p in [out / "metrics.json", out / "report.html", out / "progress_curves.png",
                               out / "confusion.png", out / "train" / "final"] if p.exists())
    files += sorted((out / "eval" / "trained").glob("curve_*.png"))
    return QuickstartResult(out, metrics, dict(state.done), files, metrics.get("train_steps", 0), state.resumed)


def _train(config: QuickstartConfig) -> dict:
    from .training import PRESETS, checkpoint_paths, resume_config, train

    run = config.out / "train"
    if checkpoint_paths(run):  # interrupted: continue the same run
        train_config = resume_config(run, progress=config.progress)
    else:
        if run.exists():
            shutil.rmtree(run)  # started but no checkpoint yet: nothing to keep
        train_config = dataclasses.replace(
            PRESETS["cpu-small"], data=config.out / "data" / "train", eval_data=config.out / "data" / "heldout",
            out=run, arch=config.arch, image_size=config.image_size or PRESETS["cpu-small"].image_size,
            steps=config.steps, minutes=config.minutes, batch_size=config.batch_size,
            seed=config.seed, eval_metrics=False, eval_every=max(config.steps // 6, 1),
            checkpoint_every=max(config.steps // 6, 1), keep_checkpoints=1, progress=config.progress)
    result = train(train_config)
    return {"steps": result.step, "seconds": result.seconds, "out_of_time": result.out_of_time}


def untrained_model(arch: str, seed: int, image_size: int | None = None):
    """The training run's initialisation: `arch` at `image_size` (default the `cpu-small` recipe's input
    size), from `seed`."""
    import torch

    from .model import create_model
    from .training import PRESETS

    torch.manual_seed(seed)
    return create_model(arch, image_size=image_size or PRESETS["cpu-small"].image_size)


def recipe_summary(preset) -> str:
    """The `cpu-small` recipe in a few words, for the training stage's line."""
    parts = [{"liv": "LIV", "liv+vipl": "LIV + VIP-L"}.get(preset.objective, preset.objective), "sub-clips",
             f"Adam {preset.lr:g}"]
    if preset.progress_weight:
        parts.append(f"progress term {preset.progress_weight:g}")
    if preset.image_size:
        parts.append(f"{preset.image_size} px")
    return ", ".join(parts)


def _evaluate(config: QuickstartConfig) -> dict:
    from .data import open_dataset
    from .envs.suite import suite_tasks
    from .evaluation import evaluate_dataset
    from .model import create_model
    from .scoring import save_evaluation
    from .training import load_checkpoint

    out = config.out
    dataset = open_dataset(out / "data" / "heldout")
    paraphrases = {t.instruction: t.paraphrases for t in suite_tasks(config.suite).values()}
    models = {"untrained": untrained_model(config.arch, config.seed, config.image_size),
              "trained": create_model(out / "train" / "final")}
    results = {}
    for name, model in models.items():
        result = evaluate_dataset(model, dataset, paraphrases=paraphrases, progress=config.progress)
        save_evaluation(result, dataset, out / "eval" / name,
                        source={"data": str((out / "data" / "heldout").resolve()), "camera": None, "frame_offset": 0,
                                "image_size": model.image_size})
        results[name] = {k: v for k, v in result.items() if k not in ("curves", "confusion")}
    last = load_checkpoint(out / "train")
    summary = {"trained": results["trained"], "untrained": results["untrained"], "train_steps": int(last["step"]),
               "train_seconds": float(last["counters"].get("train_seconds", 0.0)), "config": config.identity()}
    atomic_write_json(out / "metrics.json", summary)
    make_figures(out)
    return summary


SUITE_TITLES = {"metaworld": "MetaWorld", "kitchen": "FrankaKitchen"}


def make_figures(out: Path) -> list[Path]:
    """OUT/progress_curves.png and OUT/confusion.png from the saved evaluation (no model needed)."""
    from .plots import progress_curves

    out = Path(out)
    summary = json.loads((out / "metrics.json").read_text())
    curves = {name: json.loads((out / "eval" / name / "curves.json").read_text()) for name in ("trained", "untrained")}
    paths = [progress_curves({f"trained ({summary['train_steps']} steps)": curves["trained"],
                              "untrained": curves["untrained"]}, out / "progress_curves.png",
                             title=f"successful held-out episodes, {len(summary['config']['tasks'])} "
                                   f"{SUITE_TITLES.get(summary['config'].get('suite', 'metaworld'), '')} tasks")]
    confusion = out / "eval" / "trained" / "confusion.png"
    if not confusion.is_file():  # (one task: no other goal to confuse it with, so no matrix)
        return paths
    with output_file(out / "confusion.png") as tmp:
        shutil.copyfile(confusion, tmp)
    return paths + [out / "confusion.png"]


def format_table(metrics: dict) -> str:
    """The quickstart's table: trained vs untrained, one metric per row."""
    lines = [f"{'metric':<28} {'trained':>8} {'untrained':>10}"]
    for key, label in TABLE_METRICS:
        a, b = metrics["trained"].get(key), metrics["untrained"].get(key)
        if a is not None and b is not None:
            lines.append(f"{label:<28} {a:>8.2f} {b:>10.2f}")
    return "\n".join(lines)
